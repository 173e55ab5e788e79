"""The segmentation stage's output: stable instance maps, overlaps, classes, keyframes.

Per-pixel class probabilities are derived on demand from the per-instance table (a dense
(N, H, W, C) array of a 40-frame 640x480 survey would take ~270 MB); ``class_prob_map(i)``
gives one frame's (H, W, C) map.  Maps are held at the backend's working resolution, which
bounds their memory; consumers at another resolution read them with
:func:`perception.resample.resize_nearest`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.errors import InputError
from perception.segmentation.masks import fill_unexplained
from perception.types import TERRAIN_CLASSES

__all__ = ["SegmentationResult", "N_CLASSES", "UNKNOWN"]

#: Number of terrain classes (ids 0..10, DESIGN.md).
N_CLASSES = len(TERRAIN_CLASSES)
#: Class id of pixels no instance explains.
UNKNOWN = 0


@dataclass(frozen=True)
class SegmentationResult:
    """Temporally consistent instances of one frame sequence.

    Maps are at the backend's working resolution (H, W), not necessarily the frames'.
    ``instance_maps`` (N, H, W) int32: the primary (oldest) instance per pixel, -1 none;
    ``overlap_maps`` (N, H, W) int32: a second instance covering the pixel, -1 none;
    ``instance_class_prob`` (M, C) float32: class probabilities of instance id m (ids are
    0..M-1, stable over the sequence); ``keyframes`` (K,) int: positions (0..N-1) where
    proposals were generated; ``uncovered_ratio`` (N,) float: ρ_t before discovery;
    ``frame_indices`` (N,) bundle frame index per entry; ``class_fill_px``: the class maps (not
    the instance maps) give an unexplained pixel within this many pixels of an instance the
    nearest instance's class (seams left by flow checks; ids and lifting stay as explained).
    """

    instance_maps: np.ndarray
    overlap_maps: np.ndarray
    instance_class_prob: np.ndarray
    keyframes: np.ndarray
    uncovered_ratio: np.ndarray
    frame_indices: np.ndarray
    backend: str
    class_fill_px: float = 0.0

    def __post_init__(self) -> None:
        n = len(self.instance_maps)
        if self.instance_maps.ndim != 3 or self.overlap_maps.shape != self.instance_maps.shape:
            raise InputError(f"segmentation maps must be (N, H, W) pairs, got {self.instance_maps.shape} "
                             f"and {self.overlap_maps.shape}")
        if self.instance_maps.dtype != np.int32 or self.overlap_maps.dtype != np.int32:
            raise InputError("segmentation instance maps must be int32")
        p = self.instance_class_prob
        if p.ndim != 2 or p.shape[1] != N_CLASSES:
            raise InputError(f"instance_class_prob must be (M, {N_CLASSES}), got {p.shape}")
        m = len(p)
        top = int(max(self.instance_maps.max(initial=-1), self.overlap_maps.max(initial=-1)))
        if top >= m:
            raise InputError(f"instance id {top} has no class probabilities (table holds {m})")
        if self.uncovered_ratio.shape != (n,) or self.frame_indices.shape != (n,):
            raise InputError("uncovered_ratio and frame_indices need one entry per frame")
        if not self.class_fill_px >= 0:
            raise InputError(f"class_fill_px must be >= 0, got {self.class_fill_px}")
        if len(self.keyframes) and (self.keyframes.min() < 0 or self.keyframes.max() >= n):
            raise InputError(f"keyframes {self.keyframes.tolist()} outside 0..{n - 1}")

    def __len__(self) -> int:
        return len(self.instance_maps)

    @property
    def n_instances(self) -> int:
        return len(self.instance_class_prob)

    @property
    def instance_class(self) -> np.ndarray:
        """Instance → class table (M,) uint8: argmax of each instance's probabilities."""
        return np.argmax(self.instance_class_prob, axis=1).astype(np.uint8)

    @property
    def keyframe_ratio(self) -> float:
        return len(self.keyframes) / max(1, len(self))

    def _primary(self, i: int) -> np.ndarray:
        prim = self.instance_maps[i]
        return fill_unexplained(prim, self.class_fill_px) if self.class_fill_px > 0 else prim

    def class_prob_map(self, i: int) -> np.ndarray:
        """Frame ``i``'s per-pixel class probabilities (H, W, C) float32.

        One instance: its probabilities; two (overlap): their mean, so both hypotheses keep
        their scores; none: all mass on ``unknown``.
        """
        prim, sec = self._primary(i), self.overlap_maps[i]
        table = np.vstack([self.instance_class_prob, np.eye(N_CLASSES, dtype=np.float32)[UNKNOWN]])
        a = table[np.where(prim >= 0, prim, -1)]
        b = table[np.where(sec >= 0, sec, -1)]
        both = (sec >= 0)[..., None]
        return np.where(both, 0.5 * (a + b), a).astype(np.float32)

    def class_map(self, i: int) -> np.ndarray:
        """Frame ``i``'s class ids (H, W) uint8 (argmax of :meth:`class_prob_map`)."""
        prim, sec = self._primary(i), self.overlap_maps[i]
        if not (sec >= 0).any():
            cls = np.r_[self.instance_class, np.uint8(UNKNOWN)]
            return cls[np.where(prim >= 0, prim, -1)]
        return np.argmax(self.class_prob_map(i), axis=-1).astype(np.uint8)

    def class_maps(self) -> np.ndarray:
        """Class ids of every frame (N, H, W) uint8."""
        return np.stack([self.class_map(i) for i in range(len(self))]) if len(self) else np.zeros((0, 0, 0), np.uint8)
