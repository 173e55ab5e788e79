"""Terrain height under the flight path, for the planner's altitude floor.

Accepts a :class:`perception.types.TraversabilityMap`-like object (``x0, y0, res, height,
known``; rows along +y, cols along +x) or a callable ``h(xy (..., 2)) -> (...)`` in metres.
Unknown cells and points off the grid read as the highest known terrain plus ``unknown_margin_m``
(the planner passes ``unknown_clearance_m - min_clearance_m``), so unknown ground — which may hide
trees or masts — is overflown only at a safe altitude above anything the map has seen.
A grid's model also carries ``known_only``: the same heights with unknown ground at -inf, so the
planner can tell a floor the map measured from one it assumes.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from perception.errors import InputError

__all__ = ["TerrainModel", "as_terrain"]


class TerrainModel:
    """Terrain heights (m, world ENU z) at horizontal points; ``sample_spacing_m`` for path checks."""

    def __init__(self, height_fn: Callable[[np.ndarray], np.ndarray], sample_spacing_m: float,
                 known_only: TerrainModel | None = None) -> None:
        self._fn = height_fn
        self.sample_spacing_m = float(sample_spacing_m)
        #: Measured terrain alone (unknown ground at -inf); None where all of it is known.
        self.known_only = known_only

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        """Terrain height (...) at world points ``xy`` (..., 2)."""
        xy = np.asarray(xy, dtype=np.float64)
        h = np.asarray(self._fn(xy), dtype=np.float64)
        if h.shape != xy.shape[:-1]:
            raise InputError(f"terrain function returned shape {h.shape} for points {xy.shape}")
        return h

    def max_along_segments(self, pos: np.ndarray) -> np.ndarray:
        """Highest terrain under each chord of a path ``pos`` (K+1, ≥2) → (K,), sampled densely."""
        pos = np.asarray(pos, dtype=np.float64)[:, :2]
        seg = np.diff(pos, axis=0)
        m = max(2, int(np.ceil(np.max(np.linalg.norm(seg, axis=1), initial=0.0) / self.sample_spacing_m)) + 1)
        s = np.linspace(0.0, 1.0, m)
        pts = pos[:-1, None, :] + seg[:, None, :] * s[None, :, None]
        return self.height_at(pts).max(axis=1)

    def knot_floor(self, pos: np.ndarray) -> np.ndarray:
        """Highest terrain (K+1,) under the chords adjacent to each knot of ``pos`` (K+1, ≥2)."""
        seg = self.max_along_segments(pos)
        out = np.empty(len(seg) + 1)
        out[0], out[-1] = seg[0], seg[-1]
        out[1:-1] = np.maximum(seg[:-1], seg[1:])
        return out


def _grid_fn(grid: Any, unknown_margin_m: float = 0.0,
             unknown_m: float | None = None) -> tuple[Callable[[np.ndarray], np.ndarray], float]:
    """Height lookup of a grid and its sample spacing; unknown cells and points off the grid read
    ``unknown_m``, by default ``unknown_margin_m`` above the highest known terrain."""
    height = np.asarray(grid.height, dtype=np.float64)
    known = np.asarray(grid.known, dtype=bool) & np.isfinite(height)
    if height.ndim != 2 or known.shape != height.shape:
        raise InputError(f"terrain grid height {height.shape} and known {known.shape} must be equal 2-D shapes")
    if not known.any():
        raise InputError("terrain grid has no known cell; cannot set an altitude floor")
    res, x0, y0 = float(grid.res), float(grid.x0), float(grid.y0)
    if not res > 0:
        raise InputError(f"terrain grid resolution must be positive, got {res}")
    top = float(height[known].max()) + max(0.0, float(unknown_margin_m)) if unknown_m is None else unknown_m
    filled = np.where(known, height, top)
    rows, cols = height.shape

    def fn(xy: np.ndarray) -> np.ndarray:
        i = np.floor((xy[..., 1] - y0) / res).astype(np.int64)
        j = np.floor((xy[..., 0] - x0) / res).astype(np.int64)
        inside = (i >= 0) & (i < rows) & (j >= 0) & (j < cols)
        return np.where(inside, filled[np.clip(i, 0, rows - 1), np.clip(j, 0, cols - 1)], top)

    return fn, 0.5 * res


def as_terrain(terrain: Any, sample_spacing_m: float = 0.5, unknown_margin_m: float = 0.0) -> TerrainModel:
    """A :class:`TerrainModel` from a map-like grid, a callable, a float (flat) or a TerrainModel;
    a grid's unknown cells read ``unknown_margin_m`` above its highest known terrain."""
    if isinstance(terrain, TerrainModel):
        return terrain
    if all(hasattr(terrain, a) for a in ("x0", "y0", "res", "height", "known")):
        fn, spacing = _grid_fn(terrain, unknown_margin_m)
        measured, _ = _grid_fn(terrain, unknown_m=-np.inf)
        return TerrainModel(fn, spacing, known_only=TerrainModel(measured, spacing))
    if callable(terrain):
        return TerrainModel(terrain, sample_spacing_m)
    if isinstance(terrain, (int, float)) and np.isfinite(terrain):
        z = float(terrain)
        return TerrainModel(lambda xy: np.full(np.shape(xy)[:-1], z), 1e9)
    raise InputError(f"terrain must be a height grid, a callable or a number, got {type(terrain).__name__}")
