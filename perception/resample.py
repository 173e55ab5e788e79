"""Nearest-neighbour resampling of per-pixel maps between resolutions (labels, depth, confidence).

Stages keep their maps at the resolution they compute them at; a consumer at another resolution
reads them through :func:`resize_nearest` (or :func:`sample_index` for single pixels), pixel
centres aligned: pixel ``i`` of an ``n``-pixel axis covers ``[i, i + 1) * n_src / n`` of the source.
"""

from __future__ import annotations

import numpy as np

__all__ = ["resize_nearest", "sample_index"]


def sample_index(n_dst: int, n_src: int) -> np.ndarray:
    """Source index (n_dst,) int64 of each destination pixel along one axis."""
    return np.minimum(((np.arange(n_dst) + 0.5) * n_src / n_dst).astype(np.int64), n_src - 1)


def resize_nearest(maps: np.ndarray, height: int, width: int) -> np.ndarray:
    """Nearest-neighbour resize of (..., h, w) maps to (..., height, width)."""
    h, w = maps.shape[-2:]
    return maps[..., sample_index(height, h)[:, None], sample_index(width, w)[None, :]]
