"""Zone safety with the real CPU perception on held-out photo-textured scenes (issue 18's first target).

"No selected zone unsafe, ever": every survey must select a zone that is safe in the scene's truth, or
refuse with its reason.  The scenes are repainted with crops of the *test* split of
``mission/sim/texture_bank/crops.json`` (photos the terrain classifier never saw) and flown at a
random 15-45 m, 2-10 cm GSD through the camera randomisation (:mod:`mission.sim.texture_bank.bundles`);
each runs :func:`mission.pipeline.run_survey` with no oracle (classical reconstruction and
segmentation), and :func:`mission.evaluation.evaluate_all` scores the output against its truth.

    python benchmarks/zones_heldout_eval.py [--data ../shared/data] [--count 6] [--first-seed 300]
        [--frames 10] [--work /tmp/zones_heldout]

Prints one JSON row per scene (outcome, zone safety and reachability, entrance error, mIoU, the
refusal's reason) and the totals: selected-safe, selected-UNSAFE, refused.  Bundles are kept in
``--work`` and reused.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from mission.evaluation import evaluate_all
from mission.pipeline import run_survey
from mission.sim.texture_bank.bank import load_bank
from mission.sim.texture_bank.bundles import bundle_spec, write_bundle
from perception.config import Config
from perception.errors import DropzoneError

REPO = Path(__file__).resolve().parents[1]


def one(bundle: Path, out: Path) -> dict:
    """Survey ``bundle`` into ``out`` with the CPU backends and score it against its truth."""
    t0 = time.perf_counter()
    refused = None
    try:
        run_survey(bundle, out, Config())
    except DropzoneError as exc:
        refused = f"{type(exc).__name__}: {exc}"
    wall = time.perf_counter() - t0
    m = evaluate_all(out, bundle / "groundtruth") if (out / "report.json").is_file() else {}
    safe = m.get("zone_safe")
    outcome = "refused" if refused or safe is None else ("safe" if safe else "UNSAFE")
    return {"scene": bundle.name, "outcome": outcome, "zone_safe": safe, "zone_reachable": m.get("zone_reachable"),
            "entrance_error_m": m.get("entrance_error_m"), "miou": m.get("miou"), "wall_s": round(wall, 1),
            "refused": refused}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--count", type=int, default=6)
    ap.add_argument("--first-seed", type=int, default=300)
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--work", type=Path, default=Path("/tmp/zones_heldout"))
    args = ap.parse_args()
    bank = load_bank(args.data, "test")
    rows = []
    for seed in range(args.first_seed, args.first_seed + args.count):
        spec = bundle_spec(seed)
        bundle = args.work / f"{spec.kind}_{seed}"
        if not (bundle / "survey.json").is_file():
            write_bundle(spec, bank, bundle, frames=args.frames)
        row = {**one(bundle, args.work / f"{bundle.name}-out"), "altitude_m": round(spec.altitude_m, 1),
               "gsd_cm": round(100 * spec.gsd_m, 1)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    n = {k: sum(r["outcome"] == k for r in rows) for k in ("safe", "UNSAFE", "refused")}
    print(f"{len(rows)} held-out scenes: selected safe {n['safe']}, selected UNSAFE {n['UNSAFE']}, "
          f"refused {n['refused']}")


if __name__ == "__main__":
    main()
