"""The offline survey pipeline: bundle -> geometry -> scale -> semantics -> map -> zones -> plan.

One plain function, :func:`run_survey`, used by ``dropzone survey`` and by the daemon's worker
process.  Each stage is timed and reports progress; ``oracle`` swaps the named perception stages
for the bundle's ground truth so a downstream stage can be measured on its own (DESIGN.md).
Everything the run produces is written under ``out_dir`` atomically.
"""

from __future__ import annotations

import json
import logging
import resource
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from mission.live import CACHE_DIRNAME
from mission.tlog import read_tlog_odometry
from perception import atomic
from perception.bundle import SurveyBundle, read_bundle
from perception.cloud import lift_frames
from perception.config import ORACLES, Config, Oracle
from perception.errors import DropzoneError, InputError, NoSafeZone, ScaleUnobservable
from perception.groundtruth import read_depth, read_label, read_poses_csv, write_poses_csv
from perception.maps_io import save_maps_npz
from perception.segmentation.flow_cache import FLOWS_DIRNAME
from perception.segmentation.opening_views import OpeningView, view_image, view_size, views_from
from perception.threads import single_kernel_threads
from perception.traversability import traversability_map
from perception.types import Frame, MissionPlan, Reconstruction, SemanticCloud, TraversabilityMap
from planner.zones import rank_zones
from planner.zones_io import write_zones_geojson, zone_settings, zones_report

__all__ = ["SurveyResult", "run_survey", "write_survey_outputs", "ORACLES", "Progress"]

log = logging.getLogger("dropzone.pipeline")

Progress = Callable[[str, float], None]
REPORT_SCHEMA_VERSION = 1


@dataclass(frozen=True)
class SurveyResult:
    """What a survey run produced; ``report`` is what ``OUT/report.json`` holds."""

    out_dir: Path
    report: dict[str, Any]
    plan: MissionPlan | None
    origin: tuple[float, float, float] | None
    stopped_after: str
    #: The whole DDTO plan (every branch; :class:`planner.ddto.DDTOPlan`, picklable) when one was
    #: planned: the daemon keeps it to switch branches when a zone is rejected in flight.
    ddto: Any = None


@dataclass
class _Run:
    """Mutable state of one run, private to this module."""

    bundle: SurveyBundle
    out: Path
    config: Config
    progress: Progress
    timings: dict[str, float] = field(default_factory=dict)
    report: dict[str, Any] = field(default_factory=dict)
    stopped: str = "load"  # last stage that completed
    current: str = "load"  # stage running now (or that failed)
    ddto: Any = None  # the DDTO plan, once planned

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        log.info("%s ...", name)
        self.current = name
        self.progress(name, 0.0)
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            self.timings[name] = round(time.perf_counter() - t0, 4)
            self.report["timings_s"] = dict(self.timings)
            # CPU seconds of every thread of this process: steadier than wall time on a shared machine
            self.report.setdefault("cpu_s", {})[name] = round(time.process_time() - c0, 3)
            # the process's peak so far (Linux: KiB), so a stage that grows memory shows where
            self.report.setdefault("peak_rss_mb", {})[name] = round(
                resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
        self.stopped = name
        self.progress(name, 1.0)
        log.info("%s done in %.2f s (%.1f s CPU, peak RSS %.0f MB)", name, self.timings[name],
                 self.report["cpu_s"][name], self.report["peak_rss_mb"][name])


# ---------------------------------------------------------------- stages


class _LazyFrames(Sequence[Frame]):
    """Frames of a bundle decoded on access, so no stage holds every full-size image at once.

    ``seen(frame)``, when given, is called with each decoded frame (the segment stage keeps a
    small copy for the opening views there, so they need not decode every frame a second time).
    """

    def __init__(self, bundle: SurveyBundle, positions: list[int],
                 seen: Callable[[Frame], None] | None = None) -> None:
        self._bundle, self._positions, self._seen = bundle, positions, seen

    def __len__(self) -> int:
        return len(self._positions)

    def __getitem__(self, k):  # type: ignore[override]  # int or slice, as a list
        if isinstance(k, slice):
            return _LazyFrames(self._bundle, self._positions[k], self._seen)
        f = self._bundle.load_frame(self._positions[k])
        if self._seen is not None:
            self._seen(f)
        return f


def _ground_truth_geometry(bundle: SurveyBundle) -> Reconstruction:
    """Metric reconstruction from ``groundtruth/``: true poses and depth, confidence 1 where seen."""
    gt = bundle.groundtruth
    if gt is None:
        raise InputError(f"{bundle.root}: --oracle needs a groundtruth/ folder")
    idx, T = read_poses_csv(gt / "poses.csv")
    by_index = dict(zip(idx.tolist(), T, strict=True))
    frames = [f.index for f in bundle.frames]
    missing = [i for i in frames if i not in by_index]
    if missing:
        raise InputError(f"{gt / 'poses.csv'}: no pose for frame {missing[0]}")
    depth = np.stack([read_depth(gt / "depth" / f"{i:06d}.npy") for i in frames]).astype(np.float32)
    K = np.repeat(bundle.camera.K[None], len(frames), axis=0)
    conf = (depth > 0).astype(np.float32)
    return Reconstruction(np.stack([by_index[i] for i in frames]), K, depth, conf, np.array(frames),
                          np.ones(len(frames), bool), "oracle", metric=True)


def _ground_truth_labels(bundle: SurveyBundle) -> np.ndarray:
    gt = bundle.groundtruth
    if gt is None:
        raise InputError(f"{bundle.root}: --oracle semantics needs a groundtruth/ folder")
    return np.stack([read_label(gt / "labels" / f"{f.index:06d}.png") for f in bundle.frames]).astype(np.uint8)


def _reconstruct(run: _Run) -> Reconstruction:
    from perception.reconstruction import reconstruct

    frames = _LazyFrames(run.bundle, list(range(len(run.bundle.frames))))
    cfg = run.config.reconstruction
    cache = run.out / CACHE_DIRNAME
    run.report["cache"] = {"dir": str(cache), "before": _cache_entries(cache)}
    recon = reconstruct(frames, run.bundle.camera, backend=cfg.backend, config=cfg,
                        progress=lambda f, message="": run.progress("reconstruct", f), cache_dir=cache)
    run.report["cache"]["after"] = _cache_entries(cache)
    return recon


def _cache_entries(cache: Path) -> dict[str, int]:
    """Feature and pair entries in the reconstruction cache (any settings)."""
    return {kind: sum(1 for _ in cache.glob(f"*/{kind}/*.npz")) for kind in ("features", "pairs")}


def _flow_entries(flows: Path) -> int:
    """Flow maps in the segmentation's cache (any settings): the live worker's, then the run's too."""
    return sum(1 for _ in flows.glob("*/*.npz"))


def _ground_scale(run: _Run, recon: Reconstruction) -> tuple[Reconstruction, dict[str, Any]]:
    """Metric reconstruction and the report's ``scale`` section, from the platform's odometry."""
    from perception.scale import apply_to_reconstruction, ground_scale

    times = {f.index: f.t for f in run.bundle.frames}
    frame_t = np.array([times[int(i)] for i in recon.frame_indices])
    fit = ground_scale(recon, frame_t, run.bundle.odometry, run.bundle.camera,
                       scale=run.config.scale, capture=run.config.capture)
    return apply_to_reconstruction(recon, fit.sim), fit.to_report()


def _oracle_semantics(run: _Run, recon: Reconstruction) -> SemanticCloud:
    """Cloud labelled with the bundle's true class images."""
    reg = recon.registered
    labels = _ground_truth_labels(run.bundle)[reg]
    cloud = lift_frames(recon.depth[reg], recon.depth_conf[reg], recon.K[reg], recon.T_wc[reg],
                        class_maps=labels, voxel_m=run.config.segmentation.voxel_m,
                        min_conf=run.config.segmentation.min_depth_conf)
    return cloud


def _segment(run: _Run, recon: Reconstruction, views: dict[int, Frame]) -> SemanticCloud:
    """Segmentation backend over the registered frames, lifted with the metric reconstruction.

    Per-frame class and instance maps go to ``OUT/segmentation.npz`` for evaluation; ``views``
    receives each frame the backend decoded, reduced to its opening view's size.
    """
    from perception.segmentation.lifting import lift_segmentation
    from perception.segmentation.registry import segment

    cfg = run.config.segmentation
    keep = {int(i) for i in recon.frame_indices[recon.registered]}
    pos = {int(i): k for k, i in enumerate(recon.frame_indices)}

    def seen(f: Frame) -> None:
        k = pos.get(int(f.index))
        if k is not None and f.index not in views:
            views[f.index] = replace(f, image=view_image(f.image, view_size(recon.depth[k].shape)))

    frames = _LazyFrames(run.bundle, [k for k, f in enumerate(run.bundle.frames) if f.index in keep], seen)
    flows = run.out / CACHE_DIRNAME / FLOWS_DIRNAME
    flows_before = _flow_entries(flows)
    seg = segment(frames, cfg, progress=lambda f: run.progress("segment", 0.8 * f), recon=recon, cache_dir=flows)
    atomic.write_npz(run.out / "segmentation.npz", frame_indices=seg.frame_indices, keyframes=seg.keyframes,
                     class_maps=seg.class_maps().astype(np.uint8), instance_maps=seg.instance_maps,
                     n_frames=np.int64(len(run.bundle.frames)))
    lifted = lift_segmentation(recon, seg, cfg.voxel_m, min_conf=cfg.min_depth_conf)
    run.report["segmentation"] = {"backend": seg.backend, "keyframes": len(seg.keyframes), "frames": len(seg),
                                  "instances": seg.n_instances, "map_size": list(seg.instance_maps.shape[1:]),
                                  "voxel_m": lifted.voxel_m, "voxel_z_m": lifted.voxel_z_m,
                                  "flow_maps": {"before": flows_before, "after": _flow_entries(flows)}}
    if lifted.voxel_m > run.config.traversability.d_res:
        log.warning("the survey needs more voxels than the budget: %.2f m voxels leave some %.2f m map cells unknown",
                    lifted.voxel_m, run.config.traversability.d_res)
    return lifted.cloud


def _targets(
    cloud: SemanticCloud, override: tuple[float, float, float] | None, hint: tuple[float, float, float] | None,
    max_points: int, views: Sequence[OpeningView] | None = None, voxel_m: float = 0.1,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The hidden entrance to plan for, best first: ``--target``, then the credible opening found
    from appearance and geometry in the cloud and the frames ``views`` (perception/segmentation/openings.py),
    then the survey's ``target_hint`` when none is credible; and every opening candidate with its evidence.
    ``voxel_m``: the cloud's ground voxel edge, on which a candidate's cover is judged."""
    from perception.segmentation.openings import OpeningParams, best_opening, evidence_report
    from perception.segmentation.targets import targets_report

    def point(xyz: tuple[float, float, float], method: str) -> dict[str, Any]:
        return {"class": 10, "instance": -1, "xyz": [float(v) for v in xyz], "confidence": None, "method": method}

    targets = [point(override, "override")] if override is not None else []
    found, judged = best_opening(cloud, max_points, OpeningParams(cover_cell_m=voxel_m), views=views)
    if found is not None:
        entry = targets_report([found.target])[0]
        targets.append({**entry, "confidence": found.confidence, "evidence": evidence_report(found)})
    elif hint is not None:
        targets.append(point(hint, "survey hint"))
    return targets, [evidence_report(e) for e in judged]


# ---------------------------------------------------------------- driver


def run_survey(
    bundle_dir: str | Path,
    out_dir: str | Path,
    config: Config | None = None,
    oracle: Oracle | None = None,
    progress: Progress | None = None,
    target_xyz: tuple[float, float, float] | None = None,
    stop_after: str | None = None,
    live: dict[str, Any] | None = None,
    outputs: bool = True,
) -> SurveyResult:
    """Run the whole offline pipeline on a survey bundle and write ``out_dir``.

    ``target_xyz`` overrides the entrance found by segmentation (world ENU metres).
    ``stop_after`` ends the run after the named stage (the daemon uses it while a stage is
    missing; tests use it to time a prefix).  Raises the stage's :class:`DropzoneError`.
    Per-frame reconstruction work is cached in ``out_dir/cache`` and reused from there (what
    the daemon's live worker computed during the capture, :mod:`mission.live`); ``live`` is what
    that worker reports (``report["live"]``; ``{"mode": "batch"}`` without one).  With ``outputs``
    False the figures, report.html and exports are left to :func:`write_survey_outputs` (the
    daemon writes them after the upload: the vehicle need not wait for them); a run that raises
    writes them at once.
    """
    config = config or Config()
    if oracle is not None and oracle not in ORACLES:
        raise InputError(f"unknown oracle {oracle!r}; choose from {', '.join(ORACLES)}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    bundle = read_bundle(bundle_dir, odometry_loader=read_tlog_odometry)
    run = _Run(bundle, out, config, progress or (lambda stage, fraction: None))
    b = run.bundle
    geo_oracle = oracle in ("geometry", "all")
    sem_oracle = oracle in ("semantics", "all")
    run.report.update(
        schema_version=REPORT_SCHEMA_VERSION,
        inputs={"bundle": str(Path(bundle_dir).resolve()), "frames": len(b.frames), "odometry": b.odometry_source,
                "oracle": oracle, "origin": b.meta.origin},
        backend={"reconstruction": "oracle" if geo_oracle else config.reconstruction.backend,
                 "segmentation": "oracle" if sem_oracle else config.segmentation.backend},
        live=dict(live) if live is not None else {"mode": "batch"},
    )
    plan: MissionPlan | None = None
    try:
        plan = _run_stages(run, geo_oracle, sem_oracle, target_xyz, stop_after)
    except DropzoneError as exc:
        run.report["error"] = {"type": type(exc).__name__, "message": str(exc), "stage": run.current}
        raise
    finally:
        run.report["stopped_after"] = run.stopped
        defer = not outputs and "error" not in run.report  # a refusal is not uploaded: its outputs now
        if defer:
            run.report["outputs"] = {"deferred": "written after the upload"}
        atomic.write_json(out / "report.json", run.report)
        if not defer:
            _write_outputs(out, run.report, b, plan, config, run.progress)
    return SurveyResult(out, run.report, plan, b.meta.origin, run.stopped, ddto=run.ddto)


def write_survey_outputs(result: SurveyResult, config: Config | None = None) -> None:
    """The figures, report.html and exports of a run made with ``outputs=False``; report.json is
    re-read (the daemon adds the latency to it after the upload) and updated."""
    bundle = read_bundle(result.report["inputs"]["bundle"], odometry_loader=read_tlog_odometry)
    try:
        report = json.loads((result.out_dir / "report.json").read_text())
    except (OSError, ValueError):
        report = dict(result.report)
    report.pop("outputs", None)
    _write_outputs(result.out_dir, report, bundle, result.plan, config or Config(), lambda stage, fraction: None)


def _run_stages(
    run: _Run, geo_oracle: bool, sem_oracle: bool, target_xyz: tuple[float, float, float] | None,
    stop_after: str | None,
) -> MissionPlan | None:
    """The stages in order; ``run.stopped`` names the last one that completed."""
    b, out, config = run.bundle, run.out, run.config

    # geometry + metric scale
    with run.stage("reconstruct"):
        recon = _ground_truth_geometry(b) if geo_oracle else _reconstruct(run)
    run.report["reconstruction"] = {"backend": recon.backend, "registered_frames": int(recon.registered.sum()),
                                    "total_frames": len(b.frames)}
    run.report["scale"] = {"s": 1.0, "observable": True, "source": recon.backend}
    if not recon.metric:
        reg = recon.registered
        write_poses_csv(out / "poses_unscaled.csv", recon.frame_indices[reg], recon.T_wc[reg])
        with run.stage("scale"):
            try:
                recon, run.report["scale"] = _ground_scale(run, recon)
            except ScaleUnobservable as exc:
                run.report["scale"] = {"observable": False, "reason": str(exc)}
                raise
    reg = recon.registered
    write_poses_csv(out / "poses.csv", recon.frame_indices[reg], recon.T_wc[reg])
    if not geo_oracle:  # metric depth for `dropzone evaluate` (confidence quantised to 1/255)
        atomic.write_npz(out / "depth.npz", frame_indices=recon.frame_indices[reg], depth=recon.depth[reg],
                         depth_conf_u8=np.round(255 * np.clip(recon.depth_conf[reg], 0, 1)).astype(np.uint8),
                         K=recon.K[reg])
    if stop_after in ("reconstruct", "scale"):
        return None

    # semantics + lifting to 3D
    with run.stage("segment"), single_kernel_threads():  # lifting and views: one thread per kernel
        decoded: dict[int, Frame] = {}  # frames the segmentation decoded, at their views' size
        cloud = _oracle_semantics(run, recon) if sem_oracle else _segment(run, recon, decoded)
        # uncompressed: float coordinates shrink by 6 % for 0.4 s of CPU
        atomic.write_npz(out / "cloud.npz", False, xyz=cloud.xyz, class_id=cloud.class_id,
                         instance_id=cloud.instance_id, confidence=cloud.confidence)
        rest = [k for k, f in enumerate(b.frames) if f.index not in decoded]
        views = views_from(recon, [*decoded.values(), *_LazyFrames(b, rest)])
        run.report["targets"], run.report["opening_candidates"] = _targets(
            cloud, target_xyz, b.meta.target_hint, config.segmentation.medoid_max_points, views,
            run.report.get("segmentation", {}).get("voxel_m", config.segmentation.voxel_m))
    if stop_after == "segment":
        return None

    with run.stage("traversability"):
        tmap = traversability_map(cloud, config.traversability)
        save_maps_npz(tmap, out / "maps.npz")
    if stop_after == "traversability":
        return None
    if not run.report["targets"]:
        cands = run.report["opening_candidates"]
        why = "; ".join(c["verdict"] for c in cands[:3]) if cands else "no opening seen"
        raise NoSafeZone(f"no target: no credible opening ({len(cands)} candidates: {why}) and no --target "
                         "or survey target hint")

    target = np.asarray(run.report["targets"][0]["xyz"], dtype=np.float64)
    with run.stage("zones"):
        selection = rank_zones(tmap, target, config.zones, origin=b.meta.origin)
        run.report["zones"] = zones_report(selection)
        run.report["zone_settings"] = zone_settings(selection)
        run.report["selected_zone"] = selection.selected.rank if selection.selected else None
        if b.meta.origin is not None:
            write_zones_geojson(selection, out / "zones.geojson", b.meta.origin)
        if selection.selected is None:
            raise NoSafeZone(selection.reason)
    if stop_after == "zones":
        return None

    with run.stage("trajectory"):
        return _plan_trajectory(run, tmap, selection)


def _write_outputs(out: Path, report: dict[str, Any], bundle: SurveyBundle, plan: MissionPlan | None,
                   config: Config, progress: Progress) -> None:
    """Figures, report.html and exports (mission/outputs.py) into ``out``, their fields into
    ``report`` and report.json; a failure there never fails the survey."""
    from mission.outputs import write_outputs

    progress("report", 0.0)
    try:
        files = write_outputs(out, report, bundle=bundle, plan=plan, origin=bundle.meta.origin, config=config)
    except Exception as exc:  # noqa: BLE001 - the survey's results are already on disk
        log.warning("report outputs failed: %s: %s", type(exc).__name__, exc, exc_info=True)
        report["outputs"] = {"error": f"{type(exc).__name__}: {exc}"}
    else:
        report.update(files.report_fields)
    atomic.write_json(out / "report.json", report)
    progress("report", 1.0)


def _plan_trajectory(run: _Run, tmap: TraversabilityMap, selection: Any) -> MissionPlan:
    """DDTO landing trajectory from the vehicle's last odometry state to the ranked zones."""
    from planner.landing import plan_landing

    odom = run.bundle.odometry
    result = plan_landing(odom.position_enu_m[-1], odom.velocity_enu_m_s[-1], selection, tmap, run.config)
    run.report["trajectory"] = result.report
    run.ddto = result.ddto
    run.report["selected_zone"] = result.plan.zone.rank if result.plan.zone else None
    return result.plan
