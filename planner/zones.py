"""Deployment-zone selection (paper Sec. IV-B.4) with footprint safety and UGV reachability.

Candidates are cells within ``r_max_m`` of the target, and at least ``entrance_keepout_m`` from it (the
opening's rim, its position error and the UAV's landing error: flat hardware beside a hatch reads as
good ground), whose whole landing footprint — every cell the disk of
``footprint_radius_m`` about the cell centre overlaps — is known, has T >= ``T_th`` everywhere, lies on the
grid, and keeps ``footprint_radius_m + res/2`` of clearance from every obstacle cell centre (the
half cell covers the obstacle cell's own extent).  All of that is one erosion of the good-cell mask
with a disk kernel (OpenCV), not a per-cell loop.

A zone's T is the **mean** T over its footprint widened by ``landing_error_m``, the disk the UGV
may actually be set down in (every footprint cell is already >= T_th, so the mean rewards a
uniformly good patch; the min would only repeat the threshold test; the widening ranks a zone at
the edge of good ground, beside cells of falling T, below one in its middle: on held-out
culvert_699 the zone on a road's edge had a gravel cell, impassable in truth, 0.56 m from its
centre).  Ranking is ``J = (1 - λ) T + λ (1 - d / r_max)`` with ``d`` the UGV's route from the cell to the entrance —
its least-cost grid path to the goal near the entrance plus the gap left there — where such a path
exists, and the horizontal distance to the target where none does (those zones are listed as
unreachable, never selected).  Zones are picked greedily in J order (ties: nearer the target, then lower row, then
lower column) and each pick suppresses every candidate closer than ``separation_m``.

Every pick gets a UGV path (:mod:`planner.reachability`); an unreachable pick stays in the ranked
list with ``reachable=False`` and its reason, and is never selected.  The first ``top_k`` picks are
the paper's top-K; if fewer than ``top_k`` of them are reachable, picking goes on among candidates
that have a grid path to the entrance, until ``top_k`` reachable zones are listed, candidates run
out, or ``MAX_LISTED_FACTOR * top_k`` zones are listed.  The selected zone is the best-ranked
reachable one.

Frames and units: world ENU metres; grid layers ``[row, col]`` with rows along +y (DESIGN.md).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from perception.config import ZoneConfig
from perception.errors import InputError, NoSafeZone
from perception.geometry import enu_to_geodetic
from perception.traversability import geometry_verdict
from perception.types import TraversabilityMap, Zone
from planner.reachability import Reachability, build_reachability

__all__ = [
    "MAX_LISTED_FACTOR",
    "ZoneSelection",
    "Candidates",
    "disk_kernel",
    "footprint_safe",
    "zone_candidates",
    "zone_score",
    "rescore",
    "greedy_order",
    "rank_zones",
    "select_zones",
]

log = logging.getLogger(__name__)

#: At most this many times ``top_k`` zones are listed while looking for reachable ones.
MAX_LISTED_FACTOR = 4


@dataclass(frozen=True)
class ZoneSelection:
    """Ranked zones and the selected one.

    ``zones`` in rank order (rank 1 first); ``selected`` the best-ranked reachable zone or None;
    ``reason`` why nothing was selected ("" when a zone was); ``target_xyz`` (3,) the entrance, world
    ENU m; ``n_candidates`` cells that passed the footprint test; ``footprint_radius_m`` and
    ``entrance_approach_m`` the settings the zones were checked with (for drawing and evaluation).
    """

    zones: tuple[Zone, ...]
    selected: Zone | None
    reason: str
    target_xyz: np.ndarray
    n_candidates: int
    footprint_radius_m: float
    entrance_approach_m: float
    timings_s: dict[str, float] = field(default_factory=dict)

    @property
    def reachable(self) -> tuple[Zone, ...]:
        """The reachable zones, in rank order."""
        return tuple(z for z in self.zones if z.reachable)


@dataclass(frozen=True)
class Candidates:
    """Candidate cells, each array (M,): ``rows``, ``cols``, world ``x``/``y`` (m), ``d`` the distance
    J uses (m: straight to the target, or the UGV route once :func:`rescore` ran), footprint-mean
    ``T`` and score ``J``; sorted best first (the greedy order)."""

    rows: np.ndarray
    cols: np.ndarray
    x: np.ndarray
    y: np.ndarray
    d: np.ndarray
    T: np.ndarray
    J: np.ndarray

    def __len__(self) -> int:
        return len(self.rows)


def disk_kernel(radius_m: float, res: float) -> np.ndarray:
    """Square uint8 kernel (2r+1, 2r+1): 1 on every cell the disk of ``radius_m`` about the middle
    cell's centre overlaps (not only those whose centre it holds: the map's cells are ``res`` wide,
    and a boundary seen one cell off must not leave a hazard just outside the kernel)."""
    r = int(np.floor(radius_m / res + 0.5 + 1e-9))
    gap = np.maximum(np.abs(np.arange(-r, r + 1)) * res - 0.5 * res, 0.0)  # centre to the cell's near edge
    return (np.hypot(gap[None, :], gap[:, None]) <= radius_m + 1e-9).astype(np.uint8)


def footprint_safe(tmap: TraversabilityMap, cfg: ZoneConfig) -> tuple[np.ndarray, np.ndarray]:
    """``(safe, T_mean)`` (rows, cols): whether the footprint disk about each cell is wholly on the grid,
    known, >= ``T_th``, certified by geometry alone (semantics cannot overrule it) and has
    ``footprint_radius_m + res/2`` clearance, and the mean T over the footprint widened by
    ``landing_error_m`` (unknown cells count 0)."""
    kernel = disk_kernel(cfg.footprint_radius_m, tmap.res)
    with np.errstate(invalid="ignore"):
        good = tmap.known & (tmap.T >= cfg.T_th) & geometry_verdict(tmap)  # geometric veto (issue 18)
        clear = tmap.clearance >= cfg.footprint_radius_m + 0.5 * tmap.res
    # Erosion with a zero border: a footprint that leaves the grid is unknown, hence unsafe.
    safe = cv2.erode(good.astype(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
    safe &= clear
    k = disk_kernel(cfg.footprint_radius_m + cfg.landing_error_m, tmap.res).astype(np.float64)
    T = np.where(tmap.known, tmap.T, 0.0).astype(np.float64)
    T_mean = cv2.filter2D(T, cv2.CV_64F, k / k.sum(), borderType=cv2.BORDER_CONSTANT)
    return safe, T_mean


def zone_score(T: np.ndarray, d: np.ndarray, cfg: ZoneConfig) -> np.ndarray:
    """``J = (1 - λ) T + λ (1 - d / r_max)`` for zone T and distance ``d`` (m) to the target."""
    return (1.0 - cfg.lam) * np.asarray(T) + cfg.lam * (1.0 - np.asarray(d) / cfg.r_max_m)


def zone_candidates(tmap: TraversabilityMap, target_xy: np.ndarray, cfg: ZoneConfig) -> Candidates:
    """Every footprint-safe cell within ``r_max_m`` of ``target_xy`` (2,), scored and sorted best first."""
    safe, T_mean = footprint_safe(tmap, cfg)
    xc, yc = tmap.cell_centres()
    d = np.hypot(xc[None, :] - target_xy[0], yc[:, None] - target_xy[1])
    rows, cols = np.nonzero(safe & (d <= cfg.r_max_m) & (d >= cfg.entrance_keepout_m))
    dd, tt = d[rows, cols], T_mean[rows, cols]
    J = zone_score(tt, dd, cfg)
    order = np.lexsort((cols, rows, dd, -J))
    return Candidates(rows[order], cols[order], xc[cols[order]], yc[rows[order]], dd[order], tt[order], J[order])


def rescore(cands: Candidates, route_m: np.ndarray, cfg: ZoneConfig) -> Candidates:
    """Candidates re-scored with ``d`` = the UGV route length ``route_m`` (M,) where finite (the
    straight distance kept where NaN: no grid path) and re-sorted best first."""
    d = np.where(np.isfinite(route_m), route_m, cands.d)
    J = zone_score(cands.T, d, cfg)
    o = np.lexsort((cands.cols, cands.rows, d, -J))
    return Candidates(cands.rows[o], cands.cols[o], cands.x[o], cands.y[o], d[o], cands.T[o], J[o])


def greedy_order(x: np.ndarray, y: np.ndarray, separation_m: float, eligible: np.ndarray, taken: np.ndarray) -> int:
    """Index of the first candidate (in the given order) that is ``eligible`` and not ``taken``/suppressed;
    -1 when none.  ``taken`` is updated in place with the pick and everything within ``separation_m``."""
    free = eligible & ~taken
    if not free.any():
        return -1
    i = int(np.argmax(free))
    taken |= np.hypot(x - x[i], y - y[i]) < separation_m
    taken[i] = True
    return i


def _zone(
    rank: int, tmap: TraversabilityMap, cands: Candidates, i: int, reach: Reachability,
    origin: tuple[float, float, float] | None,
) -> Zone:
    r, c = int(cands.rows[i]), int(cands.cols[i])
    xyz = np.array([cands.x[i], cands.y[i], float(tmap.height[r, c])])
    path = reach.path_from(r, c)
    lla = None
    if origin is not None:
        lat, lon, alt = enu_to_geodetic(xyz, origin)
        lla = (float(lat), float(lon), float(alt))
    return Zone(
        rank=rank, xyz=xyz, T=float(cands.T[i]), J=float(cands.J[i]), reachable=path.reachable,
        reason=path.reason, ugv_path_xy=path.xy, ugv_path_m=path.length_m, lat_lon_alt=lla,
        approach_m=path.approach_m,
    )


def _target(target_xyz: np.ndarray, tmap: TraversabilityMap) -> np.ndarray:
    t = np.asarray(target_xyz, dtype=np.float64).reshape(-1)
    if t.shape not in ((2,), (3,)) or not np.all(np.isfinite(t)):
        raise InputError(f"target must be a finite (x, y[, z]) in world ENU metres, got {target_xyz!r}")
    if t.shape == (2,):
        i, j = tmap.cell_of(t)
        inside = 0 <= i < tmap.shape[0] and 0 <= j < tmap.shape[1]
        z = float(tmap.height[i, j]) if inside and tmap.known[i, j] else 0.0
        t = np.array([t[0], t[1], z])
    return t


def rank_zones(
    tmap: TraversabilityMap,
    target_xyz: np.ndarray,
    cfg: ZoneConfig | None = None,
    origin: tuple[float, float, float] | None = None,
) -> ZoneSelection:
    """Ranked zones for the entrance at ``target_xyz`` (world ENU m); never raises :class:`NoSafeZone`.

    ``origin`` (lat_deg, lon_deg, alt_m) of the ENU frame adds WGS84 positions.  Use this when a
    report must list the rejected zones even if none is selected; :func:`select_zones` raises.
    """
    cfg = cfg or ZoneConfig()
    target = _target(target_xyz, tmap)
    t0 = time.perf_counter()
    cands = zone_candidates(tmap, target[:2], cfg)
    t1 = time.perf_counter()
    reach = build_reachability(tmap, target, cfg)
    cands = rescore(cands, reach.route_length_m(cands.rows, cands.cols), cfg)
    t2 = time.perf_counter()
    zones: list[Zone] = []
    if len(cands):
        taken = np.zeros(len(cands), dtype=bool)
        everyone = np.ones(len(cands), dtype=bool)
        connected: np.ndarray | None = None
        n_ok = 0
        while n_ok < cfg.top_k and len(zones) < MAX_LISTED_FACTOR * cfg.top_k:
            if len(zones) >= cfg.top_k and connected is None:
                connected = reach.connected(cands.rows, cands.cols)
            i = greedy_order(cands.x, cands.y, cfg.separation_m, everyone if connected is None else connected, taken)
            if i < 0:
                break
            z = _zone(len(zones) + 1, tmap, cands, i, reach, origin)
            zones.append(z)
            n_ok += z.reachable
    t3 = time.perf_counter()
    selected = next((z for z in zones if z.reachable), None)
    if not len(cands):
        reason = (f"no candidate: no cell {cfg.entrance_keepout_m:.1f}-{cfg.r_max_m:.1f} m from the target has a "
                  f"{cfg.footprint_radius_m:.2f} m footprint that is known, T >= T_th {cfg.T_th:.2f} and clear")
    elif selected is None:
        reason = f"none reachable: {len(zones)} zone(s) checked, first: {zones[0].reason}"
    else:
        reason = ""
    log.info("zones: %d candidates, %d listed, selected %s", len(cands), len(zones),
             "none" if selected is None else f"rank {selected.rank}")
    return ZoneSelection(
        zones=tuple(zones), selected=selected, reason=reason, target_xyz=target, n_candidates=len(cands),
        footprint_radius_m=cfg.footprint_radius_m, entrance_approach_m=cfg.entrance_approach_m,
        timings_s={"candidates": t1 - t0, "reachability": t2 - t1, "paths": t3 - t2},
    )


def select_zones(
    tmap: TraversabilityMap,
    target_xyz: np.ndarray,
    cfg: ZoneConfig | None = None,
    origin: tuple[float, float, float] | None = None,
) -> ZoneSelection:
    """:func:`rank_zones`, raising :class:`NoSafeZone` with the reason ("no candidate: ..." or
    "none reachable: ...") when no zone is selected."""
    sel = rank_zones(tmap, target_xyz, cfg, origin)
    if sel.selected is None:
        raise NoSafeZone(sel.reason)
    return sel
