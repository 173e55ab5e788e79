"""Benchmark: CPU seconds per stage of a survey with the CPU backends, now against the previous settings.

Issue 20's target is <= 30 s of CPU (user + sys) for reconstruction + segmentation of a 40-frame
640x480 survey on 2 cores.  Each bundle runs :func:`mission.pipeline.run_survey` up to the
segment stage twice, each in its own spawned process: with the current defaults, and with the
previous ones as the baseline of the same run (3000 SIFT features per frame, 32 sweep planes,
4000 points in bundle adjustment, every OpenBLAS / OpenCV / torch pool at its own thread count:
``DROPZONE_KERNEL_THREADS=0``).  Printed per run:
process CPU and wall seconds of each stage and of the reconstruction's phases, and the accuracy
of the output against ``groundtruth/`` (:func:`mission.evaluation.evaluate_all`).  The true
entrance is given as the target (``--target``), so that the zone metrics judge the map whatever
the opening detector finds; pass ``--found`` to use the detector.

    python benchmarks/bench_speed.py BUNDLE [BUNDLE ...] [--work /tmp/bench_speed] [--found] [--no-previous]

Make a bundle with ``dropzone synth --scene culvert --seed 3 --frames 40 --width 640 --height 480
--out /tmp/speed/c3``.  Wall time follows the load others put on the machine; CPU time is the
figure to compare.
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing as mp
import os
import re
import resource
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

#: The settings before issue 20's speed work, run as the baseline (the plane sweep's remap by a
#: numpy map, replaced by cv2.warpPerspective, is not reproduced: 1.3x the sweep's CPU).
PREVIOUS = {"max_features": 3000, "n_planes": 32, "ba_max_points": 4000, "kernel_threads": "0"}
METRICS = ("ate_sim3_m", "scale_error", "depth_absrel", "depth_conf_coverage", "miou", "entrance_error_m",
           "trav_fusion_auc", "zone_safe", "zone_reachable")


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


class _PhaseLog(logging.Handler):
    """Keeps the classical backend's 'wall/CPU s' summary line."""

    def __init__(self) -> None:
        super().__init__()
        self.phases: dict[str, list[float]] = {}

    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        if "wall/CPU s:" in msg:
            body = msg.split("wall/CPU s:", 1)[1].split(")", 1)[0]
            self.phases = {name: [float(w), float(c)] for name, w, c in re.findall(r"(\w+) ([\d.]+)/([\d.]+)", body)}


def _run(bundle: str, out: str, previous: bool, found: bool, q: mp.Queue) -> None:
    if previous:
        os.environ["DROPZONE_KERNEL_THREADS"] = PREVIOUS["kernel_threads"]
        from functools import partial

        import perception.backends.classical.backend as be
        from perception.backends.classical.dense import SweepParams
        from perception.backends.classical.registration import RegistrationParams

        be.ClassicalParams = partial(  # type: ignore[misc]
            be.ClassicalParams, max_features=PREVIOUS["max_features"], sweep=SweepParams(n_planes=PREVIOUS["n_planes"]),
            registration=RegistrationParams(ba_max_points=PREVIOUS["ba_max_points"]))
    from mission.evaluation import evaluate_all
    from mission.pipeline import run_survey
    from perception.errors import DropzoneError
    from perception.groundtruth import read_scene, scene_entrance_xyz

    handler = _PhaseLog()
    backend_log = logging.getLogger("perception.backends.classical")
    backend_log.addHandler(handler)
    backend_log.setLevel(logging.INFO)
    target = None
    if not found:
        scene = Path(bundle) / "groundtruth" / "scene.json"
        xyz = scene_entrance_xyz(read_scene(scene), scene)
        target = None if xyz is None else (float(xyz[0]), float(xyz[1]), float(xyz[2]))
    cpu: dict[str, float] = {}
    start: dict[str, float] = {}

    def progress(stage: str, fraction: float) -> None:
        if fraction == 0.0 and stage not in start:
            start[stage] = _cpu_s()
        elif fraction == 1.0 and stage in start and stage not in cpu:
            cpu[stage] = _cpu_s() - start[stage]

    refused = None
    try:
        run_survey(bundle, out, progress=progress, target_xyz=target, stop_after="zones")
    except DropzoneError as exc:
        refused = f"{type(exc).__name__}: {exc}"
    report = json.loads((Path(out) / "report.json").read_text())
    metrics = evaluate_all(out, Path(bundle) / "groundtruth")
    q.put({"cpu": cpu, "wall": report.get("timings_s", {}), "phases": handler.phases,
           "metrics": {k: metrics.get(k) for k in METRICS}, "refused": refused})


def _fmt(v: object) -> str:
    return f"{v:.4f}" if isinstance(v, float) else str(v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bundles", nargs="+", type=Path)
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_speed"))
    ap.add_argument("--found", action="store_true", help="plan for the entrance the opening detector finds")
    ap.add_argument("--no-previous", action="store_true", help="skip the baseline with the previous settings")
    args = ap.parse_args()
    ctx = mp.get_context("spawn")
    for bundle in args.bundles:
        for label, previous in [("current", False)] + ([] if args.no_previous else [("previous", True)]):
            out = args.work / f"{bundle.name}-{label}"
            shutil.rmtree(out, ignore_errors=True)  # no feature/pair cache from an earlier run
            q: mp.Queue = ctx.Queue()
            t0 = time.perf_counter()
            p = ctx.Process(target=_run, args=(str(bundle), str(out), previous, args.found, q))
            p.start()
            r = q.get()
            p.join()
            stages = ("reconstruct", "segment")
            total = sum(r["cpu"].get(s, 0.0) for s in stages)
            per = ", ".join(f"{s} {r['cpu'].get(s, 0.0):.1f} s CPU / {r['wall'].get(s, 0.0):.1f} s wall"
                            for s in stages)
            print(f"{bundle.name} {label}: reconstruct + segment {total:.1f} s CPU ({per}; "
                  f"process {time.perf_counter() - t0:.0f} s wall)")
            print("  reconstruction phases (wall/CPU s): "
                  + ", ".join(f"{k} {w:.1f}/{c:.1f}" for k, (w, c) in r["phases"].items()))
            print("  " + ", ".join(f"{k} {_fmt(v)}" for k, v in r["metrics"].items())
                  + (f"; refused: {r['refused']}" if r["refused"] else ""), flush=True)


if __name__ == "__main__":
    main()
