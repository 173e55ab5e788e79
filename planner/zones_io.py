"""Zone outputs: ``OUT/zones.geojson`` (WGS84), the ``zones`` list of report.json, and a PNG overlay.

Positions in :class:`~planner.zones.ZoneSelection` are world ENU metres; the GeoJSON converts them
about the survey's geodetic origin ``(lat_deg, lon_deg, alt_m)`` (RFC 7946: coordinates are
``[lon, lat(, alt)]``).  Every file is written atomically (:mod:`perception.atomic`).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from perception import atomic
from perception.errors import InputError
from perception.geometry import enu_to_geodetic
from perception.types import TraversabilityMap, Zone
from planner.zones import ZoneSelection

__all__ = [
    "zone_dict",
    "zones_report",
    "zone_settings",
    "zones_geojson",
    "write_zones_geojson",
    "render_zones",
    "draw_zones_png",
]


def _num(v: float) -> float | None:
    """JSON-safe float: NaN/inf become None (report.json is written with ``allow_nan=False``)."""
    return float(v) if math.isfinite(v) else None


def zone_dict(zone: Zone) -> dict[str, Any]:
    """One zone as report.json holds it: rank, xyz (ENU m), lat/lon/alt (None without an origin),
    T, J, reachable, ugv_path_m and approach_m (how far short of the entrance the path ends; None
    without a path), reason, and ugv_path_xy (the smoothed path
    polyline, ENU m rounded to mm, zone first; ``dropzone evaluate`` checks it against ground truth)."""
    lat, lon, alt = zone.lat_lon_alt if zone.lat_lon_alt is not None else (None, None, None)
    return {
        "rank": int(zone.rank),
        "xyz": [float(v) for v in zone.xyz],
        "lat": lat, "lon": lon, "alt": alt,
        "T": float(zone.T), "J": float(zone.J),
        "reachable": bool(zone.reachable),
        "ugv_path_m": _num(zone.ugv_path_m),
        "approach_m": _num(zone.approach_m),
        "reason": zone.reason,
        "ugv_path_xy": np.round(np.asarray(zone.ugv_path_xy, dtype=np.float64), 3).tolist(),
    }


def zones_report(selection: ZoneSelection) -> list[dict[str, Any]]:
    """The ``zones`` list of report.json, in rank order."""
    return [zone_dict(z) for z in selection.zones]


def zone_settings(selection: ZoneSelection) -> dict[str, float]:
    """The settings ``dropzone evaluate`` needs to re-check the selected zone (report.json ``zone_settings``)."""
    return {"footprint_radius_m": float(selection.footprint_radius_m),
            "entrance_approach_m": float(selection.entrance_approach_m)}


def _origin(origin: tuple[float, float, float] | None) -> tuple[float, float, float]:
    if origin is None:
        raise InputError("zones.geojson needs the survey's geodetic origin (lat, lon, alt); the bundle has none")
    o = tuple(float(v) for v in origin)
    if len(o) != 3 or not all(math.isfinite(v) for v in o) or not (-90 <= o[0] <= 90 and -180 <= o[1] <= 180):
        raise InputError(f"geodetic origin must be finite (lat_deg, lon_deg, alt_m), got {origin!r}")
    return o  # type: ignore[return-value]


def _lonlat(xyz: np.ndarray, origin: tuple[float, float, float], with_alt: bool) -> list:
    lla = enu_to_geodetic(np.asarray(xyz, dtype=np.float64), origin)
    cols = [1, 0, 2] if with_alt else [1, 0]
    return np.round(lla[..., cols], 9).tolist()


def zones_geojson(selection: ZoneSelection, origin: tuple[float, float, float]) -> dict[str, Any]:
    """A GeoJSON FeatureCollection: the entrance point, one Point per zone (properties ``kind="zone"``,
    rank, T, J, reachable, selected, ugv_path_m, reason) and one LineString per UGV path
    (``kind="ugv_path"``, rank, reachable, length_m)."""
    o = _origin(origin)
    sel_rank = selection.selected.rank if selection.selected is not None else None
    feats: list[dict[str, Any]] = [{
        "type": "Feature",
        "geometry": {"type": "Point", "coordinates": _lonlat(selection.target_xyz, o, True)},
        "properties": {"kind": "entrance"},
    }]
    for z in selection.zones:
        d = zone_dict(z)
        del d["ugv_path_xy"]  # the LineString features carry the paths
        feats.append({
            "type": "Feature",
            "geometry": {"type": "Point", "coordinates": _lonlat(z.xyz, o, True)},
            "properties": {
                "kind": "zone", "rank": d["rank"], "T": d["T"], "J": d["J"], "reachable": d["reachable"],
                "selected": z.rank == sel_rank, "ugv_path_m": d["ugv_path_m"], "reason": d["reason"],
            },
        })
    for z in selection.zones:
        if len(z.ugv_path_xy) < 2:
            continue
        xyz = np.column_stack([z.ugv_path_xy, np.full(len(z.ugv_path_xy), z.xyz[2])])
        feats.append({
            "type": "Feature",
            "geometry": {"type": "LineString", "coordinates": _lonlat(xyz, o, False)},
            "properties": {"kind": "ugv_path", "rank": int(z.rank), "reachable": bool(z.reachable),
                           "length_m": _num(z.ugv_path_m)},
        })
    return {"type": "FeatureCollection", "features": feats}


def write_zones_geojson(selection: ZoneSelection, path: str | Path, origin: tuple[float, float, float]) -> Path:
    """Write :func:`zones_geojson` to ``path`` atomically."""
    return atomic.write_json(path, zones_geojson(selection, origin))


_REACHABLE = (40, 200, 40)
_UNREACHABLE = (230, 40, 40)
_SELECTED = (255, 255, 255)
_TARGET = (255, 0, 255)


def render_zones(tmap: TraversabilityMap, selection: ZoneSelection, target_xyz: np.ndarray,
                 min_size_px: int = 600) -> np.ndarray:
    """RGB image (H, W, 3) uint8: T (viridis, unknown grey) with north up, zone footprints (green
    reachable, red not, white ring on the selected one), rank labels, UGV paths, the target and the
    approach circle (``entrance_approach_m`` about it, labelled)."""
    rows, cols = tmap.shape
    scale = max(1, int(np.ceil(min_size_px / max(rows, cols))))
    t8 = (np.clip(np.where(tmap.known, tmap.T, 0.0), 0.0, 1.0) * 255).astype(np.uint8)
    img = cv2.cvtColor(cv2.applyColorMap(t8, cv2.COLORMAP_VIRIDIS), cv2.COLOR_BGR2RGB)
    img[~tmap.known] = (90, 90, 90)
    img = np.ascontiguousarray(np.flipud(cv2.resize(img, (cols * scale, rows * scale),
                                                     interpolation=cv2.INTER_NEAREST)))
    h = rows * scale

    def px(xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        u = (xy[:, 0] - tmap.x0) / tmap.res * scale
        v = h - (xy[:, 1] - tmap.y0) / tmap.res * scale
        return np.round(np.stack([u, v], axis=1)).astype(np.int32)

    r_px = max(2, int(round(selection.footprint_radius_m / tmap.res * scale)))
    for z in reversed(selection.zones):  # best drawn last, on top
        colour = _REACHABLE if z.reachable else _UNREACHABLE
        if len(z.ugv_path_xy) >= 2:
            cv2.polylines(img, [px(z.ugv_path_xy)], False, colour, max(1, scale // 2), cv2.LINE_AA)
        c = tuple(int(v) for v in px(z.xyz[:2])[0])
        cv2.circle(img, c, r_px, colour, max(1, scale // 2), cv2.LINE_AA)
        if selection.selected is not None and z.rank == selection.selected.rank:
            cv2.circle(img, c, r_px + max(2, scale), _SELECTED, max(1, scale // 2), cv2.LINE_AA)
        cv2.putText(img, str(z.rank), (c[0] + r_px + 2, c[1] - r_px), cv2.FONT_HERSHEY_SIMPLEX,
                    0.5, _SELECTED, 1, cv2.LINE_AA)
    t = tuple(int(v) for v in px(np.asarray(target_xyz, dtype=np.float64).reshape(-1)[:2])[0])
    cv2.drawMarker(img, t, _TARGET, cv2.MARKER_CROSS, max(8, 2 * r_px), max(1, scale // 2))
    a_px = int(round(selection.entrance_approach_m / tmap.res * scale))
    if a_px > 0:
        cv2.circle(img, t, a_px, _TARGET, 1, cv2.LINE_AA)
        cv2.putText(img, f"approach {selection.entrance_approach_m:.1f} m", (t[0] + 4, t[1] - a_px - 4),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, _TARGET, 1, cv2.LINE_AA)
    return img


def draw_zones_png(tmap: TraversabilityMap, selection: ZoneSelection, target_xyz: np.ndarray,
                   path: str | Path) -> Path:
    """Write :func:`render_zones` as a PNG to ``path`` atomically."""
    return atomic.write_image(path, render_zones(tmap, selection, target_xyz))
