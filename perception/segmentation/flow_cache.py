"""Forward–backward flow maps between consecutive working images, kept on disk.

Why: the per-frame part of segmentation — DIS optical flow both ways between a frame and the one
before it and their consistency map (:func:`~perception.segmentation.flow.fb_consistent_backward_map`)
— needs the two images only, no geometry.  The daemon's live worker computes it for each new frame
during the capture (:class:`LiveFlow`); the survey's segmentation reads it and computes only what
is missing, so after the last frame only the keyframes' proposals and classes (which need the
metric height cues) and the flow of the last frames remain.  Both sides compute on one thread with
the same code, so a map read back is the map the survey would have computed, bit for bit.

An entry is keyed by both images' digests and the flow settings (``FlowMapCache.settings``): a
frame left out of the segmentation (not registered) only makes a miss.  Unreadable or
mis-sized entries are misses too, never errors.  Size: 9 bytes per working pixel (two float32
maps and a validity mask), ~0.7 MB per pair at 320x240, written uncompressed (as fast to read as
to copy).
"""

from __future__ import annotations

import hashlib
import logging
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from perception import atomic
from perception.config import SegmentationConfig
from perception.threads import single_kernel_threads
from perception.types import Frame

__all__ = ["FlowMap", "FlowMapCache", "LiveFlow", "FLOWS_DIRNAME"]

log = logging.getLogger("dropzone.segmentation")

#: Folder of the flow entries inside a survey's cache folder (``OUT/cache/flows/<settings>/``).
FLOWS_DIRNAME = "flows"


@dataclass(frozen=True)
class FlowMap:
    """Where each pixel of the current image lies in the previous one (``mx``, ``my`` (h, w)
    float32) and whether the forward flow there points back to it (``valid`` (h, w) bool)."""

    mx: np.ndarray
    my: np.ndarray
    valid: np.ndarray


def _digest(image: np.ndarray) -> str:
    h = hashlib.sha1(f"{image.shape}{image.dtype}".encode())
    h.update(np.ascontiguousarray(image).data)
    return h.hexdigest()[:16]


@dataclass
class FlowMapCache:
    """Flow maps under ``root/<digest of the settings>/``; ``hits`` / ``misses`` count one run."""

    root: Path
    preset: str
    max_err_px: float
    hits: int = 0
    misses: int = 0
    dir: Path = field(init=False)

    def __post_init__(self) -> None:
        settings = f"dis={self.preset};fb_max_err_px={self.max_err_px!r};version=1"
        self.dir = Path(self.root) / hashlib.sha1(settings.encode()).hexdigest()[:12]

    def _path(self, prev: np.ndarray, cur: np.ndarray) -> Path:
        return self.dir / f"{_digest(prev)}-{_digest(cur)}.npz"

    def get(self, prev: np.ndarray, cur: np.ndarray) -> FlowMap | None:
        """The stored map from ``prev`` to ``cur`` (working images), or None."""
        path = self._path(prev, cur)
        if not path.exists():
            self.misses += 1
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                fm = FlowMap(z["mx"], z["my"], z["valid"])
        except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
            log.warning("flow cache %s unreadable (%s): recomputing", path, exc)
            self.misses += 1
            return None
        hw = cur.shape[:2]
        if not (fm.mx.shape == fm.my.shape == fm.valid.shape == hw and fm.mx.dtype == fm.my.dtype == np.float32
                and fm.valid.dtype == bool):
            log.warning("flow cache %s does not fit %s images: recomputing", path, hw)
            self.misses += 1
            return None
        self.hits += 1
        return fm

    def put(self, prev: np.ndarray, cur: np.ndarray, fm: FlowMap) -> None:
        atomic.write_npz(self._path(prev, cur), False, mx=fm.mx, my=fm.my, valid=fm.valid)

    def to_report(self) -> dict[str, int]:
        return {"flow_hits": self.hits, "flow_misses": self.misses}


class LiveFlow:
    """The live worker's side: each new frame's working image (as the classical segmentation makes
    it) and its flow map from the previous frame, into the cache.  Only for the backends whose
    propagation is the optical flow (``classical``, ``sam``)."""

    BACKENDS: Sequence[str] = ("classical", "sam")

    def __init__(self, cache_root: Path, config: SegmentationConfig) -> None:
        from perception.segmentation.classical import ClassicalParams
        from perception.segmentation.flow import FlowPropagator

        self.params = ClassicalParams()
        self.propagator = FlowPropagator(self.params.flow_preset, self.params.fb_max_err_px,
                                         cache=FlowMapCache(cache_root, self.params.flow_preset,
                                                            self.params.fb_max_err_px))
        self._prev: np.ndarray | None = None

    def add(self, frame: Frame) -> bool:
        """Process the next frame in capture order; True when a map was computed (not already there)."""
        from perception.segmentation.classical import working_image

        H, W = frame.image.shape[:2]
        small = working_image(frame.image, self.params.scale_for(H, W))
        prev, self._prev = self._prev, small
        if prev is None or prev.shape != small.shape:
            return False
        cache = self.propagator.cache
        assert cache is not None
        before = cache.misses
        with single_kernel_threads():  # as in the survey's segmentation: the same numbers
            self.propagator.backward_map(prev, small)
        return cache.misses > before
