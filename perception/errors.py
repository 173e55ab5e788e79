"""One exception hierarchy for the whole pipeline.

Every stage raises a subclass of :class:`DropzoneError`; the CLI translates each class once,
at the boundary, into a one-line message and its own exit code (:data:`EXIT_CODES`).
"""

from __future__ import annotations

__all__ = [
    "DropzoneError",
    "InputError",
    "ConfigError",
    "ScaleUnobservable",
    "ScaleInconsistent",
    "ReconstructionFailed",
    "SegmentationFailed",
    "NoSafeZone",
    "PlanInfeasible",
    "LinkError",
    "UploadFailed",
    "EXIT_CODES",
    "exit_code_for",
]


class DropzoneError(Exception):
    """Root of every error dropzone raises on purpose."""


class InputError(DropzoneError):
    """Input data (a bundle, a frame, odometry, a log) is missing, malformed or inconsistent."""


class ConfigError(InputError):
    """The configuration file or a parameter value is invalid."""


class ScaleUnobservable(DropzoneError):
    """The platform motion does not determine the metric similarity transform."""


class ScaleInconsistent(ScaleUnobservable):
    """The motion would fix the scale, but reconstruction and odometry disagree beyond their noise."""


class ReconstructionFailed(DropzoneError):
    """Multi-view reconstruction could not register enough frames."""


class SegmentationFailed(DropzoneError):
    """Semantic segmentation could not produce usable masks."""


class NoSafeZone(DropzoneError):
    """No candidate zone is both safe and reachable."""


class PlanInfeasible(DropzoneError):
    """No trajectory satisfies the vehicle and safety limits."""


class LinkError(DropzoneError):
    """The MAVLink or MQTT link is down, silent or answered unexpectedly."""


class UploadFailed(LinkError):
    """A mission upload or its read-back failed."""


#: Exit code per error class; the most specific class wins.  0 is success, 1 an unexpected crash,
#: 2 a command-line usage error (argparse's own).
EXIT_CODES: dict[type[DropzoneError], int] = {
    DropzoneError: 3,
    InputError: 10,
    ConfigError: 11,
    ScaleUnobservable: 20,
    ScaleInconsistent: 23,
    ReconstructionFailed: 21,
    SegmentationFailed: 22,
    NoSafeZone: 30,
    PlanInfeasible: 31,
    LinkError: 40,
    UploadFailed: 41,
}


def exit_code_for(exc: DropzoneError) -> int:
    """Exit code of the most specific registered class in ``exc``'s MRO."""
    for cls in type(exc).__mro__:
        if cls in EXIT_CODES:
            return EXIT_CODES[cls]
    return EXIT_CODES[DropzoneError]
