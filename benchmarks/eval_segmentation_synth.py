"""Segmentation accuracy on synthetic bundles: mIoU, id consistency, keyframes, entrance error.

Geometry is the bundle's ground truth (true depth and poses), so the figures measure the
semantic branch alone; that geometry is also passed to the backend (height cues for the
classifier) unless ``--no-recon``.  Usage::

    python benchmarks/eval_segmentation_synth.py --work /tmp/segeval --scenes culvert vent field --seeds 0 1 2
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from perception.bundle import read_bundle
from perception.config import SegmentationConfig
from perception.eval_segmentation import entrance_error_m, id_consistency, mean_iou, per_class_iou, region_ids
from perception.groundtruth import read_depth, read_label, read_poses_csv, read_scene, read_terrain
from perception.resample import resize_nearest
from perception.segmentation.lifting import lift_segmentation
from perception.segmentation.registry import segment
from perception.segmentation.targets import entrance_target
from perception.types import Reconstruction


def evaluate_bundle(root: Path, cfg: SegmentationConfig, with_recon: bool = True) -> dict:
    b = read_bundle(root, check_images=False)
    gt = b.groundtruth
    frames = list(b.iter_frames())
    labels = np.stack([read_label(gt / "labels" / f"{f.index:06d}.png") for f in b.frames])
    depth = np.stack([read_depth(gt / "depth" / f"{f.index:06d}.npy") for f in b.frames]).astype(np.float32)
    idx, T = read_poses_csv(gt / "poses.csv")
    K = np.repeat(b.camera.K[None], len(frames), 0)
    recon = Reconstruction(T, K, depth, (depth > 0).astype(np.float32), idx, np.ones(len(idx), bool), "oracle", True)
    t0, c0 = time.perf_counter(), time.process_time()
    seg = segment(frames, cfg, recon=recon if with_recon else None)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    pred = resize_nearest(seg.class_maps(), *labels.shape[1:])  # maps are at the working resolution
    terrain = read_terrain(gt / "terrain.npz")
    reg, cell = region_ids(labels, depth, K, T, terrain.class_id, terrain.x0, terrain.y0, terrain.res)
    lifted = lift_segmentation(recon, seg, cfg.voxel_m)
    ent = entrance_target(lifted.cloud, cfg.medoid_max_points)
    truth_ent = np.asarray(read_scene(gt / "scene.json")["entrance"]["xyz"])
    err = entrance_error_m(ent.xyz if ent else None, truth_ent)
    return {
        "bundle": root.name,
        "miou": mean_iou(pred, labels),
        "iou": {int(k): round(v, 3) for k, v in per_class_iou(pred, labels).items()},
        "id_consistency": id_consistency(resize_nearest(seg.instance_maps, *labels.shape[1:])[:, ::4, ::4], reg, cell),
        "keyframe_ratio": seg.keyframe_ratio,
        "entrance_error_m": err,
        "entrance_error_xy_m": None if ent is None else float(np.linalg.norm(ent.xyz[:2] - truth_ent[:2])),
        "entrance_method": None if ent is None else ent.method,
        "instances": seg.n_instances,
        "segment_wall_s_per_frame": wall / len(frames),
        "segment_cpu_s_per_frame": cpu / len(frames),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/segeval"))
    ap.add_argument("--scenes", nargs="+", default=["culvert", "vent", "field"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--altitude", type=float, default=20.0)
    ap.add_argument("--delta", type=float, default=None, help="override keyframe_delta")
    ap.add_argument("--model", type=Path, default=None, help="terrain model (default: shipped)")
    ap.add_argument("--no-recon", action="store_true", help="segment without the geometry (colour cues only)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    from mission.sim.synth.generate import SynthParams, synthesize

    cfg = SegmentationConfig(**({"keyframe_delta": args.delta} if args.delta is not None else {}),
                             terrain_model=args.model)
    rows = []
    for scene in args.scenes:
        for seed in args.seeds:
            root = args.work / f"{scene}_{seed}_{args.altitude:g}m"
            if not (root / "groundtruth" / "scene.json").is_file():
                synthesize(SynthParams(scene=scene, seed=seed, altitude=args.altitude, frames=args.frames), root)
            r = evaluate_bundle(root, cfg, with_recon=not args.no_recon)
            rows.append(r)
            print(json.dumps(r))
    summary = {k: float(np.mean([r[k] for r in rows if r[k] is not None]))
               for k in ("miou", "id_consistency", "keyframe_ratio", "entrance_error_m", "segment_cpu_s_per_frame")}
    summary["entrance_found"] = sum(r["entrance_error_m"] is not None for r in rows)
    summary["bundles"] = len(rows)
    print("mean:", json.dumps(summary))
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "mean": summary}, indent=2))


if __name__ == "__main__":
    main()
