"""Segmentation metrics for ``dropzone evaluate`` (pure functions on arrays).

* ``miou``: mean over the classes present in the ground truth (ids 1..10) of the per-class IoU,
  accumulated over all frames; unknown (0) ground-truth pixels are ignored.
* ``id_consistency``: a ground-truth region is a connected component of one class in the
  ground-truth terrain grid.  Its pixels are tracked through the frames with true depth and
  poses (each pixel falls in one grid cell); at every cell the predicted id should stay the same
  (a ``cell_m`` world bin) in every frame that sees it (frames where the pixel has no predicted id yet are left out).
  A region keeps one id while visible when at least ``agree``
  of its (cell, frame) observations carry the cell's most frequent predicted id; the metric is
  the share of regions (seen in >= 2 frames) that do.
* ``keyframe_ratio``: keyframes / frames.
* :func:`oracle_instance_classes` (a diagnostic, not a key): every predicted instance given its
  majority true class — the mIoU a perfect classifier would reach on the same partition.
* ``entrance_error_m``: distance from the predicted entrance to ``scene.json``'s entrance.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from perception.errors import InputError

__all__ = [
    "SEGMENTATION_KEYS",
    "per_class_iou",
    "mean_iou",
    "oracle_instance_classes",
    "region_ids",
    "id_consistency",
    "keyframe_ratio",
    "entrance_error_m",
]

SEGMENTATION_KEYS = ("miou", "id_consistency", "keyframe_ratio", "entrance_error_m")


def per_class_iou(pred: np.ndarray, truth: np.ndarray, n_classes: int = 11) -> dict[int, float]:
    """IoU per class present in ``truth`` (ids >= 1), over label stacks of the same shape."""
    pred, truth = np.asarray(pred), np.asarray(truth)
    if pred.shape != truth.shape:
        raise InputError(f"per_class_iou: prediction {pred.shape} vs truth {truth.shape}")
    valid = truth > 0
    p = pred[valid].astype(np.int64)
    t = truth[valid].astype(np.int64)
    if p.size and (p.max() >= n_classes or t.max() >= n_classes or p.min() < 0):
        raise InputError(f"per_class_iou: class ids outside 0..{n_classes - 1}")
    conf = np.bincount(t * n_classes + p, minlength=n_classes * n_classes).reshape(n_classes, n_classes)
    inter = np.diag(conf)
    union = conf.sum(0) + conf.sum(1) - inter
    return {k: float(inter[k] / union[k]) for k in range(1, n_classes) if conf[k].sum() > 0}


def mean_iou(pred: np.ndarray, truth: np.ndarray) -> float | None:
    """Mean of :func:`per_class_iou` (None when the truth holds no labelled pixel)."""
    iou = per_class_iou(pred, truth)
    return float(np.mean(list(iou.values()))) if iou else None


def oracle_instance_classes(instances: np.ndarray, truth: np.ndarray, n_classes: int = 11) -> np.ndarray:
    """Class stack (shape of ``truth``) giving each instance id of ``instances`` (>= 0; < 0 none)
    its commonest true class over all frames (unknown truth ignored; 0 where it has none).

    Scored with :func:`mean_iou`, it bounds what any classifier can reach on that partition: an
    instance spanning two classes is wrong on one of them whatever it is called.
    """
    inst, truth = np.asarray(instances), np.asarray(truth)
    if inst.shape != truth.shape:
        raise InputError(f"oracle_instance_classes: instances {inst.shape} vs truth {truth.shape}")
    out = np.zeros(truth.shape, np.uint8)
    own = inst >= 0
    if not own.any():
        return out
    ids, inv = np.unique(inst[own], return_inverse=True)
    t = truth[own].astype(np.int64)
    votes = np.bincount(inv * n_classes + t, minlength=len(ids) * n_classes).reshape(len(ids), n_classes)
    votes[:, 0] = 0
    out[own] = np.where(votes.max(1) > 0, votes.argmax(1), 0)[inv]
    return out


def region_ids(truth_labels: np.ndarray, depth: np.ndarray, K: np.ndarray, T_wc: np.ndarray,
               grid_class: np.ndarray, x0: float, y0: float, res: float, stride: int = 4,
               cell_m: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth region and cell of every pixel on a ``stride`` grid, (N, h, w) int64, -1 none.

    ``truth_labels``/``depth`` (N, H, W) true classes and metric depth; ``K`` (N, 3, 3);
    ``T_wc`` (N, 4, 4) camera-to-world; ``grid_class`` (rows, cols) the terrain grid's classes
    (rows along +y, cell (i, j) at x0 + j res, y0 + i res).  A pixel belongs to the region of
    its cell when its true class matches the cell's class.  The returned *cells* — the units
    tracked through time — are finer world bins of ``cell_m`` metres, so a bin rarely straddles
    two predicted instances.
    """
    n = len(truth_labels)
    if not (depth.shape == truth_labels.shape and len(K) == len(T_wc) == n):
        raise InputError("region_ids: labels, depth, K and T_wc must describe the same frames")
    comps = np.full(grid_class.shape, -1, np.int64)
    nxt = 0
    for c in np.unique(grid_class):
        if c == 0:
            continue
        lab, k = ndimage.label(grid_class == c)
        comps[lab > 0] = lab[lab > 0] - 1 + nxt
        nxt += k
    rows, cols = grid_class.shape
    H, W = truth_labels.shape[1:]
    v, u = np.mgrid[0:H:stride, 0:W:stride]
    reg = np.full((n, *u.shape), -1, np.int64)
    cell = np.full((n, *u.shape), -1, np.int64)
    for f in range(n):
        d = depth[f][v, u].astype(np.float64)
        ok = np.isfinite(d) & (d > 0)
        x = (u - K[f, 0, 2]) / K[f, 0, 0] * d
        y = (v - K[f, 1, 2]) / K[f, 1, 1] * d
        pw = np.stack([x, y, d], -1) @ T_wc[f, :3, :3].T + T_wc[f, :3, 3]
        i = np.floor((pw[..., 1] - y0) / res).astype(np.int64)
        j = np.floor((pw[..., 0] - x0) / res).astype(np.int64)
        ok &= (i >= 0) & (i < rows) & (j >= 0) & (j < cols)
        ic, jc = np.where(ok, i, 0), np.where(ok, j, 0)
        ok &= grid_class[ic, jc] == truth_labels[f][v, u]
        reg[f] = np.where(ok, comps[ic, jc], -1)
        bi = np.floor((pw[..., 1] - y0) / cell_m).astype(np.int64)
        bj = np.floor((pw[..., 0] - x0) / cell_m).astype(np.int64)
        fine_cols = int(np.ceil(cols * res / cell_m)) + 1
        cell[f] = np.where(ok & (reg[f] >= 0), bi * fine_cols + bj, -1)
    return reg, cell


def id_consistency(pred_ids: np.ndarray, regions: np.ndarray, cells: np.ndarray, agree: float = 0.9,
                   min_frames: int = 2) -> float | None:
    """Share of ground-truth regions that keep one predicted id while visible (see module doc).

    ``pred_ids``, ``regions``, ``cells`` (N, h, w) on the same pixel grid; -1 region/cell = none
    Pixels not yet (or no longer) explained, predicted -1, are left out: a region has no id
    before discovery reaches it, and lost coverage is what mIoU measures.  None when no region is
    seen (with a predicted id) in ``min_frames`` frames.
    """
    if not (pred_ids.shape == regions.shape == cells.shape):
        raise InputError(f"id_consistency: shapes {pred_ids.shape} {regions.shape} {cells.shape} differ")
    ok = (cells >= 0) & (pred_ids >= 0)
    frame = np.broadcast_to(np.arange(len(cells))[:, None, None], cells.shape)[ok]
    reg, cell, pid = regions[ok], cells[ok], pred_ids[ok].astype(np.int64)
    if reg.size == 0:
        return None
    # modal predicted id per cell
    pairs, inv, cnt = np.unique(np.column_stack([cell, pid]), axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    order = np.lexsort((cnt, pairs[:, 0]))
    last = np.r_[pairs[order][1:, 0] != pairs[order][:-1, 0], True]
    ucell, inv_cell = np.unique(cell, return_inverse=True)
    modal = np.empty(len(ucell), np.int64)
    modal[np.searchsorted(ucell, pairs[order][last, 0])] = pairs[order][last, 1]
    agrees = pid == modal[inv_cell.reshape(-1)]
    ureg, rinv = np.unique(reg, return_inverse=True)
    rinv = rinv.reshape(-1)
    share = np.bincount(rinv, agrees, len(ureg)) / np.bincount(rinv, minlength=len(ureg))
    rf = np.unique(rinv * len(cells) + frame)
    nframes = np.bincount(rf // len(cells), minlength=len(ureg))
    seen = nframes >= min_frames
    if not seen.any():
        return None
    return float(np.mean(share[seen] >= agree))


def keyframe_ratio(n_keyframes: int, n_frames: int) -> float | None:
    """Keyframes per frame (None for an empty sequence)."""
    if n_frames <= 0:
        return None
    if not 0 <= n_keyframes <= n_frames:
        raise InputError(f"keyframe_ratio: {n_keyframes} keyframes for {n_frames} frames")
    return n_keyframes / n_frames


def entrance_error_m(predicted_xyz: np.ndarray | None, truth_xyz: np.ndarray) -> float | None:
    """Euclidean distance (m) between the predicted and true entrance (None when none predicted)."""
    if predicted_xyz is None:
        return None
    p, t = np.asarray(predicted_xyz, np.float64), np.asarray(truth_xyz, np.float64)
    if p.shape != (3,) or t.shape != (3,) or not (np.isfinite(p).all() and np.isfinite(t).all()):
        raise InputError(f"entrance_error_m: need finite (3,) points, got {p} and {t}")
    return float(np.linalg.norm(p - t))
