"""UGV reachability from a deployment zone to the hidden entrance (paper's reachability constraints).

One minimum-cost search (SciPy's Dijkstra on the 8-connected grid, each step costing its length
times the mean of its two cells' costs) runs *from the entrance outwards*, so every zone's path is
a cheap traceback of the same cost field and every zone's UGV route length is known at once.
Cell cost is ``1 + t_weight (1 - T)`` per metre (it rises as T falls); a cell is impassable when
unknown, below ``ugv_min_T``, steeper than ``ugv_max_slope_deg``
(or of undefined slope), an obstacle (clearance 0), or within the UGV half-width of any such cell
(obstacles are inflated by ``ugv_half_width_m + res/2``, the half cell covering the blocked cell's
extent).  The entrance itself lies in an obstacle (class 10, opening) and is often lined with riprap or a
steep bank, so the UGV's goal is any passable cell within ``entrance_approach_m`` of the entrance
region (the target point and the class-10 component it belongs to) and joined to it without
crossing water (the last metres may cross riprap or a steep bank, not a stream), the nearest
preferred: the
search starts from every goal cell with an initial cost of ``APPROACH_COST_PER_M`` per metre the
cell lies short of the entrance (one virtual source node), so a path ends at whichever goal is
cheapest counting both the drive and the gap left.

Each grid path is resampled, smoothed (Gaussian, endpoints pinned by point reflection) and then
validated: it must stay on un-inflated passable ground with the body's half-width of clearance,
its along-path grade must stay within the slope limit, its length within ``ugv_max_path_m``, and
its smallest turning radius (circumradius of three consecutive samples) at least
``ugv_min_turn_radius_m``.  The first failed check is the path's ``reason``.

Frames and units: world ENU metres; grid layers ``[row, col]`` with rows along +y (DESIGN.md).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from perception.config import ZoneConfig
from perception.errors import InputError
from perception.types import TraversabilityMap

__all__ = [
    "OPENING_CLASS",
    "APPROACH_COST_PER_M",
    "OPENING_SNAP_M",
    "approach_area",
    "UgvPath",
    "Reachability",
    "blocked_cells",
    "passable_cells",
    "ugv_cost",
    "entrance_distance_m",
    "opening_distance_m",
    "build_reachability",
    "smooth_path",
    "resample_path",
    "path_length_m",
    "turn_radii_m",
    "max_grade_deg",
]

log = logging.getLogger(__name__)

#: Terrain class id of the hidden-space entrance (DESIGN.md).
OPENING_CLASS = 10

#: Initial search cost per metre a goal cell lies from the entrance: each metre of gap left weighs
#: as much as this many metres of ideal ground (cost 1 per metre), so nearer goals are preferred.
APPROACH_COST_PER_M = 3.0

#: Terrain class the final approach from the UGV's goal to the entrance may not cross (water).
WATER_CLASS = 6

#: An opening component belongs to the entrance when one of its cells lies this close to the target (m).
OPENING_SNAP_M = 1.0


@dataclass(frozen=True)
class UgvPath:
    """A validated (or rejected) UGV path from a zone to the entrance.

    ``xy`` (N, 2) world ENU metres, zone first, smoothed; empty when no grid path exists.
    ``length_m`` its length (NaN when empty); ``approach_m`` the distance from its end (the UGV's
    goal) to the entrance region (NaN when empty); ``min_turn_radius_m`` the smallest circumradius of
    three consecutive samples (``inf`` for a straight or short path); ``max_grade_deg`` the steepest
    along-path grade over ~1 m baselines; ``reason`` names the first failed check ("" if reachable).
    """

    xy: np.ndarray
    length_m: float
    reachable: bool
    reason: str
    min_turn_radius_m: float = float("inf")
    max_grade_deg: float = 0.0
    approach_m: float = float("nan")


def blocked_cells(tmap: TraversabilityMap, cfg: ZoneConfig) -> np.ndarray:
    """Cells (rows, cols) bool the UGV cannot occupy at all (before inflation): unknown, T below
    ``ugv_min_T``, slope above ``ugv_max_slope_deg`` or undefined (NaN), or an obstacle (clearance 0)."""
    with np.errstate(invalid="ignore"):
        steep = ~(tmap.slope <= cfg.ugv_max_slope_deg)  # NaN slope counts as steep
    return ~tmap.known | (tmap.T < cfg.ugv_min_T) | steep | (tmap.clearance <= 0.0)


def _inflation_m(cfg: ZoneConfig, res: float) -> float:
    return cfg.ugv_half_width_m + 0.5 * res


def passable_cells(blocked: np.ndarray, res: float, cfg: ZoneConfig) -> tuple[np.ndarray, np.ndarray]:
    """``(passable, dist_m)``: cells farther than ``ugv_half_width_m + res/2`` from every blocked cell
    centre, and the distance (m, rows x cols) from each cell centre to the nearest blocked one."""
    if blocked.all():
        dist = np.zeros(blocked.shape)
    elif not blocked.any():
        dist = np.full(blocked.shape, np.inf)
    else:
        dist = ndimage.distance_transform_edt(~blocked) * res
    return dist >= _inflation_m(cfg, res), dist


def ugv_cost(
    T: np.ndarray,
    passable: np.ndarray,
    dist_m: np.ndarray | None = None,
    inflation_m: float = 0.0,
    t_weight: float = 4.0,
    clear_weight: float = 2.0,
    clear_margin_m: float = 0.5,
) -> np.ndarray:
    """Per-metre traversal cost (rows, cols); ``inf`` on impassable cells.

    ``1 + t_weight (1 - T)`` plus, when ``dist_m`` (distance to the nearest blocked cell, m) is
    given, up to ``clear_weight`` more within ``clear_margin_m`` beyond the inflation, so paths do
    not hug obstacles and smoothing has room to round their corners.
    """
    cost = 1.0 + t_weight * (1.0 - np.clip(T, 0.0, 1.0))
    if dist_m is not None and clear_weight > 0 and clear_margin_m > 0:
        cost = cost + clear_weight * np.clip(1.0 - (dist_m - inflation_m) / clear_margin_m, 0.0, 1.0)
    return np.where(passable, cost, np.inf)


def entrance_distance_m(tmap: TraversabilityMap, target_xy: np.ndarray, snap_m: float = OPENING_SNAP_M) -> np.ndarray:
    """Distance (m, rows x cols) from each cell centre to the entrance region.

    The region is the target point plus every class-10 (opening) 8-connected component with a cell
    within ``snap_m`` of it — the detected target may sit anywhere on the opening.
    """
    opening = tmap.known & (tmap.class_id == OPENING_CLASS)
    return opening_distance_m(opening, tmap.x0, tmap.y0, tmap.res, target_xy, snap_m)


def approach_area(tmap: TraversabilityMap, dist_m: np.ndarray, approach_m: float) -> np.ndarray:
    """Cells (rows, cols) bool within ``approach_m`` of the entrance region (``dist_m`` from
    :func:`entrance_distance_m`) and 8-connected to it through such cells that are not known water."""
    water = tmap.known & (tmap.class_id == WATER_CLASS)
    area = (dist_m <= approach_m) & ~water
    labels, _ = ndimage.label(area, structure=np.ones((3, 3), dtype=bool))
    seed = area & (dist_m <= tmap.res)  # the entrance region and the target's own cell
    keep = np.unique(labels[seed])
    return np.isin(labels, keep[keep > 0])


def opening_distance_m(
    opening: np.ndarray, x0: float, y0: float, res: float, target_xy: np.ndarray, snap_m: float = OPENING_SNAP_M
) -> np.ndarray:
    """:func:`entrance_distance_m` on any grid (rows along +y at ``x0, y0, res``) given its opening
    mask (rows, cols) bool — shared with the ground-truth check so both use one definition."""
    rows, cols = opening.shape
    xc = x0 + (np.arange(cols) + 0.5) * res
    yc = y0 + (np.arange(rows) + 0.5) * res
    dist = np.hypot(xc[None, :] - target_xy[0], yc[:, None] - target_xy[1])
    if opening.any():
        labels, _ = ndimage.label(opening, structure=np.ones((3, 3), dtype=bool))
        near = np.unique(labels[opening & (dist <= snap_m)])
        region = np.isin(labels, near[near > 0])
        if region.any():
            dist = np.minimum(dist, ndimage.distance_transform_edt(~region) * res)
    return dist


def resample_path(xy: np.ndarray, ds: float) -> np.ndarray:
    """Polyline (N, 2) resampled at uniform arc-length spacing ``<= ds`` metres, both ends kept."""
    xy = np.asarray(xy, dtype=np.float64)
    if len(xy) < 2:
        return xy.copy()
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    if s[-1] <= 0:
        return xy[:1].copy()
    n = int(np.ceil(s[-1] / ds)) + 1
    q = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(q, s, xy[:, 0]), np.interp(q, s, xy[:, 1])], axis=1)


def smooth_path(xy: np.ndarray, sigma_m: float, ds: float) -> np.ndarray:
    """Resample at ``ds`` and Gaussian-smooth with ``sigma_m`` (m); the endpoints stay exactly fixed.

    The ends are padded by point reflection (``2 p0 - p_k``), which a symmetric kernel maps back to
    ``p0``, so straight runs stay straight and the path still starts at the zone and ends at the goal.
    """
    p = resample_path(xy, ds)
    n = len(p)
    sigma = sigma_m / ds
    if n < 3 or sigma <= 0:
        return p
    pad = int(min(n - 1, np.ceil(4.0 * sigma)))
    head = 2.0 * p[0] - p[1 : pad + 1][::-1]
    tail = 2.0 * p[-1] - p[-pad - 1 : -1][::-1]
    padded = np.concatenate([head, p, tail])
    out = ndimage.gaussian_filter1d(padded, sigma, axis=0, mode="nearest")[pad : pad + n]
    out[0], out[-1] = p[0], p[-1]
    return out


def path_length_m(xy: np.ndarray) -> float:
    """Length (m) of a polyline (N, 2); 0 for fewer than two points."""
    xy = np.asarray(xy, dtype=np.float64)
    return float(np.hypot(*np.diff(xy, axis=0).T).sum()) if len(xy) >= 2 else 0.0


def turn_radii_m(xy: np.ndarray) -> np.ndarray:
    """Circumradius (N-2,) in metres of every three consecutive points of a polyline (N, 2).

    ``R = abc / (4 area)``; collinear triples give ``inf``.  Empty for fewer than three points.
    """
    xy = np.asarray(xy, dtype=np.float64)
    if len(xy) < 3:
        return np.zeros(0)
    p0, p1, p2 = xy[:-2], xy[1:-1], xy[2:]
    a = np.hypot(*(p1 - p0).T)
    b = np.hypot(*(p2 - p1).T)
    c = np.hypot(*(p2 - p0).T)
    cross = np.abs((p1 - p0)[:, 0] * (p2 - p0)[:, 1] - (p1 - p0)[:, 1] * (p2 - p0)[:, 0])  # 2 * area
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(cross > 1e-12 * np.maximum(a * b, 1e-300), a * b * c / (2.0 * cross), np.inf)
    return r


def max_grade_deg(xy: np.ndarray, tmap: TraversabilityMap, baseline_m: float = 1.0) -> float:
    """Steepest along-path grade (deg) of a polyline (N, 2) over the map's height, ~``baseline_m`` apart."""
    p = resample_path(xy, 0.5 * tmap.res)
    if len(p) < 2:
        return 0.0
    rows, cols = tmap.cell_of(p)
    rows = np.clip(rows, 0, tmap.shape[0] - 1)
    cols = np.clip(cols, 0, tmap.shape[1] - 1)
    h = tmap.height[rows, cols]
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
    step = max(1, int(round(baseline_m / (0.5 * tmap.res))))
    step = min(step, len(p) - 1)
    dh = np.abs(h[step:] - h[:-step])
    dl = s[step:] - s[:-step]
    with np.errstate(invalid="ignore", divide="ignore"):
        g = np.degrees(np.arctan2(dh, dl))
    return float(np.nanmax(g)) if np.isfinite(g).any() else 0.0


_STEPS = ((0, 1), (1, 0), (1, 1), (1, -1))  # each undirected 8-neighbour step once


def _grid_graph(cost: np.ndarray, res: float, source_w: np.ndarray) -> coo_matrix:
    """Undirected graph of a (rows, cols) per-metre cost grid: node ``r * cols + c`` per cell, one
    edge per 8-neighbour step between finite-cost cells weighing ``length * mean cost``, plus a
    virtual source node (the last index) with an edge of weight ``source_w`` to every cell where it
    is finite (the goal cells and their initial costs)."""
    rows, cols = cost.shape
    n = rows * cols
    idx = np.arange(n).reshape(rows, cols)
    src, dst, wts = [], [], []
    for dr, dc in _STEPS:
        ra = slice(0, rows - dr)
        ca = slice(max(0, -dc), cols - max(0, dc))
        cb = slice(max(0, dc), cols + min(0, dc))
        a, b = cost[ra, ca], cost[dr:, cb]
        ok = np.isfinite(a) & np.isfinite(b)
        src.append(idx[ra, ca][ok])
        dst.append(idx[dr:, cb][ok])
        wts.append(0.5 * (a[ok] + b[ok]) * res * np.hypot(dr, dc))
    goals = np.flatnonzero(np.isfinite(source_w))
    src.append(np.full(len(goals), n))
    dst.append(goals)
    wts.append(source_w.ravel()[goals] + 1e-9)  # an explicit zero would read as no edge
    return coo_matrix((np.concatenate(wts), (np.concatenate(src), np.concatenate(dst))), shape=(n + 1, n + 1))


def _tree_walk(pred: np.ndarray, step_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(root, length_m)`` (n,) of every node of a shortest-path tree: the node its traceback ends at
    (a goal cell, whose predecessor is the virtual source, or itself when unreached) and the length
    of that traceback, by pointer doubling; ``pred`` (n,) predecessors (``>= n`` or negative for
    none), ``step_m`` (n,) each node's step length to its predecessor."""
    n = len(pred)
    par = np.asarray(pred, dtype=np.int64).copy()
    own = (par < 0) | (par >= n)
    par[own] = np.flatnonzero(own)
    length = np.where(own, 0.0, step_m)
    for _ in range(64):  # 2^64 steps covers any path
        nxt = par[par]
        if np.array_equal(nxt, par):
            break
        length = length + length[par]
        par = nxt
    return par, length


class Reachability:
    """The cost-to-entrance field of one map; :meth:`path_from` gives a zone's validated path.

    Built by :func:`build_reachability`.  ``reason`` is non-empty when the entrance has no passable
    cell within the approach distance, in which case every path is unreachable with that reason.
    ``cumulative`` (window rows, cols) is the search cost to the entrance (``inf`` unreached),
    ``route_m`` the grid route length to the goal plus the goal's gap to the entrance (m) and
    ``approach_m`` that gap, along each cell's least-cost route.
    """

    def __init__(
        self,
        tmap: TraversabilityMap,
        cfg: ZoneConfig,
        window: tuple[int, int, int, int],
        blocked: np.ndarray,
        passable: np.ndarray,
        clear_m: np.ndarray,
        reason: str,
        sigma_m: float,
        reach_radius_m: float = float("inf"),
        search: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> None:
        self.tmap, self.cfg = tmap, cfg
        self.r0, self.r1, self.c0, self.c1 = window
        self.blocked, self.passable, self.clear_m = blocked, passable, clear_m
        self.reason = reason
        self.sigma_m = sigma_m
        self.reach_radius_m = reach_radius_m
        shape = (max(self.r1 - self.r0, 0), max(self.c1 - self.c0, 0))
        if search is None:
            search = (np.full(shape, np.inf), np.full(shape, np.nan), np.full(shape, np.nan),
                      np.full(shape[0] * shape[1], -9999))
        self.cumulative, self.route_m, self.approach_m, self._pred = search

    def connected(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Whether each cell (rows, cols of the full map) has a finite-cost grid path to the entrance."""
        return np.isfinite(self._window_values(self.cumulative, rows, cols, np.inf))

    def route_length_m(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """UGV route length (m) of each cell (full-map rows, cols): its least-cost grid path to the goal
        plus the goal's remaining gap to the entrance; NaN where no path exists."""
        return self._window_values(self.route_m, rows, cols, np.nan)

    def _window_values(self, layer: np.ndarray, rows: np.ndarray, cols: np.ndarray, fill: float) -> np.ndarray:
        rows, cols = np.asarray(rows), np.asarray(cols)
        inside = (rows >= self.r0) & (rows < self.r1) & (cols >= self.c0) & (cols < self.c1)
        out = np.full(rows.shape, fill, dtype=np.float64)
        if not self.reason:
            out[inside] = layer[rows[inside] - self.r0, cols[inside] - self.c0]
        return out

    def _xy(self, cells: np.ndarray) -> np.ndarray:
        res = self.tmap.res
        return np.stack(
            [self.tmap.x0 + (cells[:, 1] + 0.5) * res, self.tmap.y0 + (cells[:, 0] + 0.5) * res], axis=1
        )

    def _traceback(self, row: int, col: int) -> np.ndarray:
        """Window cells (M, 2) of the least-cost path from window cell (row, col) to its goal cell."""
        w = self.c1 - self.c0
        n = self.cumulative.size
        node, out = row * w + col, []
        while 0 <= node < n:
            out.append((node // w, node % w))
            node = int(self._pred[node])
        return np.asarray(out, dtype=np.int64)

    def path_from(self, row: int, col: int) -> UgvPath:
        """The smoothed, validated path from map cell (row, col) to the UGV's goal near the entrance."""
        cfg, tmap = self.cfg, self.tmap
        empty = np.zeros((0, 2))
        if self.reason:
            return UgvPath(empty, float("nan"), False, self.reason)
        if not self.passable[row, col]:
            return UgvPath(empty, float("nan"), False,
                           f"zone cell ({row}, {col}) is impassable for the UGV "
                           f"(within {_inflation_m(cfg, tmap.res):.2f} m of a blocked cell)")
        if not (self.r0 <= row < self.r1 and self.c0 <= col < self.c1):
            return UgvPath(empty, float("nan"), False,
                           f"zone cell ({row}, {col}) lies outside the reachability search window "
                           f"({self.reach_radius_m:.1f} m about the entrance)")
        if not self.connected(np.array([row]), np.array([col]))[0]:
            return UgvPath(empty, float("nan"), False,
                           f"no passable path to the entrance within {self.reach_radius_m:.1f} m of it")
        cells = self._traceback(row - self.r0, col - self.c0) + [self.r0, self.c0]
        approach = float(self.approach_m[row - self.r0, col - self.c0])
        raw = self._xy(cells)
        if len(raw) == 1:  # the zone is itself a goal cell
            raw = np.vstack([raw, raw])
        # Smooth as much as clearance allows: halve the smoothing length until the path keeps the
        # UGV's half-width from blocked ground (sigma 0 is the grid path itself).
        for sigma in (self.sigma_m, 0.5 * self.sigma_m, 0.25 * self.sigma_m, 0.0):
            xy = smooth_path(raw, sigma, 0.5 * tmap.res)
            rr, cc = tmap.cell_of(xy)
            rr = np.clip(rr, 0, tmap.shape[0] - 1)
            cc = np.clip(cc, 0, tmap.shape[1] - 1)
            bad = self.blocked[rr, cc] | (self.clear_m[rr, cc] < cfg.ugv_half_width_m)
            if not bad.any():
                break
        length = path_length_m(xy)
        radii = turn_radii_m(xy)
        r_min = float(radii.min()) if radii.size else float("inf")
        grade = max_grade_deg(xy, tmap)

        def fail(reason: str) -> UgvPath:
            return UgvPath(xy, length, False, reason, r_min, grade, approach)

        if bad.any():
            k = int(np.argmax(bad))
            return fail(f"path passes within {cfg.ugv_half_width_m:.2f} m of impassable ground "
                        f"at ({xy[k, 0]:.2f}, {xy[k, 1]:.2f})")
        if grade > cfg.ugv_max_slope_deg:
            return fail(f"path grade {grade:.1f} deg exceeds ugv_max_slope_deg {cfg.ugv_max_slope_deg:.1f}")
        if length > cfg.ugv_max_path_m:
            return fail(f"path {length:.1f} m exceeds ugv_max_path_m {cfg.ugv_max_path_m:.1f} m")
        if r_min < cfg.ugv_min_turn_radius_m:
            return fail(f"turn radius {r_min:.2f} m below ugv_min_turn_radius_m {cfg.ugv_min_turn_radius_m:.2f} m")
        return UgvPath(xy, length, True, "", r_min, grade, approach)


def build_reachability(
    tmap: TraversabilityMap,
    target_xyz: np.ndarray,
    cfg: ZoneConfig,
    reach_radius_m: float | None = None,
    t_weight: float = 4.0,
    sigma_m: float = 0.5,
) -> Reachability:
    """Cost-to-entrance field of ``tmap`` for the entrance at ``target_xyz`` (world ENU m, (2,) or (3,)).

    The search is cropped to the square of half-side ``reach_radius_m`` about the target (default:
    ``(1.2 ugv_max_path_m + r_max_m + entrance_approach_m) / 2``, which holds every path short enough
    to pass from a zone within r_max).  ``t_weight`` scales the cost of low T; ``sigma_m`` is the
    path smoothing length.
    """
    target = np.asarray(target_xyz, dtype=np.float64).reshape(-1)
    if target.shape not in ((2,), (3,)) or not np.all(np.isfinite(target)):
        raise InputError(f"target must be a finite (x, y[, z]) in world ENU metres, got {target_xyz!r}")
    approach_m = cfg.entrance_approach_m
    if reach_radius_m is None:
        reach_radius_m = 0.5 * (1.2 * cfg.ugv_max_path_m + cfg.r_max_m + approach_m)
    rows, cols = tmap.shape
    ti, tj = tmap.cell_of(target[:2])
    half = int(np.ceil(reach_radius_m / tmap.res)) + 2
    r0, r1 = max(0, int(ti) - half), min(rows, int(ti) + half + 1)
    c0, c1 = max(0, int(tj) - half), min(cols, int(tj) + half + 1)
    window = (r0, r1, c0, c1)
    blocked = blocked_cells(tmap, cfg)
    passable, clear_m = passable_cells(blocked, tmap.res, cfg)
    if r1 <= r0 or c1 <= c0:
        return Reachability(tmap, cfg, window, blocked, passable, clear_m,
                            f"entrance ({target[0]:.2f}, {target[1]:.2f}) is too far from the map", sigma_m)
    dist = entrance_distance_m(tmap, target[:2])
    win = (slice(r0, r1), slice(c0, c1))
    goal = (passable & approach_area(tmap, dist, approach_m))[win]
    if not goal.any():
        near = dist[passable]
        nearest = f"nearest {near.min():.2f} m" if near.size else "none on the map"
        return Reachability(tmap, cfg, window, blocked, passable, clear_m,
                            f"no passable cell within entrance_approach_m {approach_m:.2f} m "
                            f"of the entrance on its side of any water ({nearest})", sigma_m)
    cost = ugv_cost(tmap.T[win], passable[win], clear_m[win], _inflation_m(cfg, tmap.res), t_weight)
    gap = dist[win]
    source_w = np.where(goal, APPROACH_COST_PER_M * gap, np.inf)
    graph = _grid_graph(cost, tmap.res, source_w)
    n = cost.size
    total, pred = dijkstra(graph, directed=False, indices=n, return_predecessors=True)
    # Route length and goal along the least-cost tree, from each node's step to its predecessor.
    pred = np.asarray(pred[:n], dtype=np.int64)
    w = c1 - c0
    node = np.arange(n)
    has = (pred >= 0) & (pred < n)
    step = np.zeros(n)
    step[has] = np.hypot(node[has] // w - pred[has] // w, node[has] % w - pred[has] % w) * tmap.res
    root, length = _tree_walk(pred, step)
    reached = np.isfinite(total[:n])
    gap_end = np.where(reached, gap.ravel()[root], np.nan)
    cumulative = np.where(reached, total[:n], np.inf).reshape(cost.shape)
    route = (length + gap_end).reshape(cost.shape)
    log.debug("reachability: %d goal cells within %.1f m, window %dx%d", int(goal.sum()), approach_m,
              r1 - r0, c1 - c0)
    return Reachability(tmap, cfg, window, blocked, passable, clear_m, "", sigma_m, reach_radius_m,
                        (cumulative, route, gap_end.reshape(cost.shape), pred))
