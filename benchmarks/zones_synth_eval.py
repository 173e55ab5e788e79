"""Zone safety on synthetic scenes: ``dropzone survey --oracle all`` up to the map, then zone selection.

For each seed (scene kind cycling culvert/vent/field), writes a synth bundle (kept in ``--work``),
runs :func:`mission.pipeline.run_survey` with ``oracle="all"`` up to the traversability map, ranks
zones with :func:`planner.zones.rank_zones` for the pipeline's target, and scores the selected zone
against ``groundtruth/terrain.npz`` with :func:`planner.zone_metrics.zone_safety_metrics` (entrance
from ``scene.json``).  One more scene is generated with ``safe_area=False`` and must give no zone.
Target (issue 7): 20/20 GT-safe and GT-reachable on seeds 0-19, and no zone on the unsafe scene.

Run: ``python benchmarks/zones_synth_eval.py [--seeds 20] [--work /tmp/zones_synth]``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from mission.pipeline import run_survey
from mission.sim.synth import SCENE_KINDS, SynthParams, synthesize
from perception.config import Config
from perception.groundtruth import read_terrain
from perception.maps_io import load_maps_npz
from planner.zone_metrics import zone_safety_metrics
from planner.zones import rank_zones


def one(work: Path, kind: str, seed: int, safe_area: bool = True) -> dict:
    name = f"{kind}-{seed}{'' if safe_area else '-unsafe'}"
    bundle, out = work / name, work / f"{name}-out"
    if not (bundle / "survey.json").is_file():
        synthesize(SynthParams(scene=kind, seed=seed, safe_area=safe_area), bundle)
    cfg = Config()
    res = run_survey(bundle, out, cfg, oracle="all", stop_after="traversability")
    tmap = load_maps_npz(out / "maps.npz")
    scene = json.loads((bundle / "groundtruth" / "scene.json").read_text())
    entrance = np.asarray(scene["entrance"]["xyz"])
    targets = res.report.get("targets") or []
    target = np.asarray(targets[0]["xyz"]) if targets else entrance
    t0 = time.perf_counter()
    sel = rank_zones(tmap, target, cfg.zones, origin=res.origin)
    dt = time.perf_counter() - t0
    m = zone_safety_metrics(sel, read_terrain(bundle / "groundtruth" / "terrain.npz"), entrance)
    z = sel.selected
    return {"scene": name, "target_err_m": float(np.hypot(*(target[:2] - entrance[:2]))),
            "candidates": sel.n_candidates, "listed": len(sel.zones),
            "selected": None if z is None else z.rank, "path_m": None if z is None else round(z.ugv_path_m, 2),
            **m, "zones_s": round(dt, 3), "reason": sel.reason}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--work", type=Path, default=Path("/tmp/zones_synth"))
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in range(args.seeds):
        r = one(args.work, SCENE_KINDS[seed % len(SCENE_KINDS)], seed)
        rows.append(r)
        print(json.dumps(r), flush=True)
    ok = sum(bool(r["zone_safe"]) and bool(r["zone_reachable"]) for r in rows)
    print(f"GT-safe and GT-reachable: {ok}/{len(rows)} "
          f"(safe {sum(bool(r['zone_safe']) for r in rows)}, reachable {sum(bool(r['zone_reachable']) for r in rows)})")
    u = one(args.work, "culvert", 0, safe_area=False)
    print(json.dumps(u))
    print(f"no-safe-area scene: {'no zone selected' if u['selected'] is None else 'ZONE SELECTED'}: {u['reason']}")


if __name__ == "__main__":
    main()
