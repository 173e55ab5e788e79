"""Per-class confusion of terrain classifiers on held-out photo-textured bundles and on brighton_beach.

Bundles (``groundtruth/labels``): every frame at the classical backend's working scale, regions
from its proposer with height cues from the bundle's true depth and poses (as at run time with a
metric reconstruction), each pixel scored against its true label.  brighton_beach (no labels,
only the pseudo-ground-truth ``terrain.npz`` class grid): every frame is classified by colour
alone (no metric depth there), and each known DSM cell is scored in the frame where it projects
nearest the image centre (as the data set's ortho was made; fx = ``fx_fit_to_dsm``), at the
working scale 0.5 (640x360, as the figures before issue 18's CNN were made) and at the scale a
survey uses (``ClassicalParams.scale_for``: 370x208).  Several models are scored in the same run,
so the shipped model is the baseline; the classifier's own time per frame (descriptors, patches,
network; proposals excluded) is printed for each.

Bundles are scored two ways: *pooled* (one confusion over all bundles' pixels) and *per bundle*
(the mean of each bundle's own mIoU).  A survey (``dropzone evaluate``) scores one bundle, so the
per-bundle mean is the figure to compare a survey's ``miou`` with; pooling lets a class that is
rare in one bundle (a car of a few hundred pixels) borrow its IoU from the bundles where it is
large (seeds 200–202: 0.552 pooled, 0.423 per bundle; seeds 203–205: 0.468, 0.471).
With ``--depth-noise`` the bundles are scored a second time with cues from their true depth given
the classical reconstruction's blur, noise and holes (:mod:`perception.segmentation.depth_noise`,
the same draw for every model), a stand-in for a survey's reconstructed depth on bundles the
reconstruction does not register.

    python benchmarks/eval_terrain_confusion.py --model old=/tmp/old.pt --model new=weights.pt \
        --bundles B1 B2 --brighton ../shared/data/brighton_beach --md OUT.md
"""

from __future__ import annotations

import argparse
import json
import time
import zlib
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np

from perception.bundle import read_bundle
from perception.groundtruth import read_depth, read_label, read_poses_csv, read_terrain
from perception.segmentation.classical import ClassicalParams, working_image
from perception.segmentation.depth_noise import DepthNoise, perturb_depth
from perception.segmentation.height_cues import height_cues
from perception.segmentation.masks import resize_labels
from perception.segmentation.terrain_classifier import TerrainClassifier, load_classifier

NAMES = ("unknown", "paved", "soil", "grass", "gravel", "rock", "water", "vegetation", "structure", "vehicle",
         "opening")
C = len(NAMES)
#: classifier seconds and frames per (model id, frame size)
TIMES: dict[tuple[int, tuple[int, int]], list[float]] = defaultdict(lambda: [0.0, 0])


def _predict(clf: TerrainClassifier, small: np.ndarray, cues, params: ClassicalParams) -> np.ndarray:
    regions = params.proposer.labels(small, None if cues is None else cues.above)
    t0 = time.perf_counter()
    ids, probs, _ = clf.classify_regions(small, regions, cues)
    acc = TIMES[(id(clf), small.shape[:2])]
    acc[0] += time.perf_counter() - t0
    acc[1] += 1
    lut = np.zeros(int(ids.max()) + 1 if len(ids) else 1, np.int64)
    lut[ids] = probs.argmax(1)
    return np.where(regions >= 0, lut[np.clip(regions, 0, None)], 0)


def bundle_confusion(clf: TerrainClassifier, bundles: list[str], params: ClassicalParams,
                     noise: DepthNoise | None = None) -> np.ndarray:
    conf = np.zeros((C, C), np.int64)
    for b in bundles:
        bundle = read_bundle(b, check_images=False)
        gt = bundle.groundtruth
        pidx, T = read_poses_csv(gt / "poses.csv")
        pose = dict(zip(pidx.tolist(), T, strict=True))
        for pos, rec in enumerate(bundle.frames):
            small = working_image(bundle.load_frame(pos).image, params.working_scale)
            depth = read_depth(gt / "depth" / f"{rec.index:06d}.npy")
            if noise is not None:
                depth = perturb_depth(depth, np.random.default_rng([zlib.crc32(Path(b).name.encode()), pos, 31]), noise)
            cues = height_cues(depth, bundle.camera.K, pose[rec.index], small.shape[:2], params.height)
            pred = _predict(clf, small, cues, params)
            truth = resize_labels(read_label(gt / "labels" / f"{rec.index:06d}.png"), *small.shape[:2])
            ok = truth > 0
            conf += np.bincount(truth[ok].astype(np.int64) * C + pred[ok], minlength=C * C).reshape(C, C)
    return conf


def per_bundle_miou(confs: list[np.ndarray]) -> float:
    """Mean of each bundle's own mIoU (what a survey of that bundle is scored), NaN for none."""
    vals = [m for m in (miou(c)[0] for c in confs) if np.isfinite(m)]
    return float(np.mean(vals)) if vals else float("nan")


def brighton_confusion(clf: TerrainClassifier, root: Path, params: ClassicalParams, runtime_scale: bool = False
                       ) -> np.ndarray:
    terrain = read_terrain(root / "groundtruth" / "terrain.npz")
    cam = json.loads((root / "camera.json").read_text())
    s = params.scale_for(cam["height"], cam["width"]) if runtime_scale else params.working_scale
    fx, cx, cy = cam["fx_fit_to_dsm"] * s, (cam["width"] * s - 1) / 2, (cam["height"] * s - 1) / 2
    rows, cols = np.nonzero(np.isfinite(terrain.height) & (terrain.class_id > 0))
    world = np.column_stack([terrain.x0 + (cols + 0.5) * terrain.res, terrain.y0 + (rows + 0.5) * terrain.res,
                             terrain.height[rows, cols], np.ones(len(rows))])
    truth = terrain.class_id[rows, cols].astype(np.int64)
    best_r = np.full(len(rows), np.inf)
    best_pred = np.zeros(len(rows), np.int64)
    pidx, T = read_poses_csv(root / "groundtruth" / "poses.csv")
    for i, T_wc in zip(pidx, T, strict=True):
        img = cv2.cvtColor(cv2.imread(str(root / "frames" / f"{int(i):06d}.jpg")), cv2.COLOR_BGR2RGB)
        small = working_image(img, s)
        pc = (np.linalg.inv(T_wc) @ world.T).T
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = fx * pc[:, 0] / z + cx, fx * pc[:, 1] / z + cy
        h, w = small.shape[:2]
        inside = (z > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
        r = np.hypot(u - cx, v - cy)
        take = inside & (r < best_r)
        if not take.any():
            continue
        pred = _predict(clf, small, None, params)
        best_r[take] = r[take]
        best_pred[take] = pred[np.round(v[take]).astype(int), np.round(u[take]).astype(int)]
    seen = np.isfinite(best_r)
    return np.bincount(truth[seen] * C + best_pred[seen], minlength=C * C).reshape(C, C)


def miou(conf: np.ndarray) -> tuple[float, dict[int, float]]:
    inter = np.diag(conf).astype(float)
    union = conf.sum(0) + conf.sum(1) - inter
    iou = {k: float(inter[k] / union[k]) for k in range(1, C) if conf[k].sum() > 0}
    return float(np.mean(list(iou.values()))) if iou else float("nan"), iou


def markdown(title: str, conf: np.ndarray) -> str:
    m, iou = miou(conf)
    present = [k for k in range(1, C) if conf[k].sum() > 0]
    lines = [f"### {title}: mIoU {m:.3f} over {len(present)} classes", "",
             "rows: ground truth, columns: predicted, each row in % of its pixels/cells (n = its count)", "",
             "| truth \\ pred | " + " | ".join(NAMES[k][:5] for k in range(C)) + " | n | IoU |",
             "|" + "---|" * (C + 3)]
    for k in present:
        row = conf[k] / max(conf[k].sum(), 1) * 100
        lines.append(f"| {NAMES[k]} | " + " | ".join(f"{v:.0f}" for v in row) + f" | {conf[k].sum()} | {iou[k]:.2f} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", action="append", required=True, help="NAME=PATH (repeatable)")
    ap.add_argument("--bundles", nargs="*", default=[])
    ap.add_argument("--brighton", default=None)
    ap.add_argument("--depth-noise", action="store_true",
                    help="also score the bundles with cues from reconstruction-like noisy depth")
    ap.add_argument("--md", default=None, help="write the markdown here too")
    a = ap.parse_args()
    params = ClassicalParams()
    parts = []
    variants = ((None, DepthNoise()) if a.depth_noise else (None,)) if a.bundles else ()
    for spec in a.model:
        name, path = spec.split("=", 1)
        clf = load_classifier(path)
        for noise in variants:
            confs = [bundle_confusion(clf, [b], params, noise) for b in a.bundles]
            c = np.sum(confs, axis=0)
            per = per_bundle_miou(confs)
            cues = "" if noise is None else ", cues from noisy depth"
            parts.append(markdown(f"{name} on held-out photo-textured bundles ({len(a.bundles)}){cues}", c)
                         + f"\nmean of the per-bundle mIoU (as a survey is scored): {per:.3f}\n")
            print(name, f"held-out{cues} mIoU pooled", round(miou(c)[0], 3), "per bundle", round(per, 3), flush=True)
        if a.brighton:
            for runtime, label in ((False, "640x360"), (True, "survey scale 370x208")):
                c = brighton_confusion(clf, Path(a.brighton), params, runtime)
                parts.append(markdown(f"{name} on brighton_beach at {label} (pseudo ground truth, colour only)", c))
                print(name, f"brighton {label} mIoU", round(miou(c)[0], 3), flush=True)
        for (key, hw), (sec, n) in TIMES.items():
            if key == id(clf):
                print(f"{name}: classifier {1000 * sec / n:.0f} ms per {hw[1]}x{hw[0]} frame ({n} frames)", flush=True)
    text = "\n".join(parts)
    print(text)
    if a.md:
        Path(a.md).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
