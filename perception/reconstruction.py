"""Reconstruction backend registry: frames → :class:`Reconstruction` by backend name.

Backends are registered as ``"module.path:function"`` strings and imported only when chosen,
so the pipeline never imports torch (``vggt``) unless asked.  Every backend has the signature
``fn(frames, camera, config, progress) -> Reconstruction`` with ``progress(fraction, message)``.
The registry checks the common contract: at least 3 registered frames, else
:class:`ReconstructionFailed` naming the unregistered frames.
"""

from __future__ import annotations

import importlib
import inspect
import logging
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from perception.config import ReconstructionConfig
from perception.errors import InputError, ReconstructionFailed
from perception.types import CameraModel, Frame, Reconstruction

__all__ = ["BACKENDS", "MIN_REGISTERED", "reconstruct", "backend_names"]

log = logging.getLogger("perception.reconstruction")

Progress = Callable[[float, str], None]

#: Registered backends: name → "module:function".
BACKENDS: dict[str, str] = {
    "classical": "perception.backends.classical.backend:reconstruct_classical",
    "vggt": "perception.backends.vggt.backend:reconstruct_vggt",
}
MIN_REGISTERED = 3


def backend_names() -> list[str]:
    """Names accepted by :func:`reconstruct`."""
    return sorted(BACKENDS)


def _resolve(backend: str) -> Callable[..., Reconstruction]:
    if backend not in BACKENDS:
        raise InputError(f"unknown reconstruction backend {backend!r}; choose one of {', '.join(backend_names())}")
    module, _, func = BACKENDS[backend].partition(":")
    return getattr(importlib.import_module(module), func)


def reconstruct(frames: Sequence[Frame], camera: CameraModel, backend: str = "classical",
                config: ReconstructionConfig | None = None, progress: Progress | None = None,
                cache_dir: Path | None = None) -> Reconstruction:
    """Reconstruct ``frames`` with the named backend (poses at arbitrary scale unless ``metric``).

    ``cache_dir``: where a backend that caches per-frame work (``classical``) keeps it; a backend
    without a cache ignores it.
    """
    fn = _resolve(backend)
    extra = {"cache": cache_dir} if cache_dir is not None and "cache" in inspect.signature(fn).parameters else {}
    frames = frames if isinstance(frames, Sequence) else list(frames)  # a lazy sequence stays lazy
    if len(frames) < MIN_REGISTERED:
        raise ReconstructionFailed(f"{len(frames)} frames given; reconstruction needs at least {MIN_REGISTERED}")
    recon = fn(frames, camera, config or ReconstructionConfig.model_validate({"backend": backend}), progress, **extra)
    reg = np.asarray(recon.registered, bool)
    missing = [int(i) for i in np.asarray(recon.frame_indices)[~reg]]
    if reg.sum() < MIN_REGISTERED:
        raise ReconstructionFailed(f"backend {backend!r} registered {int(reg.sum())} of {len(reg)} frames "
                                   f"(need {MIN_REGISTERED}); unregistered frame indices {missing}")
    if missing:
        log.warning("%s: %d of %d frames not registered: %s", backend, len(missing), len(reg), missing)
    return recon
