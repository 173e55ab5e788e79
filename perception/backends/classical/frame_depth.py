"""Per-frame plane-sweep depth from one registration state: the reference frame's sparse depth
range, its neighbours by baseline and co-visibility, then :func:`~.dense.plane_sweep`.

The same sweep serves the final poses and a registration checkpoint's (:mod:`.checkpoints`): a
frame swept at a checkpoint has depth in that checkpoint's scale, which the final run rescales.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from perception.backends.classical.dense import SweepParams, choose_neighbours, plane_sweep
from perception.backends.classical.tracks import Tracks

__all__ = ["FrameDepth", "DepthSweeper", "dense_camera", "dense_gray"]

log = logging.getLogger("perception.backends.classical")


@dataclass(frozen=True)
class FrameDepth:
    """One frame's sweep: ``depth`` (h, w) where textured (median filtered, 0 elsewhere), the
    sweep's ``score``, ``margin`` and ``textured`` for the confidence,
    and the ``neighbours`` (frame positions) it was swept against."""

    depth: np.ndarray
    score: np.ndarray
    margin: np.ndarray
    textured: np.ndarray
    neighbours: tuple[int, ...]

    def scaled(self, s: float) -> FrameDepth:
        """The same sweep in a world ``s`` times larger."""
        return FrameDepth(self.depth * self.depth.dtype.type(s), self.score, self.margin, self.textured,
                          self.neighbours)


def dense_camera(Kf: np.ndarray, size: tuple[int, int], dense_scale: float) -> tuple[np.ndarray, tuple[int, int]]:
    """Intrinsics and (width, height) of the dense depth maps for working-size ``size`` images."""
    ww, wh = size
    dw = max(16, int(round(ww * dense_scale)))
    dh = max(16, int(round(wh * dw / ww)))
    sx, sy = dw / ww, dh / wh
    Kd = np.array([[Kf[0, 0] * sx, 0.0, (Kf[0, 2] + 0.5) * sx - 0.5],
                   [0.0, Kf[1, 1] * sy, (Kf[1, 2] + 0.5) * sy - 0.5], [0.0, 0.0, 1.0]])
    return Kd, (dw, dh)


def dense_gray(gray: np.ndarray, dense_size: tuple[int, int]) -> np.ndarray:
    """A working grey image at the dense maps' size."""
    if (gray.shape[1], gray.shape[0]) == dense_size:
        return gray
    return cv2.resize(gray, dense_size, interpolation=cv2.INTER_AREA)


class DepthSweeper:
    """Sweeps frames of one registration state (world-to-camera ``R``, ``t`` of the ``registered``
    frames and the valid ``points`` of ``tracks``); ``grays`` are the frames' dense-size grey images."""

    def __init__(self, R: np.ndarray, t: np.ndarray, registered: np.ndarray, points: np.ndarray,
                 point_ok: np.ndarray, tracks: Tracks, Kd: np.ndarray, grays: Sequence[np.ndarray],
                 sweep: SweepParams, depth_margin: float, median_filter: int) -> None:
        n = len(registered)
        ok_obs = point_ok[tracks.track] & registered[tracks.image]
        oi = np.flatnonzero(ok_obs)
        self._img, tid = tracks.image[oi], tracks.track[oi]
        self._zc = np.einsum("nij,nj->ni", R[self._img], points[tid])[:, 2] + t[self._img, 2]
        inc = np.zeros((n, tracks.n_tracks), bool)
        inc[self._img, tid] = True
        self._covis = inc.astype(np.int32) @ inc.T.astype(np.int32)
        self._centres = -np.einsum("nji,nj->ni", R, t)
        self._view_dirs = R[:, 2, :]  # camera z axis in world
        self.R, self.t, self.registered = R, t, registered
        self.Kd, self.grays = Kd, grays
        self.sweep, self.depth_margin, self.median_filter = sweep, depth_margin, median_filter

    def __call__(self, r: int) -> FrameDepth | None:
        """Frame ``r``'s depth, or None (too few sparse points or no neighbour)."""
        zr = self._zc[(self._img == r) & (self._zc > 0)]
        if len(zr) < 10:
            return None
        d_lo, d_hi = np.percentile(zr, [1, 99])
        d_lo, d_hi = d_lo * (1 - self.depth_margin), d_hi * (1 + self.depth_margin)
        nb = choose_neighbours(int(r), self._centres, self._view_dirs, self.registered, self._covis,
                               float(np.median(zr)), self.sweep.n_neighbours)
        if not nb:
            return None
        R, t = self.R, self.t
        R_nr = [R[c] @ R[r].T for c in nb]
        t_nr = [t[c] - R_nr[q] @ t[r] for q, c in enumerate(nb)]
        log.debug("frame %d: neighbours %s, depth %.3f..%.3f", r, nb, d_lo, d_hi)
        res = plane_sweep(self.grays[r], [self.grays[c] for c in nb], self.Kd, R_nr, t_nr, d_lo, d_hi, self.sweep)
        d = cv2.medianBlur(res.depth, self.median_filter) if self.median_filter > 1 else res.depth
        return FrameDepth(np.where(res.textured, d, 0.0), res.score, res.margin, res.textured,
                          tuple(int(c) for c in nb))
