"""Where the traversability AUC on seen cells is lost: coverage, geometry or semantics (issue 18).

For each survey output (``OUT`` beside its bundle, as :mod:`benchmarks.zones_heldout_eval` leaves
them in ``--work``) the map is scored over the seen ground-truth cells (DESIGN.md "Outputs") and
over the seen cells the map knows, with the causes of the traversable cells it does not certify
(:func:`causes`: no depth, low-confidence depth, which test failed), and as the hard veto of old
(:func:`hard_veto`); then it is
rebuilt from ``OUT/cloud.npz`` with the real classes, with each point relabelled by the true class
of its cell (oracle semantics, real geometry), and from the true height grid with the real classes
(oracle geometry).  The gap between the rows says which stage to fix.

    python benchmarks/trav_decompose.py --work /tmp/zones_heldout [--suffix found-out]
    python benchmarks/trav_decompose.py --out OUT --bundle SURVEY   (one survey, e.g. brighton_beach)
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from perception.bev import BevGrid, grid_cloud
from perception.bundle import read_camera
from perception.cloud import lift_frames
from perception.config import TraversabilityConfig
from perception.eval_traversability import binary_metrics, evaluate_traversability, resample_map, seen_cells
from perception.groundtruth import TerrainTruth, read_poses_csv, read_terrain
from perception.maps_io import load_maps_npz
from perception.traversability import (
    bump_m,
    clearance_m,
    height_step_m,
    traversability_from_grid,
    traversability_map,
    with_alpha,
)
from perception.types import TraversabilityMap


def _truth_class_at(truth: TerrainTruth, xy: np.ndarray) -> np.ndarray:
    j = np.clip(np.floor((xy[:, 0] - truth.x0) / truth.res).astype(int), 0, truth.class_id.shape[1] - 1)
    i = np.clip(np.floor((xy[:, 1] - truth.y0) / truth.res).astype(int), 0, truth.class_id.shape[0] - 1)
    return truth.class_id[i, j].astype(np.int64)


def _scores(tmap: TraversabilityMap, truth: TerrainTruth, seen: np.ndarray) -> dict[str, float | None]:
    """Fusion and geometry AUC over all seen cells and over the seen cells the map knows."""
    on = resample_map(tmap, truth.x0, truth.y0, truth.res, truth.traversable.shape)
    m = evaluate_traversability(tmap, truth, seen)
    kn = seen & on.known
    lab = truth.traversable[kn]
    known_fus = binary_metrics(np.nan_to_num(on.T[kn]), lab)["auc"]
    known_geo = binary_metrics(np.nan_to_num(with_alpha(on, 1.0)[kn]), lab)["auc"]
    pos = truth.traversable & seen
    return {"auc_fus": m["trav_fusion_auc"], "auc_geo": m["trav_geo_auc"], "auc_fus_known": known_fus,
            "auc_geo_known": known_geo, "coverage": m["trav_coverage"],
            "pos_unknown": float((pos & ~on.known).sum() / max(pos.sum(), 1)),
            "pos_T0": float((pos & on.known & (np.nan_to_num(on.T) <= 0)).sum() / max(pos.sum(), 1)),
            "neg_pass": float((~truth.traversable & seen & (np.nan_to_num(on.T) > 0.5)).sum()
                              / max((~truth.traversable & seen).sum(), 1))}


def causes(out: Path, truth: TerrainTruth, seen: np.ndarray, cam_K: np.ndarray, width: int,
           cfg: TraversabilityConfig) -> dict[str, float]:
    """Why traversable seen cells are not certified, as shares of them: unknown with no depth pixel
    at all (``unk_nodepth``) or with only depth below the lifting confidence (``unk_lowconf``), and
    known but failing a certification test (``unc_*``, a cell may fail several)."""
    tmap = load_maps_npz(out / "maps.npz")
    on = resample_map(tmap, truth.x0, truth.y0, truth.res, truth.traversable.shape)
    with np.load(out / "depth.npz") as d:
        idx, depth, conf = d["frame_indices"], d["depth"], d["depth_conf_u8"] / 255.0
    pidx, T_wc = read_poses_csv(out / "poses.csv")
    pose = dict(zip(pidx.tolist(), T_wc, strict=True))
    K = cam_K.copy()
    K[:2] *= depth.shape[2] / width
    cloud = lift_frames(depth, conf, np.repeat(K[None], len(idx), 0), np.stack([pose[int(i)] for i in idx]))
    any_depth = grid_cloud((cloud.xyz.astype(np.float64), np.zeros(len(cloud.xyz), np.int64)), truth.res,
                           (truth.x0, truth.y0, *truth.traversable.shape)).known
    pos = seen & truth.traversable
    n = max(int(pos.sum()), 1)
    h, k = tmap.height, tmap.known
    step = height_step_m(h, k)
    with np.errstate(invalid="ignore"):
        fails = {"conf": tmap.conf < cfg.min_geo_conf, "slope": ~(tmap.slope <= cfg.certify_slope_deg),
                 "bump": bump_m(h, k) > cfg.max_bump_m, "step": step > cfg.step_m,
                 "step_clearance": clearance_m(k & (step > cfg.step_m), tmap.res) < cfg.d_hard_m}
    uncert = pos & on.known & ~(on.T_geo > 0.5)
    row = {"unk_nodepth": float((pos & ~on.known & ~any_depth).sum() / n),
           "unk_lowconf": float((pos & ~on.known & any_depth).sum() / n), "uncertified": float(uncert.sum() / n)}
    rows, cols = truth.traversable.shape
    xc, yc = truth.x0 + (np.arange(cols) + 0.5) * truth.res, truth.y0 + (np.arange(rows) + 0.5) * truth.res
    ii, jj = tmap.cell_of(np.stack(np.meshgrid(xc, yc), axis=-1))  # truth cell -> map cell (known ones lie inside)
    ii, jj = np.clip(ii, 0, tmap.shape[0] - 1), np.clip(jj, 0, tmap.shape[1] - 1)
    for name, f in fails.items():
        row[f"unc_{name}"] = float((uncert & f[ii, jj]).sum() / n)
    return row


def hard_veto(tmap: TraversabilityMap) -> TraversabilityMap:
    """The map as it was before uncertified cells kept a ranking score (``uncertified_max = 0``):
    exact, since that score is the only thing the option changes."""
    cert = tmap.known & (tmap.T_geo > 0.5)
    return replace(tmap, T_geo=np.where(cert, tmap.T_geo, 0.0), T=np.where(cert, tmap.T, 0.0))


def decompose(out: Path, bundle: Path, cfg: TraversabilityConfig) -> dict[str, object]:
    gt = bundle / "groundtruth"
    truth = read_terrain(gt / "terrain.npz")
    cam = read_camera(bundle / "camera.json")
    _, T_wc = read_poses_csv(gt / "poses.csv")
    seen = seen_cells(truth, T_wc, cam.K, cam.width, cam.height) & np.isfinite(truth.height)
    row: dict[str, object] = {"scene": bundle.name, "pos_share": round(float(truth.traversable[seen].mean()), 3)}
    tmap = load_maps_npz(out / "maps.npz")
    row["map"] = _scores(tmap, truth, seen)
    row["causes"] = causes(out, truth, seen, cam.K, cam.width, cfg)
    row["hard_veto"] = _scores(hard_veto(tmap), truth, seen)
    with np.load(out / "cloud.npz") as c:
        xyz, cls, conf = c["xyz"], c["class_id"].astype(np.int64), c["confidence"].astype(np.float64)
    win = (tmap.x0, tmap.y0, *tmap.shape)
    row["cloud"] = _scores(traversability_map((xyz, cls, conf), cfg, win), truth, seen)
    row["oracle_sem"] = _scores(traversability_map((xyz, _truth_class_at(truth, xyz[:, :2]), conf), cfg, win),
                                truth, seen)
    pred = resample_map(tmap, truth.x0, truth.y0, truth.res, truth.traversable.shape)
    h = np.where(np.isfinite(truth.height), truth.height, np.nan)
    known = np.isfinite(h)
    grid = BevGrid(truth.x0, truth.y0, truth.res, known.astype(np.int64), h,
                   np.where(pred.known, pred.class_id, truth.class_id).astype(np.uint8), known.astype(np.float64))
    row["oracle_geo"] = _scores(traversability_from_grid(grid, cfg.model_copy(update={"d_res": truth.res})),
                                truth, seen)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path)
    ap.add_argument("--suffix", default="found-out", help="output folders are BUNDLE-SUFFIX")
    ap.add_argument("--out", type=Path, help="one survey output (with --bundle) instead of --work")
    ap.add_argument("--bundle", type=Path)
    args = ap.parse_args()
    cfg = TraversabilityConfig()
    rows = []
    pairs = ([(args.out, args.bundle)] if args.out is not None else
             [(o, args.work / o.name[: -len(args.suffix) - 1]) for o in sorted(args.work.glob(f"*-{args.suffix}"))])
    for out, bundle in pairs:
        if (out / "maps.npz").is_file() and (bundle / "groundtruth" / "terrain.npz").is_file():
            row = decompose(out, bundle, cfg)
            rows.append(row)
            print(json.dumps({k: ({q: None if x is None else round(x, 3) for q, x in v.items()}
                                  if isinstance(v, dict) else v) for k, v in row.items()}), flush=True)
    for key in ("map", "causes", "hard_veto", "cloud", "oracle_sem", "oracle_geo"):
        vals = {k: np.mean([r[key][k] for r in rows if r[key][k] is not None])  # type: ignore[index]
                for k in rows[0][key]} if rows else {}  # type: ignore[index]
        print(key, json.dumps({k: round(float(v), 3) for k, v in vals.items()}))


if __name__ == "__main__":
    main()
