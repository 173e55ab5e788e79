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
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from perception.backends.classical.dense import SweepParams
from perception.backends.classical.frame_depth import DepthSweeper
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

__all__ = ["PrefixInputs", "LOOKAHEAD", "checkpoint_sizes", "checkpoint_key", "depth_due", "register_prefix",
           "checkpoint_sweeper"]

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
