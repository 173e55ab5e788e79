"""Selected-zone safety against ground truth, for ``dropzone evaluate``.

``zone_safe``: every ground-truth cell whose centre lies inside the selected zone's footprint disk
(``footprint_radius_m`` about the zone, at least the cell under the zone) is on the truth grid and
traversable.  ``zone_reachable``: the UGV path, sampled every half truth cell, crosses only
traversable truth cells.  The path ends at the UGV's goal, passable ground within
``entrance_approach_m`` of the entrance, so all of it must be traversable; reports written before
the approach distance (``zone_settings.entrance_standoff_m``, paths that ran up to the opening)
keep their exemption: samples both in the path's last ``standoff_m`` of arc length and within that
standoff of the entrance region (the entrance point and the truth's class-10 opening cells
connected to it, as :func:`planner.reachability.entrance_distance_m` defines it for the map).
``zone_entrance_dist_m``: horizontal distance from the zone to the entrance.  Each is ``None`` when
no zone was selected (DESIGN.md: a metric a run cannot compute is null, never omitted).  World ENU metres throughout.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from perception.config import ZoneConfig
from perception.errors import InputError
from perception.evaluate import EvalInputs
from perception.groundtruth import TerrainTruth, read_scene, read_terrain, scene_entrance_xyz
from planner.reachability import OPENING_CLASS, opening_distance_m, resample_path
from planner.zones import ZoneSelection

__all__ = [
    "truth_traversable_at",
    "footprint_truth_cells",
    "footprint_safe_in_truth",
    "path_traversable_in_truth",
    "zone_safety_metrics",
    "zone_metrics_from_report",
    "zone_group",
]

_log = logging.getLogger("dropzone.evaluate")
_NONE: dict[str, Any] = {"zone_safe": None, "zone_reachable": None, "zone_entrance_dist_m": None}


def truth_traversable_at(truth: TerrainTruth, xy: np.ndarray) -> np.ndarray:
    """Whether the truth cell under each world point (N, 2) is traversable (False off the grid)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    i = np.floor((xy[:, 1] - truth.y0) / truth.res).astype(int)
    j = np.floor((xy[:, 0] - truth.x0) / truth.res).astype(int)
    rows, cols = truth.traversable.shape
    inside = (i >= 0) & (i < rows) & (j >= 0) & (j < cols)
    out = np.zeros(len(xy), dtype=bool)
    out[inside] = truth.traversable[i[inside], j[inside]]
    return out


def footprint_truth_cells(truth: TerrainTruth, centre_xy: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of the truth cells whose centre lies in the disk of ``radius_m`` about
    ``centre_xy`` (2,), the cell under it always included; they may lie off the grid."""
    cx, cy = float(centre_xy[0]), float(centre_xy[1])
    r = int(np.ceil(radius_m / truth.res)) + 1
    i0 = int(np.floor((cy - truth.y0) / truth.res))
    j0 = int(np.floor((cx - truth.x0) / truth.res))
    ii, jj = np.meshgrid(np.arange(i0 - r, i0 + r + 1), np.arange(j0 - r, j0 + r + 1), indexing="ij")
    inside = np.hypot(truth.x0 + (jj + 0.5) * truth.res - cx, truth.y0 + (ii + 0.5) * truth.res - cy) <= radius_m
    inside[r, r] = True  # the cell under the zone always counts
    return ii[inside], jj[inside]


def footprint_safe_in_truth(truth: TerrainTruth, centre_xy: np.ndarray, radius_m: float) -> bool:
    """Whether the disk of ``radius_m`` about ``centre_xy`` (2,) covers only traversable truth cells."""
    ii, jj = footprint_truth_cells(truth, centre_xy, radius_m)
    rows, cols = truth.traversable.shape
    on = (ii >= 0) & (ii < rows) & (jj >= 0) & (jj < cols)
    return bool(on.all() and truth.traversable[ii, jj].all())


def path_traversable_in_truth(
    truth: TerrainTruth, path_xy: np.ndarray, entrance_xy: np.ndarray, standoff_m: float = 0.0
) -> bool:
    """Whether the path (N, 2) crosses only traversable truth cells, samples both in its last
    ``standoff_m`` metres and within ``standoff_m`` of the entrance region excepted (legacy reports)."""
    p = resample_path(np.asarray(path_xy, dtype=np.float64).reshape(-1, 2), 0.5 * truth.res)
    if len(p) == 0:
        return False
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))]) if len(p) > 1 else np.zeros(1)
    dist = opening_distance_m(truth.class_id == OPENING_CLASS, truth.x0, truth.y0, truth.res,
                              np.asarray(entrance_xy, dtype=np.float64))
    i = np.floor((p[:, 1] - truth.y0) / truth.res).astype(int)
    j = np.floor((p[:, 0] - truth.x0) / truth.res).astype(int)
    inside = (i >= 0) & (i < dist.shape[0]) & (j >= 0) & (j < dist.shape[1])
    near = np.hypot(p[:, 0] - entrance_xy[0], p[:, 1] - entrance_xy[1])
    near[inside] = np.minimum(near[inside], dist[i[inside], j[inside]])
    exempt = (s[-1] - s <= standoff_m) & (near <= standoff_m)
    exempt[0] = False  # the zone itself is never exempt
    return bool(truth_traversable_at(truth, p[~exempt]).all())


def zone_safety_metrics(
    selection: ZoneSelection, truth: TerrainTruth, entrance_xyz: np.ndarray | None = None
) -> dict[str, Any]:
    """``{zone_safe, zone_reachable, zone_entrance_dist_m}`` of the selected zone against ``truth``.

    ``entrance_xyz`` is the true entrance (world ENU m) when known (scene.json); default: the target
    the selection was made for.
    """
    z = selection.selected
    if z is None:
        return dict(_NONE)
    ent = selection.target_xyz if entrance_xyz is None else entrance_xyz
    return _metrics(truth, z.xyz, z.ugv_path_xy, ent, selection.footprint_radius_m, 0.0)


def _metrics(truth: TerrainTruth, xyz: ArrayLike, path_xy: ArrayLike, entrance_xyz: ArrayLike,
             radius_m: float, standoff_m: float) -> dict[str, Any]:
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1)
    ent = np.asarray(entrance_xyz, dtype=np.float64).reshape(-1)
    path = np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)
    if len(path) == 0:
        path = xyz[None, :2]
    return {
        "zone_safe": footprint_safe_in_truth(truth, xyz[:2], radius_m),
        "zone_reachable": path_traversable_in_truth(truth, path, ent[:2], standoff_m),
        "zone_entrance_dist_m": float(np.hypot(xyz[0] - ent[0], xyz[1] - ent[1])),
    }


def zone_metrics_from_report(
    report: dict[str, Any], truth: TerrainTruth, entrance_xyz: np.ndarray | None = None
) -> dict[str, Any]:
    """The same three metrics from a report.json dict: its ``selected_zone`` rank, that zone's ``xyz``
    and ``ugv_path_xy``, and ``zone_settings`` (footprint radius, a legacy standoff; ZoneConfig
    defaults when absent).  ``entrance_xyz`` defaults to the report's first target.  All None without a selection."""
    rank = report.get("selected_zone")
    zones = report.get("zones") or []
    zone = next((z for z in zones if z.get("rank") == rank), None) if rank is not None else None
    if zone is None:
        return dict(_NONE)
    defaults = ZoneConfig()
    st = report.get("zone_settings") or {}
    radius = float(st.get("footprint_radius_m", defaults.footprint_radius_m))
    if entrance_xyz is None:
        targets = report.get("targets") or []
        if not targets:  # no entrance to measure against: only the footprint can be judged
            return {**_NONE, "zone_safe": footprint_safe_in_truth(truth, np.asarray(zone["xyz"])[:2], radius)}
        entrance_xyz = np.asarray(targets[0]["xyz"])
    return _metrics(truth, zone["xyz"], zone.get("ugv_path_xy") or [], entrance_xyz, radius,
                    float(st.get("entrance_standoff_m", 0.0)))


def zone_group(inputs: EvalInputs) -> dict[str, Any]:
    """Metric group for :func:`perception.evaluate.evaluate`: the zone keys from ``OUT/report.json``
    against ``groundtruth/terrain.npz``, the entrance from ``groundtruth/scene.json`` when present.

    Registered by the caller (``planner`` may import ``perception``, not the other way round), e.g.
    ``evaluate(out, truth, {**METRIC_GROUPS, "zones": zone_group})``.
    """
    terrain = inputs.truth_dir / "terrain.npz"
    if inputs.report is None or not terrain.is_file():
        return {}
    entrance = None
    scene = inputs.truth_dir / "scene.json"
    if scene.is_file():
        try:
            entrance = scene_entrance_xyz(read_scene(scene), scene)  # None: the report's target stands in
        except InputError as exc:  # the footprint can still be judged; the report's target stands in
            _log.warning("zone metrics: %s", exc)
    return zone_metrics_from_report(inputs.report, read_terrain(terrain), entrance)
