"""All metric groups of ``dropzone evaluate``, assembled where every stage may be imported.

:mod:`perception.evaluate` owns the key list and the trajectory group; planner metrics cannot
live there (imports run mission -> planner -> perception), so the full registry is built here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from perception.bundle import read_camera
from perception.eval_depth import depth_metrics
from perception.eval_segmentation import entrance_error_m, id_consistency, keyframe_ratio, mean_iou, region_ids
from perception.eval_traversability import evaluate_traversability, seen_cells
from perception.evaluate import METRIC_GROUPS, EvalInputs, MetricGroup, MetricValue, evaluate
from perception.groundtruth import (
    read_depth,
    read_label,
    read_poses_csv,
    read_scene,
    read_terrain,
    scene_entrance_xyz,
)
from perception.maps_io import load_maps_npz
from perception.resample import resize_nearest
from planner.zone_metrics import zone_group

__all__ = [
    "ALL_GROUPS", "evaluate_all", "depth_group", "entrance_group", "labelled_segmentation", "segmentation_group",
    "traversability_group",
]


def traversability_group(inputs: EvalInputs) -> dict[str, MetricValue]:
    """Table III metrics over the ground-truth cells seen by at least one frame (DESIGN.md)."""
    maps, terrain = inputs.out_dir / "maps.npz", inputs.truth_dir / "terrain.npz"
    poses, camera = inputs.truth_dir / "poses.csv", inputs.truth_dir.parent / "camera.json"
    if not (maps.is_file() and terrain.is_file() and poses.is_file() and camera.is_file()):
        return {}
    truth = read_terrain(terrain)
    cam = read_camera(camera)
    _, T_wc = read_poses_csv(poses)
    seen = seen_cells(truth, T_wc, cam.K, cam.width, cam.height) & np.isfinite(truth.height)
    return evaluate_traversability(load_maps_npz(maps), truth, seen)


def depth_group(inputs: EvalInputs) -> dict[str, MetricValue]:
    """AbsRel, δ<1.25 and coverage of ``OUT/depth.npz`` (metric) against ``groundtruth/depth/``."""
    pred_path, gt_dir = inputs.out_dir / "depth.npz", inputs.truth_dir / "depth"
    if not pred_path.is_file() or not gt_dir.is_dir():
        return {}
    with np.load(pred_path) as d:
        idx, depth, conf = d["frame_indices"], d["depth"], d["depth_conf_u8"].astype(np.float32) / 255.0
    truth = np.stack([read_depth(gt_dir / f"{int(i):06d}.npy") for i in idx])
    return depth_metrics(depth, conf, truth)


def entrance_group(inputs: EvalInputs) -> dict[str, MetricValue]:
    """Entrance error of the report's first detected target against ``scene.json`` (either form)."""
    scene = inputs.truth_dir / "scene.json"
    targets = (inputs.report or {}).get("targets") or []
    first = targets[0] if targets and isinstance(targets[0], dict) else {}
    if not scene.is_file() or first.get("xyz") is None or first.get("method") in ("override", "survey hint"):
        return {}
    truth_xyz = scene_entrance_xyz(read_scene(scene), scene)
    if truth_xyz is None:
        return {}
    return {"entrance_error_m": entrance_error_m(np.asarray(first["xyz"], dtype=np.float64), truth_xyz)}


def labelled_segmentation(out_dir: Path, truth_dir: Path
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Frame indices (N,), class and instance maps (N, H, W) resized to the labels, and the true
    labels (N, H, W) of the frames of ``OUT/segmentation.npz`` that have a label image (None: none)."""
    seg_path, labels_dir = out_dir / "segmentation.npz", truth_dir / "labels"
    if not seg_path.is_file() or not labels_dir.is_dir():
        return None
    with np.load(seg_path) as seg:
        idx, classes, instances = seg["frame_indices"], seg["class_maps"], seg["instance_maps"]
    have = np.array([(labels_dir / f"{int(i):06d}.png").is_file() for i in idx], dtype=bool)
    if not have.any():
        return None
    idx, classes, instances = idx[have], classes[have], instances[have]
    labels = np.stack([read_label(labels_dir / f"{int(i):06d}.png") for i in idx])
    if classes.shape[1:] != labels.shape[1:]:  # maps are kept at the segmentation's working resolution
        classes, instances = (resize_nearest(m, *labels.shape[1:]) for m in (classes, instances))
    return idx, classes, instances, labels


def segmentation_group(inputs: EvalInputs) -> dict[str, MetricValue]:
    """mIoU, temporal id consistency and keyframe ratio from ``OUT/segmentation.npz`` against the
    true label images of the frames that have one (others are left out, never a crash)."""
    out: dict[str, MetricValue] = {}
    gt = inputs.truth_dir
    seg_path = inputs.out_dir / "segmentation.npz"
    if not seg_path.is_file() or not (gt / "labels").is_dir():
        return out
    with np.load(seg_path) as seg:
        out["keyframe_ratio"] = keyframe_ratio(len(seg["keyframes"]), int(seg["n_frames"]))
    got = labelled_segmentation(inputs.out_dir, gt)
    if got is None:
        return out
    idx, classes, instances, labels = got
    out["miou"] = mean_iou(classes, labels)
    depth_dir, camera, poses = gt / "depth", gt.parent / "camera.json", gt / "poses.csv"
    if not (depth_dir.is_dir() and camera.is_file() and poses.is_file() and (gt / "terrain.npz").is_file()):
        return out
    gt_idx, T_all = read_poses_csv(poses)
    pose_of = dict(zip(gt_idx.tolist(), T_all, strict=True))
    keep = [k for k, i in enumerate(idx) if int(i) in pose_of and (depth_dir / f"{int(i):06d}.npy").is_file()]
    if not keep:
        return out
    idx, labels, instances = idx[keep], labels[keep], instances[keep]
    T = np.stack([pose_of[int(i)] for i in idx])
    depth = np.stack([read_depth(depth_dir / f"{int(i):06d}.npy") for i in idx])
    K = np.repeat(read_camera(camera).K[None], len(idx), axis=0)
    terrain = read_terrain(gt / "terrain.npz")
    reg, cell = region_ids(labels, depth, K, T, terrain.class_id, terrain.x0, terrain.y0, terrain.res)
    out["id_consistency"] = id_consistency(instances[:, ::4, ::4], reg, cell)
    return out


ALL_GROUPS: dict[str, MetricGroup] = {
    **METRIC_GROUPS,
    "depth": depth_group,
    "segmentation": segmentation_group,
    "entrance": entrance_group,
    "traversability": traversability_group,
    "zones": zone_group,
}


def evaluate_all(out_dir: str | Path, truth_dir: str | Path) -> dict[str, MetricValue]:
    """Every metric key for a survey output against a ``groundtruth/`` folder."""
    return evaluate(out_dir, truth_dir, ALL_GROUPS)
