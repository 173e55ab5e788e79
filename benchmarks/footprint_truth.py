"""How many of the footprints the planner may choose are unsafe in truth (issue 18's safety margin).

A survey selects one zone, so "no selected zone unsafe" is a handful of draws.  This scores every
cell whose footprint :func:`planner.zones.footprint_safe` accepts (any of them could become a zone
for some target) against the scene's truth (:func:`planner.zone_metrics.footprint_safe_in_truth`,
the footprint disk wholly traversable), with the truth's reasons for the unsafe ones (a class the
UGV may not cross, slope, roughness, clearance to an obstacle; several may hold), for the shipped
fused map and, in the same run, for geometry alone (T = T_geo: the veto without semantics), which
says what the terrain classes add.

    python benchmarks/footprint_truth.py --work /tmp/zones_heldout [--suffix found-out] [--sample 2000]

``--work`` as :mod:`benchmarks.zones_heldout_eval` leaves it: each ``B-<suffix>/maps.npz`` beside
its bundle ``B`` (with ``B/groundtruth/terrain.npz``).  Prints one row per survey and the totals.
"""

from __future__ import annotations

import argparse
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np

from mission.sim.synth.truth import TraversabilityCriteria
from perception.config import ZoneConfig
from perception.groundtruth import TerrainTruth, read_terrain
from perception.maps_io import load_maps_npz
from perception.types import TraversabilityMap
from planner.zone_metrics import footprint_safe_in_truth, footprint_truth_cells
from planner.zones import footprint_safe


def _reasons(truth: TerrainTruth, xy: np.ndarray, radius_m: float) -> set[str]:
    """Which truth criteria (:class:`TraversabilityCriteria`, the generator's) fail on the cells of
    the footprint disk about ``xy`` (2,)."""
    c = TraversabilityCriteria()
    ii, jj = footprint_truth_cells(truth, xy, radius_m)
    if not ((ii >= 0) & (ii < truth.class_id.shape[0]) & (jj >= 0) & (jj < truth.class_id.shape[1])).all():
        return {"off the truth grid"}
    bad = ~truth.traversable[ii, jj]
    out = set()
    if (~np.isin(truth.class_id[ii, jj], c.classes) & bad).any():
        out.add("class")
    for name, key, fails in (("slope", "slope_deg", lambda v: v > c.slope_max_deg),
                             ("roughness", "roughness_m", lambda v: v > c.roughness_max_m),
                             ("clearance", "clearance_m", lambda v: v < c.clearance_min_m)):
        if key in truth.extra and (fails(truth.extra[key][ii, jj]) & bad).any():
            out.add(name)
    return out or {"other"}


def score(tmap: TraversabilityMap, truth: TerrainTruth, cfg: ZoneConfig, sample: int,
          rng: np.random.Generator) -> tuple[int, float, Counter]:
    """Footprint-safe cells of ``tmap``, the share of a random ``sample`` of them unsafe in truth,
    and the truth's reasons (counts over the unsafe ones)."""
    safe, _ = footprint_safe(tmap, cfg)
    rows, cols = np.nonzero(safe)
    if len(rows) == 0:
        return 0, 0.0, Counter()
    pick = rng.choice(len(rows), min(sample, len(rows)), replace=False)
    xc, yc = tmap.cell_centres()
    reasons: Counter = Counter()
    unsafe = 0
    for k in pick:
        xy = np.array([xc[cols[k]], yc[rows[k]]])
        if not footprint_safe_in_truth(truth, xy, cfg.footprint_radius_m):
            unsafe += 1
            reasons.update(_reasons(truth, xy, cfg.footprint_radius_m))
    return len(rows), unsafe / len(pick), reasons


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--suffix", default="found-out")
    ap.add_argument("--sample", type=int, default=2000, help="footprints scored per survey and map")
    a = ap.parse_args(argv)
    cfg = ZoneConfig()
    totals = {"fused": [0, 0.0, Counter()], "geometry": [0, 0.0, Counter()]}
    outs = sorted(p for p in a.work.glob(f"*-{a.suffix}") if (p / "maps.npz").is_file())
    if not outs:
        raise SystemExit(f"no */maps.npz under {a.work} with suffix -{a.suffix}")
    for out in outs:
        bundle = out.parent / out.name[: -len(a.suffix) - 1]
        truth = read_terrain(bundle / "groundtruth" / "terrain.npz")
        fused = load_maps_npz(out / "maps.npz")
        row = [f"{bundle.name:22s}"]
        for name, tmap in (("fused", fused), ("geometry", replace(fused, T=fused.T_geo))):
            n, share, why = score(tmap, truth, cfg, a.sample, np.random.default_rng(0))
            t = totals[name]
            t[0] += n
            t[1] += share * n
            t[2].update(why)
            row.append(f"{name}: {n:6d} safe, {share:6.1%} unsafe in truth")
        print("  ".join(row), flush=True)
    for name, (n, bad, why) in totals.items():
        print(f"{name:8s}: {n} footprint-safe cells, {bad / max(n, 1):.1%} unsafe in truth; reasons (sampled): "
              f"{dict(why.most_common())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
