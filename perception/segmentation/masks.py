"""Mask-level operations shared by every backend: Mask-NMS and label-map conversions.

Masks are boolean (M, H, W) stacks in image pixels; scores (M,) are "higher is better".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from perception.errors import InputError
from perception.resample import resize_nearest as resize_labels

__all__ = ["Proposals", "mask_nms", "masks_from_labels", "resize_labels", "fill_unexplained"]


@dataclass(frozen=True)
class Proposals:
    """Candidate instance masks of one frame: ``masks`` (M, H, W) bool, ``scores`` (M,) float."""

    masks: np.ndarray
    scores: np.ndarray

    def __post_init__(self) -> None:
        if self.masks.ndim != 3 or self.masks.dtype != bool:
            raise InputError(f"proposal masks must be (M, H, W) bool, got {self.masks.shape} {self.masks.dtype}")
        if self.scores.shape != (len(self.masks),):
            raise InputError(f"proposal scores must be ({len(self.masks)},), got {self.scores.shape}")
        if not np.all(np.isfinite(self.scores)):
            raise InputError("proposal scores contain NaN or inf")

    def __len__(self) -> int:
        return len(self.masks)

    def subset(self, keep: np.ndarray) -> Proposals:
        return Proposals(self.masks[keep], self.scores[keep])


def mask_nms(props: Proposals, iou_threshold: float) -> Proposals:
    """Greedy Mask-NMS: best score first, drop a mask whose IoU with a kept one exceeds the threshold.

    Empty masks are dropped.  The result is sorted by descending score.
    """
    if not 0.0 <= iou_threshold <= 1.0:
        raise InputError(f"mask_nms: iou_threshold must be in [0, 1], got {iou_threshold}")
    if len(props) == 0:
        return props
    flat = props.masks.reshape(len(props), -1)
    area = flat.sum(axis=1)
    order = [int(i) for i in np.argsort(-props.scores, kind="stable") if area[i] > 0]
    if not order:
        return props.subset(np.zeros(0, int))
    if flat.sum(axis=0, dtype=np.int64).max() <= 1:  # disjoint (a partition): every IoU is 0
        return props.subset(np.asarray(order))
    f = flat[order].astype(np.float32)
    inter = f @ f.T  # (m, m) pairwise intersections
    a = area[order].astype(np.float32)
    iou = inter / np.maximum(a[:, None] + a[None, :] - inter, 1.0)
    keep: list[int] = []
    suppressed = np.zeros(len(order), bool)
    for k in range(len(order)):
        if suppressed[k]:
            continue
        keep.append(k)
        suppressed |= iou[k] > iou_threshold
    return props.subset(np.asarray(order)[keep])


def masks_from_labels(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Boolean masks (M, H, W) of every label >= 0 in ``labels`` (H, W) and the labels (M,)."""
    ids = np.unique(labels)
    ids = ids[ids >= 0]
    return labels[None] == ids[:, None, None], ids


def fill_unexplained(labels: np.ndarray, radius_px: float) -> np.ndarray:
    """``labels`` (h, w) int with every -1 pixel within ``radius_px`` (Euclidean) of a labelled
    pixel given the nearest label: closes the seams that forward–backward checks and boundary
    jitter leave between instances, while larger unexplained areas (new content) stay -1."""
    if radius_px < 0:
        raise InputError(f"fill_unexplained: radius_px must be >= 0, got {radius_px}")
    miss = labels < 0
    if radius_px == 0 or not miss.any() or miss.all():
        return labels.copy()
    dist, (iy, ix) = ndimage.distance_transform_edt(miss, return_indices=True)
    return np.where(miss & (dist <= radius_px), labels[iy, ix], labels).astype(labels.dtype)
