"""Everything a person looks at after a survey: ``OUT/*.png``, ``OUT/report.html`` and the exports.

:func:`write_outputs` works from what the run left in ``OUT/`` (the report dict, ``maps.npz``,
``poses.csv``) plus the bundle's frames, so it renders a complete run and an early stop alike:
figures of stages that did not run become grey "not available" panels in the page.  The
pipeline calls it at the end of :func:`mission.pipeline.run_survey`; it can be called again on
a finished ``OUT/`` (the plan is rebuilt from ``report.json``).  All files are written atomically.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mission import exports
from mission.report.figures import (
    BranchMark,
    ZoneMark,
    ortho_figure,
    placeholder_figure,
    side_view_figure,
    top_view_figure,
)
from mission.report.figures import (
    semantic_figure as _semantic_figure,
)
from mission.report.page import Figure, render_page
from perception import atomic
from perception.bundle import SurveyBundle, read_bundle
from perception.config import Config
from perception.errors import DropzoneError
from perception.groundtruth import read_poses_csv
from perception.maps_io import load_maps_npz
from perception.ortho import ortho_mosaic
from perception.render_maps import render_layer
from perception.types import MissionPlan, TraversabilityMap, Waypoint, Zone

__all__ = ["OutputFiles", "write_outputs", "plan_from_report", "FIGURES"]

log = logging.getLogger("dropzone.outputs")

#: Figure names, their PNG file in OUT/ and the page caption.
FIGURES: dict[str, tuple[str, str]] = {
    "ortho": ("ortho.png", "Ortho mosaic of the survey frames on the metric height map"),
    "semantic": ("semantic.png", "Semantic map with legend"),
    "T_geo": ("T_geo.png", "Geometric traversability T_geo (slope, roughness, clearance)"),
    "T_sem": ("T_sem.png", "Semantic traversability T_sem"),
    "T": ("T.png", "Fused traversability T (unknown cells grey)"),
    "zones": ("zones.png", "Ranked zones, UGV paths, survey flight and landing trajectory"),
    "side_view": ("side_view.png", "Altitude and terrain along the landing trajectory"),
}


@dataclass(frozen=True)
class OutputFiles:
    """What :func:`write_outputs` wrote: name → path; ``skipped`` name → why not;
    ``report_fields`` are the keys to merge into ``report.json`` (``mission``, ``outputs``)."""

    out_dir: Path
    written: dict[str, Path]
    skipped: dict[str, str]
    report_fields: dict[str, Any] = field(default_factory=dict)
    wall_s: float = 0.0


def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:  # pragma: no cover - OpenCV always encodes uint8 RGB
        raise DropzoneError("OpenCV could not encode a report figure as PNG")
    return buf.tobytes()


def _zone_marks(report: dict[str, Any]) -> list[ZoneMark]:
    sel = report.get("selected_zone")
    return [ZoneMark(rank=int(z["rank"]), xy=np.asarray(z["xyz"][:2], float), J=float(z["J"]), T=float(z["T"]),
                     reachable=bool(z["reachable"]), ugv_path_xy=np.asarray(z.get("ugv_path_xy") or np.zeros((0, 2)),
                                                                            float).reshape(-1, 2),
                     selected=z["rank"] == sel) for z in report.get("zones") or []]


def _branch_marks(traj: dict[str, Any]) -> list[BranchMark]:
    return [BranchMark(rank=int(b["zone_rank"]), t=np.asarray(b["t"], float),
                       pos=np.asarray(b["pos"], float).reshape(-1, 3), leaves_knot=int(b["leaves_knot"]),
                       flown=bool(b.get("flown"))) for b in traj.get("branches") or []]


def _frames_for_ortho(bundle: SurveyBundle, out: Path, max_frames: int = 60) -> tuple[list[np.ndarray], np.ndarray,
                                                                                     np.ndarray]:
    """RGB images, K (N, 3, 3) and metric T_wc (N, 4, 4) of the registered frames (≤ ``max_frames``)."""
    idx, T_wc = read_poses_csv(out / "poses.csv")
    if len(idx) > max_frames:
        keep = np.linspace(0, len(idx) - 1, max_frames).round().astype(int)
        idx, T_wc = idx[keep], T_wc[keep]
    pos = {f.index: k for k, f in enumerate(bundle.frames)}
    use = [k for k, i in enumerate(idx.tolist()) if i in pos]
    images = [bundle.load_frame(pos[int(idx[k])]).image for k in use]
    K = np.repeat(bundle.camera.K[None], len(use), axis=0)
    return images, K, T_wc[use]


def plan_from_report(report: dict[str, Any], action: str) -> MissionPlan | None:
    """The mission plan a finished run reported (``trajectory.waypoints``), or None."""
    wps = (report.get("trajectory") or {}).get("waypoints") or []
    if not wps:
        return None
    zone = None
    sel = next((z for z in report.get("zones") or [] if z.get("rank") == report.get("selected_zone")), None)
    if sel is not None:
        zone = Zone(rank=int(sel["rank"]), xyz=np.asarray(sel["xyz"], float), T=float(sel["T"]), J=float(sel["J"]),
                    reachable=bool(sel["reachable"]))
    waypoints = tuple(Waypoint(np.asarray(w["pos"], float), float(w["speed_m_s"]), float(w.get("hold_s", 0.0)))
                      for w in wps)
    return MissionPlan(waypoints=waypoints, action=action, zone=zone)


def write_outputs(
    out_dir: str | Path,
    report: dict[str, Any],
    *,
    bundle: SurveyBundle | None = None,
    plan: MissionPlan | None = None,
    origin: tuple[float, float, float] | None = None,
    config: Config | None = None,
) -> OutputFiles:
    """Write the figures, ``report.html`` and the exports of a run into ``out_dir``.

    ``report`` is the report.json dict (not modified; merge ``report_fields`` into it).
    ``plan`` (default: rebuilt from ``report["trajectory"]["waypoints"]``) and ``origin`` (WGS84
    lat_deg, lon_deg, alt_m; default the report's) give ``mission.plan``,
    ``mission.waypoints`` and the GeoTIFF; without them those are skipped and said so.
    A figure that fails is skipped with its reason, never failing the run.
    """
    t0 = time.perf_counter()
    out = Path(out_dir)
    config = config or Config()
    written: dict[str, Path] = {}
    skipped: dict[str, str] = {}
    fields: dict[str, Any] = {}
    if origin is None and (report.get("inputs") or {}).get("origin"):
        origin = tuple(report["inputs"]["origin"])  # type: ignore[assignment]

    # ---------------------------------------------------------------- exports
    if plan is None:
        plan = plan_from_report(report, config.mission.deploy_action)
    if plan is not None and origin is not None:
        try:
            items = exports.mission_items_for(plan, origin, config)
            fields["mission"] = {"items": exports.items_report(items), "home": list(origin),
                                 "action": config.mission.deploy_action, "frame_note": "file frames (degrees)"}
            written["mission.plan"] = exports.write_qgc_plan(out / "mission.plan", plan, origin, config)
            written["mission.waypoints"] = exports.write_wpl(out / "mission.waypoints", plan, origin, config)
        except DropzoneError as exc:
            skipped["mission.plan"] = skipped["mission.waypoints"] = str(exc)
    else:
        why = "no mission plan (the run stopped early)" if plan is None else "no geodetic origin"
        skipped["mission.plan"] = skipped["mission.waypoints"] = why
    report = {**report, **fields}

    # ---------------------------------------------------------------- figures
    tmap: TraversabilityMap | None = None
    if (out / "maps.npz").exists():
        try:
            tmap = load_maps_npz(out / "maps.npz")
        except DropzoneError as exc:
            skipped["maps"] = str(exc)
    figs: dict[str, np.ndarray] = {}
    ortho_grid: np.ndarray | None = None
    if tmap is not None:
        if origin is not None:
            try:
                tif = exports.write_geotiff(tmap, out / "T.tif", origin)
            except Exception as exc:  # noqa: BLE001 - an optional export never fails the run
                tif, skipped["T.tif"] = None, f"{type(exc).__name__}: {exc}"
            if tif is not None:
                written["T.tif"] = tif
            else:
                skipped.setdefault("T.tif", "rasterio not installed")
        try:
            bundle = bundle or read_bundle(report["inputs"]["bundle"], check_images=False)
            images, K, T_wc = _frames_for_ortho(bundle, out)
            if images:
                ortho_grid = ortho_mosaic(tmap.height, tmap.known, tmap.x0, tmap.y0, tmap.res, images, K, T_wc)
                figs["ortho"] = ortho_figure(tmap, ortho_grid, len(images))
        except (DropzoneError, OSError, KeyError) as exc:
            skipped["ortho"] = f"{type(exc).__name__}: {exc}"
        figs["semantic"] = _semantic_figure(tmap)
        for name, title in (("T_geo", "T_geo (geometry)"), ("T_sem", "T_sem (semantics)"), ("T", "T (fused)")):
            figs[name] = render_layer(getattr(tmap, name), title, 0.0, 1.0, tmap.known, min_size_px=420)
        flight = None
        if (out / "poses.csv").exists():
            flight = read_poses_csv(out / "poses.csv")[1][:, :2, 3]
        traj = report.get("trajectory") or {}
        pos = np.asarray(traj.get("pos") or np.zeros((0, 3)), float).reshape(-1, 3)
        targets = report.get("targets") or []
        branches = _branch_marks(traj)
        approach = (report.get("zone_settings") or {}).get("entrance_approach_m")
        figs["zones"] = top_view_figure(
            tmap, _zone_marks(report), background_rgb=ortho_grid,
            target_xyz=np.asarray(targets[0]["xyz"], float) if targets else None, flight_xy=flight,
            trajectory_pos=pos if len(pos) else None, trunk_knots=traj.get("trunk_knots"),
            footprint_radius_m=config.zones.footprint_radius_m, branches=branches,
            approach_m=None if approach is None else float(approach))
        if len(pos) >= 2:
            figs["side_view"] = side_view_figure(tmap, np.asarray(traj["t"], float), pos,
                                                 min_clearance_m=config.planner.min_clearance_m, branches=branches)
    stage = report.get("stopped_after", "?")
    for name, (fname, _caption) in FIGURES.items():
        if name in figs:
            written[name] = atomic.write_image(out / fname, figs[name])
        else:
            skipped.setdefault(name, f"not available: the run stopped after {stage}")
    page_figs = {name: Figure(name, _png(img), FIGURES[name][1], img.shape[1]) for name, img in figs.items()}
    for name in ("ortho", "zones", "side_view"):
        if name not in page_figs:
            page_figs[name] = Figure(name, _png(placeholder_figure(name, skipped[name][:80])), FIGURES[name][1])
    files = [p.name for p in sorted(out.iterdir()) if p.is_file() and not p.name.startswith(".")
             and p.suffix in (".json", ".npz", ".csv", ".geojson", ".plan", ".waypoints", ".tif", ".png")]
    for extra in ("mission.plan", "mission.waypoints", "T.tif"):
        if extra in written and extra not in files:
            files.append(extra)
    notes = [f"{k}: {v}" for k, v in skipped.items() if k in ("mission.plan", "T.tif", "ortho", "maps")]
    html = render_page(report, page_figs, files, notes)
    written["report.html"] = atomic.write_text(out / "report.html", html)
    wall = time.perf_counter() - t0
    fields["outputs"] = {"written": sorted(p.name for p in written.values()), "skipped": skipped,
                         "wall_s": round(wall, 3)}
    log.info("report: %d files in %.2f s (%s)", len(written), wall, out / "report.html")
    return OutputFiles(out, written, skipped, fields, wall)
