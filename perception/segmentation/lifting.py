"""Lifting segmented frames into a metric :class:`~perception.types.SemanticCloud` (world ENU).

A pixel with valid depth becomes a point carrying its instance's label when one mask covers it,
a *composite* overlap label when two do (class probabilities averaged, so both hypotheses keep
their scores; instance id ``composite_id(a, b)``), and none (class unknown, instance -1)
otherwise.  Per-point confidence is the reconstruction's depth confidence.  Points are reduced
per voxel frame by frame, so memory is bounded by the number of occupied voxels, not frames.

Depth and segmentation maps may have different resolutions (each stage keeps its own): every
depth pixel reads the map pixel covering it.  Each frame gives at most ``max_points_per_frame``
points (the depth is strided to fit), so time per frame is bounded whatever the frames' size.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from perception.cloud import unproject_depth
from perception.errors import InputError
from perception.resample import sample_index
from perception.segmentation.result import N_CLASSES, UNKNOWN, SegmentationResult
from perception.types import Reconstruction, SemanticCloud

__all__ = ["COMPOSITE_BASE", "composite_id", "split_composite", "LiftedCloud", "lift_segmentation"]

#: Composite overlap ids are ``COMPOSITE_BASE + min(a, b) * 2**15 + max(a, b)``.
COMPOSITE_BASE = 1 << 30
_SPAN = 1 << 15


def composite_id(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Id of the overlap of instances ``a`` and ``b`` (order-free, int32, >= COMPOSITE_BASE).

    Holds instance ids below 2**15 each; larger ids raise :class:`InputError`.
    """
    a, b = np.asarray(a, np.int64), np.asarray(b, np.int64)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    if (hi >= _SPAN).any() or (lo < 0).any():
        raise InputError(f"composite_id: instance ids must be in [0, {_SPAN}), got up to {int(hi.max())}")
    return (COMPOSITE_BASE + lo * _SPAN + hi).astype(np.int32)


def split_composite(cid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two instance ids of composite ids (inverse of :func:`composite_id`)."""
    rest = np.asarray(cid, np.int64) - COMPOSITE_BASE
    return rest // _SPAN, rest % _SPAN


@dataclass(frozen=True)
class LiftedCloud:
    """The cloud and what went into it: ``frames_used`` (bundle indices), ``points_in`` before
    voxels, ``voxel_m`` / ``voxel_z_m`` the ground / height voxel edges used (above the one asked
    for when the voxel budget bound)."""

    cloud: SemanticCloud
    frames_used: np.ndarray
    points_in: int
    voxel_m: float
    voxel_z_m: float


#: Voxel indices are packed into one int64 key, 21 bits per axis (±2**20 voxels: ±105 km at 0.1 m).
_AXIS_BITS = 21
_AXIS_HALF = 1 << (_AXIS_BITS - 1)


def _pack_voxels(idx: np.ndarray) -> np.ndarray:
    """One sortable int64 key per voxel index row (n, 3); indices out of range are an InputError."""
    shifted = idx + _AXIS_HALF
    if len(idx) and (shifted.min() < 0 or shifted.max() >= 2 * _AXIS_HALF):
        raise InputError(f"lifting: voxel index {int(np.abs(idx).max())} beyond ±{_AXIS_HALF} "
                         "(points too far from the origin for the voxel size)")
    return (shifted[:, 0] << (2 * _AXIS_BITS)) | (shifted[:, 1] << _AXIS_BITS) | shifted[:, 2]


def _unpack_voxels(keys: np.ndarray) -> np.ndarray:
    """Voxel index rows (n, 3) of packed keys (inverse of :func:`_pack_voxels`)."""
    mask = (1 << _AXIS_BITS) - 1
    return np.column_stack([keys >> (2 * _AXIS_BITS), (keys >> _AXIS_BITS) & mask, keys & mask]) - _AXIS_HALF


def _combine(keys: np.ndarray, held: np.ndarray, rows: np.ndarray, votes: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Voxels with equal keys summed.  ``keys`` (n,) belong to ``held`` (h, c) rows, whose keys
    are distinct (the voxels held so far: placed, not summed, and never copied into one array with
    the new ones), then to ``rows`` (n - h, c); ``votes`` (m, 3) are (row, label, count).
    Returns the unique sorted keys, their sums and the votes per (voxel, label)."""
    uk, inv = np.unique(keys, return_inverse=True)
    inv = inv.reshape(-1)
    out = np.zeros((len(uk), rows.shape[1]))
    out[inv[:len(held)]] = held
    rest = inv[len(held):]
    for c in range(rows.shape[1]):
        out[:, c] += np.bincount(rest, rows[:, c], len(uk))
    # (voxel, label) pairs as one key: labels are >= -1 and below 2**31 (composite ids included)
    pair = (inv[votes[:, 0]] << 32) | (votes[:, 1] + 1)
    up, vinv = np.unique(pair, return_inverse=True)
    counts = np.bincount(vinv.reshape(-1), votes[:, 2], len(up)).astype(np.int64)
    return uk, out, np.column_stack([up >> 32, (up & 0xFFFFFFFF) - 1, counts])


def _merge_sorted(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Union of two sorted, distinct int64 arrays and where each element of ``a`` and ``b`` lies in it.

    A stable sort of the two concatenated runs is numpy's timsort, which merges them in linear
    time: the voxels held so far are never sorted again when new points arrive.
    """
    both = np.concatenate([a, b])
    both.sort(kind="stable")
    union = both[np.r_[True, both[1:] != both[:-1]]] if len(both) else both
    return union, np.searchsorted(union, a), np.searchsorted(union, b)


def _add_sorted(keys: np.ndarray, sums: np.ndarray, votes: np.ndarray, new_keys: np.ndarray, rows: np.ndarray,
                labels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points (``new_keys``, ``rows``, ``labels``) summed into held voxels (sorted distinct ``keys``,
    their ``sums``, ``votes`` (voxel, label, count) sorted by voxel then label): :func:`_combine`'s
    result, sorting only the new points."""
    nk, ninv = np.unique(new_keys, return_inverse=True)
    uk, pos_old, pos_nk = _merge_sorted(keys, nk)
    at = pos_nk[ninv.reshape(-1)]
    out = np.zeros((len(uk), rows.shape[1]))
    out[pos_old] = sums
    for c in range(rows.shape[1]):
        out[:, c] += np.bincount(at, rows[:, c], len(uk))
    # (voxel, label) pairs as one key; held voxels keep their order in the union, so held pairs stay sorted
    old_pair = (pos_old[votes[:, 0]] << 32) | (votes[:, 1] + 1)
    new_pair, pinv = np.unique((at << 32) | (labels + 1), return_inverse=True)
    up, at_old, at_new = _merge_sorted(old_pair, new_pair)
    counts = np.zeros(len(up), np.int64)
    counts[at_old] = votes[:, 2]
    counts += np.bincount(at_new[pinv.reshape(-1)], minlength=len(up))
    return uk, out, np.column_stack([up >> 32, (up & 0xFFFFFFFF) - 1, counts])


class _VoxelAccumulator:
    """Per-voxel sums of xyz, confidence and class probabilities plus per-(voxel, label) votes.

    Memory is bounded by design: at most ``max_voxels`` voxels (about 160 bytes each, plus one
    vote row per label seen there) plus :attr:`MERGE_EVERY_POINTS` raw points, about twice that
    while merging (some 500 MB by default).  A survey whose surface would need more voxels gets
    coarser ones and the sums are re-binned (exact: they are additive).  The height edge doubles
    first, up to :attr:`MAX_Z_TO_XY` times the ground edge, and only then the ground edge: a top-down
    survey's surface is one or two voxels deep, and a ground edge above the map's cell leaves cells
    unknown (a 75-photo survey at 54 m went from 32 % to full coverage).  So ``voxel_m`` (ground) and
    ``voxel_z_m`` may end above the size asked for.
    """

    #: Raw points held before they are merged into the voxels: bounds memory while merging
    #: (one ``np.unique`` over everything so far) only every few frames, not after each one.
    MERGE_EVERY_POINTS = 400_000
    #: The height edge grows up to this multiple of the ground edge before the ground edge grows.
    MAX_Z_TO_XY = 4.0

    def __init__(self, voxel_m: float, max_voxels: int = 1_000_000) -> None:
        self.voxel_m = voxel_m  # ground (x, y) edge
        self.voxel_z_m = voxel_m
        self.max_voxels = max_voxels
        self.keys: np.ndarray = np.zeros(0, np.int64)  # packed voxel keys, sorted
        self.sums: np.ndarray = np.zeros((0, 3 + 1 + N_CLASSES + 1))  # xyz, conf, prob, count
        self.votes: np.ndarray = np.zeros((0, 3), np.int64)  # voxel, label, count
        self._pending: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # xyz, rows, labels
        self._pending_points = 0

    def add(self, xyz: np.ndarray, conf: np.ndarray, prob: np.ndarray, label: np.ndarray) -> None:
        rows = np.column_stack([xyz, conf, prob, np.ones(len(xyz))])
        self._pending.append((xyz, rows, np.asarray(label, np.int64)))
        self._pending_points += len(xyz)
        if self._pending_points >= self.MERGE_EVERY_POINTS:
            self._merge()

    def _merge(self) -> None:
        if not self._pending:
            return
        xyz = np.concatenate([p for p, _, _ in self._pending])
        rows = np.concatenate([r for _, r, _ in self._pending])
        label = np.concatenate([lab for _, _, lab in self._pending])
        self._pending, self._pending_points = [], 0
        edge = np.array([self.voxel_m, self.voxel_m, self.voxel_z_m])
        keys = _pack_voxels(np.floor(xyz / edge).astype(np.int64))
        self.keys, self.sums, self.votes = _add_sorted(self.keys, self.sums, self.votes, keys, rows, label)
        while len(self.keys) > self.max_voxels:
            factor = np.array([1, 1, 2]) if self.voxel_z_m < self.MAX_Z_TO_XY * self.voxel_m else np.array([2, 2, 1])
            self.voxel_m *= float(factor[0])
            self.voxel_z_m *= float(factor[2])
            coarse = _pack_voxels(np.floor_divide(_unpack_voxels(self.keys), factor))
            self.keys, self.sums, self.votes = _combine(coarse, self.sums[:0], self.sums, self.votes)

    def cloud(self) -> SemanticCloud:
        self._merge()
        n = len(self.keys)
        if n == 0:
            return SemanticCloud(np.zeros((0, 3)), np.zeros(0, np.uint8), np.zeros(0, np.int32),
                                 np.zeros(0, np.float32), np.zeros((0, N_CLASSES), np.float32))
        cnt = self.sums[:, -1:]
        mean = self.sums[:, :-1] / cnt
        prob = mean[:, 4:].astype(np.float32)
        # majority label per voxel; ties go to the lower label
        v = self.votes
        order = np.lexsort((-v[:, 1], v[:, 2], v[:, 0]))
        last = np.r_[v[order][1:, 0] != v[order][:-1, 0], True]
        label = np.full(n, -1, np.int64)
        label[v[order][last, 0]] = v[order][last, 1]
        return SemanticCloud(mean[:, :3], np.argmax(prob, axis=1).astype(np.uint8), label.astype(np.int32),
                             np.clip(mean[:, 3], 0, 1).astype(np.float32), prob)


def lift_segmentation(
    recon: Reconstruction,
    seg: SegmentationResult,
    voxel_m: float,
    stride: int | None = None,
    min_conf: float = 0.0,
    progress: Callable[[float], None] | None = None,
    max_points_per_frame: int = 320 * 240,
    max_voxels: int = 1_000_000,
) -> LiftedCloud:
    """Semantic cloud of the registered frames of a *metric* ``recon`` segmented by ``seg``.

    Frames are matched by bundle index (``recon.frame_indices`` vs ``seg.frame_indices``); depth
    (H, W) and the maps (h, w) must have the same aspect ratio.  Pixels on a ``stride`` grid
    (default: the smallest that keeps ``max_points_per_frame``) with depth > 0 and confidence
    >= ``min_conf`` are used.  The cloud holds at most ``max_voxels`` voxels (see
    :class:`_VoxelAccumulator`).
    """
    if not recon.metric:
        raise InputError("lift_segmentation: the reconstruction is not metric (ground its scale first)")
    H, W = recon.depth.shape[1:]
    h, w = seg.instance_maps.shape[1:]
    if stride is None:
        stride = max(1, int(np.ceil(np.sqrt(H * W / max(1, max_points_per_frame)))))
    if voxel_m <= 0 or stride < 1:
        raise InputError(f"lift_segmentation: voxel_m must be > 0 and stride >= 1, got {voxel_m}, {stride}")
    pos = {int(i): k for k, i in enumerate(seg.frame_indices)}
    if abs(h * W - H * w) > 0.02 * H * W:
        raise InputError(f"lift_segmentation: maps {(h, w)} and depth {(H, W)} differ in aspect ratio")
    # flat map pixel of each flat depth pixel
    map_of = (sample_index(H, h)[:, None] * w + sample_index(W, w)[None, :]).reshape(-1)
    table = np.vstack([seg.instance_class_prob, np.eye(N_CLASSES, dtype=np.float32)[UNKNOWN]])
    acc = _VoxelAccumulator(voxel_m, max_voxels)
    used, points = [], 0
    todo = [k for k in range(len(recon.T_wc)) if recon.registered[k] and int(recon.frame_indices[k]) in pos]
    for n, k in enumerate(todo):
        s = pos[int(recon.frame_indices[k])]
        d = np.where(recon.depth_conf[k] >= min_conf, recon.depth[k], 0.0)
        xyz, flat = unproject_depth(d, recon.K[k], recon.T_wc[k], stride)
        if len(flat) == 0:
            continue
        a = seg.instance_maps[s].reshape(-1)[map_of[flat]]
        b = seg.overlap_maps[s].reshape(-1)[map_of[flat]]
        pa, pb = table[a], table[b]  # -1 indexes the unknown row
        both = (a >= 0) & (b >= 0)
        prob = np.where(both[:, None], 0.5 * (pa + pb), pa)
        label = a.astype(np.int64)
        if both.any():
            label[both] = composite_id(a[both], b[both])
        acc.add(xyz, recon.depth_conf[k].reshape(-1)[flat].astype(np.float64), prob, label)
        used.append(int(recon.frame_indices[k]))
        points += len(flat)
        if progress is not None:
            progress((n + 1) / len(todo))
    if not used:
        raise InputError("lift_segmentation: no registered, segmented frame has valid depth")
    cloud = acc.cloud()
    return LiftedCloud(cloud, np.asarray(used), points, acc.voxel_m, acc.voxel_z_m)
