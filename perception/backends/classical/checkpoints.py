"""Registration checkpoints: the survey's first 4, 7, 12, 21, 36, ... frames registered in turn.

Registration grows one frame at a time and adjusts at fixed registered counts
(:func:`~.registration.ba_counts`), so most of its work can be done before the survey's last frame
is known: a checkpoint registers the first ``m`` frames, continuing from the checkpoint before it,
with the pairs the live worker verifies as frames arrive (the gaps of
:func:`~.features.pair_gaps`).  The live worker computes each checkpoint when its last frame
arrives and stores it in the :class:`~.cache.ReconstructionCache`; the batch run
(:func:`~.backend.reconstruct_classical`) reads the checkpoints there, computes the missing ones the
same way, and then registers the whole survey from the last one: after the last frame only that
step and the final adjustment remain.  A checkpoint also sweeps the depth of the frames that now
have :data:`LOOKAHEAD` later frames (:func:`depth_due`) with its poses; the final run rescales those
maps to its own scale and sweeps only the rest.  Both run this code on the same inputs (cached features and
pairs are bit-identical to computed ones), so the result does not depend on which one did the work.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from perception.backends.classical.dense import SweepParams
from perception.backends.classical.frame_depth import DepthSweeper, FrameDepth
from perception.backends.classical.pair_geometry import PairGeometry
from perception.backends.classical.registration import (
    RegistrationParams,
    RegistrationStart,
    SfMState,
    ba_counts,
    register_incremental,
    triangulate,
)
from perception.backends.classical.tracks import Tracks, build_tracks

__all__ = ["PrefixInputs", "LOOKAHEAD", "MAX_SWEEP_DRIFT_PX", "checkpoint_sizes", "checkpoint_key", "depth_due",
           "register_prefix", "checkpoint_sweeper", "reuse_swept"]

log = logging.getLogger("perception.backends.classical")

#: A frame's depth is swept at the first checkpoint that holds this many frames after it (its
#: neighbours on both sides: at survey speeds the best ones are 1-3 frames away).
LOOKAHEAD = 4


def checkpoint_sizes(n_frames: int) -> list[int]:
    """Frame counts below ``n_frames`` a checkpoint is made at (the adjustment counts: 4, 7, 12, 21, ...)."""
    return [m for m in ba_counts(n_frames) if m < n_frames]


@dataclass(frozen=True)
class PrefixInputs:
    """What registration of a survey's first frames needs: per frame (capture order) its keypoints'
    working pixels ``xy`` and pixel ``digest``, and the verified pairs among them."""

    xy: Sequence[np.ndarray]
    digests: Sequence[str]
    pairs: Sequence[PairGeometry]


def checkpoint_key(digests: Sequence[str], params: RegistrationParams, gaps: Sequence[int]) -> str:
    """Digest of what the checkpoint of frames ``digests`` depends on beyond the cache's settings."""
    h = hashlib.sha1(repr((params, sorted(gaps))).encode())
    for d in digests:
        h.update(d.encode())
    return h.hexdigest()[:16]


def depth_due(m: int) -> range:
    """Frame positions whose depth the checkpoint of ``m`` frames sweeps: those with
    :data:`LOOKAHEAD` later frames that the checkpoint before it did not sweep."""
    prev = max(checkpoint_sizes(m), default=0)
    return range(max(0, prev - LOOKAHEAD), max(0, m - LOOKAHEAD))


def _prefix_tracks(m: int, inputs: PrefixInputs, gaps: Sequence[int]) -> tuple[Tracks, list[PairGeometry]]:
    gap_set = set(gaps)
    pairs = sorted((g for g in inputs.pairs if g.j < m and g.j - g.i in gap_set), key=lambda g: (g.i, g.j))
    xy = list(inputs.xy[:m])
    return build_tracks([len(a) for a in xy], {(g.i, g.j): g.matches for g in pairs}, xy), pairs


def register_prefix(m: int, inputs: PrefixInputs, K: np.ndarray, params: RegistrationParams, gaps: Sequence[int],
                    start: RegistrationStart | None) -> RegistrationStart | None:
    """The first ``m`` frames registered from ``start`` with the gap pairs among them; None when
    fewer than 3 register (the next checkpoint then starts afresh)."""
    tracks, pairs = _prefix_tracks(m, inputs, gaps)
    state, _ = register_incremental(m, K, tracks, pairs, params, start=start)
    if state.registered.sum() < 3:
        return None
    return RegistrationStart(m, state.R.copy(), state.t.copy(), state.registered.copy(), state.focal_factor)


def checkpoint_sweeper(cp: RegistrationStart, inputs: PrefixInputs, K: np.ndarray, params: RegistrationParams,
                       gaps: Sequence[int], Kd: np.ndarray, grays: Sequence[np.ndarray], sweep: SweepParams,
                       depth_margin: float, median_filter: int) -> DepthSweeper:
    """A :class:`~.frame_depth.DepthSweeper` over checkpoint ``cp``'s poses and the points its tracks
    triangulate from them (``Kd``: the dense maps' intrinsics at the checkpoint's focal length)."""
    tracks, _ = _prefix_tracks(cp.n_frames, inputs, gaps)
    state = SfMState(cp.n_frames, K.astype(np.float64))
    state.init_arrays(tracks.n_tracks)
    state.R[:], state.t[:], state.registered[:] = cp.R, cp.t, cp.registered
    state.focal_factor = cp.focal_factor
    triangulate(state, tracks, params, only_new=False)
    return DepthSweeper(state.R, state.t, state.registered, state.points, state.point_ok, tracks, Kd, grays,
                        sweep, depth_margin, median_filter)


#: A depth map swept at a checkpoint is kept when no neighbour's view of it moved more than this
#: (dense pixels) between the checkpoint's poses and the final ones; else it is swept again.
MAX_SWEEP_DRIFT_PX = 0.5


def sweep_drift_px(fd: FrameDepth, r: int, cp: RegistrationStart, s: float, state: SfMState, Kd: np.ndarray) -> float:
    """How far (dense pixels) the frame's corners and centre at its median depth land in each
    neighbour under the checkpoint's relative poses (scaled by ``s``) against the final ones."""
    z = fd.depth[fd.depth > 0]
    if len(z) == 0:
        return float("inf")
    h, w = fd.depth.shape
    uv1 = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1], [(w - 1) / 2, (h - 1) / 2, 1]], float)
    X = (uv1 @ np.linalg.inv(Kd).T) * float(np.median(z)) * s

    def project(R: np.ndarray, t: np.ndarray, c: int, scale: float) -> np.ndarray:
        R_cr = R[c] @ R[r].T
        x = X @ R_cr.T + scale * (t[c] - R_cr @ t[r])
        x = x @ Kd.T
        return x[:, :2] / np.maximum(x[:, 2:], 1e-9)

    return max(float(np.abs(project(cp.R, cp.t, c, s) - project(state.R, state.t, c, 1.0)).max())
               for c in fd.neighbours)


def reuse_swept(swept: dict[int, tuple[FrameDepth, RegistrationStart]], state: SfMState,
                 Kd: np.ndarray) -> dict[int, FrameDepth]:
    """The depth maps swept at checkpoints that still hold, in the final state's scale.

    A sweep is scale-covariant: its depth scales with the baselines to its neighbours, so each map
    is rescaled by the ratio of its final baselines to the checkpoint's (the final adjustment
    changes the scale a little, and not uniformly along the track).  It is kept while its
    neighbours' views of it moved at most :data:`MAX_SWEEP_DRIFT_PX` (else it is swept again).
    """
    out: dict[int, FrameDepth] = {}
    for r, (fd, cp) in swept.items():
        nb = list(fd.neighbours)
        if not state.registered[r] or not all(state.registered[c] for c in nb) or \
                abs(cp.focal_factor - state.focal_factor) > 1e-9:
            continue
        c_cp = -np.einsum("nji,nj->ni", cp.R[[r, *nb]], cp.t[[r, *nb]])
        c_f = -np.einsum("nji,nj->ni", state.R[[r, *nb]], state.t[[r, *nb]])
        b_cp = float(np.linalg.norm(c_cp[1:] - c_cp[0], axis=1).sum())
        if b_cp <= 0:
            continue
        s = float(np.linalg.norm(c_f[1:] - c_f[0], axis=1).sum()) / b_cp
        drift = sweep_drift_px(fd, r, cp, s, state, Kd)
        log.debug("frame %d: swept at the checkpoint of %d frames, scale %.5f, drift %.2f px", r, cp.n_frames, s,
                  drift)
        if drift <= MAX_SWEEP_DRIFT_PX:
            out[r] = fd.scaled(s)
    return out
