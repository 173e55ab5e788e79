"""Zone safety with the real CPU perception on held-out photo-textured scenes (issue 18's first target).

"No selected zone unsafe, ever": every survey must select a zone that is safe in the scene's truth, or
refuse with its reason.  The scenes are repainted with crops of the *test* split of
``mission/sim/texture_bank/crops.json`` (photos the terrain classifier never saw) and flown at a
random 15-45 m (3-9 cm GSD) through the camera randomisation (:mod:`mission.sim.texture_bank.bundles`);
each runs :func:`mission.pipeline.run_survey` with no oracle (classical reconstruction and
segmentation), and :func:`mission.evaluation.evaluate_all` scores the output against its truth.

    python benchmarks/zones_heldout_eval.py [--data ../shared/data] [--count 6] [--first-seed 300]
        [--frames 16] [--overlap 0.8] [--work /tmp/zones_heldout] [--given-target] [--erased] [--split train]

Prints one JSON row per scene (outcome, zone safety and reachability, entrance error, mIoU, the
refusal's reason, the opening found, the Table III traversability AUC / mACC / MSE and
``trav_coverage``) and the totals: selected-safe, selected-UNSAFE, refused.  With ``--erased`` the
same layouts are flown with their opening filled and painted over (``bench_openings.erase_opening``):
any opening found is invented, and the totals count them.  Bundles are kept in ``--work`` and reused.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from bench_openings import erase_opening

from mission.evaluation import evaluate_all
from mission.pipeline import run_survey
from mission.sim.synth.generate import synthesize_with_stats
from mission.sim.texture_bank.bank import TextureBank, load_bank
from mission.sim.texture_bank.bundles import BundleSpec, bundle_spec
from mission.sim.texture_bank.retexture import retexture
from mission.sim.texture_bank.sensor import randomise_frame
from perception.config import Config
from perception.errors import DropzoneError
from perception.groundtruth import read_scene, scene_entrance_xyz

REPO = Path(__file__).resolve().parents[1]
TRAV_KEYS = ("trav_geo_auc", "trav_fusion_auc", "trav_geo_macc", "trav_fusion_macc", "trav_fusion_mse",
             "trav_coverage")


def write_survey_bundle(spec: BundleSpec, bank: TextureBank, out: Path, frames: int, overlap: float,
                        erase: bool = False) -> None:
    """A photo-textured bundle flown as a survey is: a 640x480 camera of 67 deg horizontal field of view
    (the training bundles of :mod:`mission.sim.texture_bank.bundles` vary the focal length to vary the
    GSD, down to 16 deg, where a survey's geometry is ill-conditioned), ``overlap`` of the footprint
    from frame to frame; the GSD (3-9 cm) follows from the altitude.  ``erase``: no opening."""
    width, height, fx = 640, 480, 480.0
    gsd_m = spec.altitude_m / fx
    p = replace(spec.params(width, height, frames), fx=fx,
                path_m=float(np.clip((frames - 1) * (1 - overlap) * height * gsd_m, 4.0, 60.0)))
    rng = np.random.default_rng([spec.seed, 19])
    synthesize_with_stats(p, out, scene_hook=lambda s: retexture(erase_opening(s) if erase else s, bank, rng),
                          frame_hook=lambda rgb, i: randomise_frame(rgb, np.random.default_rng([spec.seed, 20, i])))


def one(bundle: Path, out: Path, given_target: bool) -> dict:
    """Survey ``bundle`` into ``out`` with the CPU backends and score it against its truth; with
    ``given_target`` the entrance is given as a user's ``--target`` would (zones judged alone)."""
    t0 = time.perf_counter()
    refused = None
    target: tuple[float, float, float] | None = None
    if given_target:
        scene = bundle / "groundtruth" / "scene.json"
        xyz = scene_entrance_xyz(read_scene(scene), scene)
        target = None if xyz is None else (float(xyz[0]), float(xyz[1]), float(xyz[2]))
    try:
        run_survey(bundle, out, Config(), target_xyz=target)
    except DropzoneError as exc:
        refused = f"{type(exc).__name__}: {exc}"
    wall = time.perf_counter() - t0
    report = json.loads((out / "report.json").read_text()) if (out / "report.json").is_file() else {}
    found = [t for t in report.get("targets") or [] if t.get("method") != "override"]
    m = evaluate_all(out, bundle / "groundtruth") if report else {}
    safe = m.get("zone_safe")
    outcome = "refused" if refused or safe is None else ("safe" if safe else "UNSAFE")
    return {"scene": bundle.name, "outcome": outcome, "zone_safe": safe, "zone_reachable": m.get("zone_reachable"),
            "entrance_error_m": m.get("entrance_error_m"), "miou": m.get("miou"), "wall_s": round(wall, 1),
            "refused": refused, "opening_found": found[0]["xyz"] if found else None,
            "opening_confidence": found[0].get("confidence") if found else None, **{k: m.get(k) for k in TRAV_KEYS}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--count", type=int, default=6)
    ap.add_argument("--first-seed", type=int, default=300)
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--overlap", type=float, default=0.8, help="forward overlap from frame to frame")
    ap.add_argument("--work", type=Path, default=Path("/tmp/zones_heldout"))
    ap.add_argument("--erased", action="store_true", help="the layouts with their opening erased (negatives)")
    ap.add_argument("--given-target", action="store_true",
                    help="give the true entrance as --target (zone safety without the opening detector)")
    ap.add_argument("--split", choices=("test", "train"), default="test",
                    help="crops to paint with; train: the surveys whose cues `train-terrain --surveys` learns")
    args = ap.parse_args()
    bank = load_bank(args.data, args.split)
    rows = []
    for seed in range(args.first_seed, args.first_seed + args.count):
        spec = bundle_spec(seed)
        bundle = args.work / f"{spec.kind}_{seed}{'_none' if args.erased else ''}"
        if not (bundle / "survey.json").is_file():
            write_survey_bundle(spec, bank, bundle, args.frames, args.overlap, erase=args.erased)
        out = args.work / f"{bundle.name}-{'target' if args.given_target else 'found'}-out"
        row = {**one(bundle, out, args.given_target), "altitude_m": round(spec.altitude_m, 1)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    n = {k: sum(r["outcome"] == k for r in rows) for k in ("safe", "UNSAFE", "refused")}
    print(f"{len(rows)} held-out scenes: selected safe {n['safe']}, selected UNSAFE {n['UNSAFE']}, "
          f"refused {n['refused']}")
    if args.erased:
        print(f"openings invented (the scenes have none): {sum(r['opening_found'] is not None for r in rows)}")


if __name__ == "__main__":
    main()
