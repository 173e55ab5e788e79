"""SIFT features and putative matches between frame pairs (OpenCV).

Keypoints are in pixels of the *working* image (the frame resized to the backend's working
width, pixel-centre convention as :meth:`CameraModel.scaled`).  Pairs are chosen over a temporal
window plus longer strides (baseline for depth, loop-like links between survey strips); small
surveys match every pair.  Matching is exhaustive (one BLAS product per pair) with Lowe's ratio test and a
one-to-one check.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["Features", "extract_features", "root_sift", "pair_gaps", "select_pairs", "match_pair", "to_gray"]


@dataclass(frozen=True)
class Features:
    """One image's keypoints ``xy`` (M, 2) float32 working pixels and ``desc`` (M, 128) float32
    RootSIFT; ``sift`` (M, 128) the raw SIFT descriptor it came from (OpenCV's are whole numbers
    0..255, so the cache stores them as uint8 and :func:`root_sift` gives ``desc`` back bit for bit)."""

    xy: np.ndarray
    desc: np.ndarray
    gray: np.ndarray  # (h, w) uint8 working image, kept for dense stereo
    sift: np.ndarray

    def __len__(self) -> int:
        return len(self.xy)


def to_gray(image_rgb: np.ndarray, width: int, height: int) -> np.ndarray:
    """RGB uint8 (H, W, 3) → grey uint8 (height, width), area-resampled."""
    g = cv2.cvtColor(image_rgb, cv2.COLOR_RGB2GRAY)
    if g.shape != (height, width):
        g = cv2.resize(g, (width, height), interpolation=cv2.INTER_AREA)
    return g


def extract_features(gray: np.ndarray, max_features: int, contrast_threshold: float = 0.02) -> Features:
    """RootSIFT descriptors (Arandjelović & Zisserman 2012) of the strongest ``max_features``."""
    sift = cv2.SIFT_create(nfeatures=max_features, contrastThreshold=contrast_threshold)  # type: ignore[attr-defined]
    kps, raw = sift.detectAndCompute(gray, None)
    if raw is None or len(kps) == 0:
        empty = np.zeros((0, 128), np.float32)
        return Features(np.zeros((0, 2), np.float32), empty, gray, empty)
    xy = np.array([k.pt for k in kps], dtype=np.float32)
    return Features(xy, root_sift(raw), gray, raw)


def root_sift(raw: np.ndarray) -> np.ndarray:
    """RootSIFT (M, 128) float32 of raw SIFT descriptors (M, 128): L1-normalise, then square root."""
    desc = raw.astype(np.float32)
    desc /= np.maximum(desc.sum(axis=1, keepdims=True), 1e-12)
    return np.sqrt(desc)


def pair_gaps(window: int, strides: Iterable[int]) -> set[int]:
    """Frame gaps ``j - i`` matched in a survey longer than ``all_pairs_up_to``: the window and the strides.

    They depend on the gap only, so the live worker can match each frame with the earlier ones as
    it arrives, before the survey's length is known.
    """
    return set(range(1, window + 1)) | {int(s) for s in strides if s >= 1}


def select_pairs(n: int, window: int, strides: Iterable[int], all_pairs_up_to: int) -> list[tuple[int, int]]:
    """Index pairs (i, j), i < j: all pairs when ``n ≤ all_pairs_up_to``, else window ∪ strides."""
    if n <= all_pairs_up_to:
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    gaps = pair_gaps(window, strides)
    return sorted({(i, i + g) for g in gaps for i in range(n - g)})


def match_pair(f1: Features, f2: Features, ratio: float = 0.8) -> np.ndarray:
    """One-to-one nearest-neighbour matches (K, 2) passing the ratio test: indices in f1, f2.

    RootSIFT descriptors have unit L2 norm, so ``‖a − b‖² = 2 − 2 a·b`` and one float32 matrix
    product (BLAS) gives every distance; exact, and faster than a k-d tree at these sizes.
    """
    if len(f1) < 2 or len(f2) < 2:
        return np.zeros((0, 2), np.int64)
    S = f1.desc @ f2.desc.T
    rows = np.arange(len(f1))
    best = np.argmax(S, axis=1)
    s1 = S[rows, best]
    S[rows, best] = -np.inf
    s2 = S.max(axis=1)
    d1 = np.sqrt(np.maximum(2.0 - 2.0 * s1, 0.0))
    d2 = np.sqrt(np.maximum(2.0 - 2.0 * s2, 0.0))
    keep = d1 < ratio * d2
    # One-to-one: where several keypoints of f1 pick the same keypoint of f2, keep the closest.
    q, tr, sc = rows[keep], best[keep], s1[keep]
    order = np.lexsort((-sc, tr))
    first = np.ones(len(order), bool)
    first[1:] = tr[order][1:] != tr[order][:-1]
    sel = order[first]
    return np.stack([q[sel], tr[sel]], axis=1).astype(np.int64)
