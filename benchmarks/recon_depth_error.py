"""How a survey's reconstructed depth differs from the truth, and whether DepthNoise mimics it.

For each (bundle, survey output) pair: the output's ``depth.npz`` (confidence >= 0.5) against the
bundle's true depth resized to it — residual std and 1.4826·MAD (median-scaled), the std left
after blurring the truth (the matching window), autocorrelation of the residual, its
low-frequency part, holes and their share near the border — then the median ``above`` and
``rough`` cues on flat grass from the reconstruction, from true depth through
:func:`~perception.segmentation.depth_noise.perturb_depth`, and from true depth (medians over
frames).  The figures behind ``DepthNoise``'s defaults (``weights/README.md``) came from train-split
bundles; do not fit them to the test split.

    python benchmarks/recon_depth_error.py BUNDLE SURVEY_OUT [BUNDLE SURVEY_OUT ...]
"""

from __future__ import annotations

import sys

import cv2
import numpy as np

from perception.bundle import read_bundle
from perception.groundtruth import read_depth, read_label, read_poses_csv
from perception.segmentation.depth_noise import perturb_depth
from perception.segmentation.height_cues import height_cues
from perception.segmentation.masks import resize_labels

GRASS = 3


def _autocorr(r: np.ndarray, ok: np.ndarray, lag: int) -> float:
    m = ok[:, :-lag] & ok[:, lag:]
    return float(np.corrcoef(r[:, :-lag][m], r[:, lag:][m])[0, 1])


def frame_stats(bundle_dir: str, out_dir: str) -> dict[str, float]:
    b = read_bundle(bundle_dir, check_images=False)
    with np.load(f"{out_dir}/depth.npz") as d:
        idx, dep, conf = d["frame_indices"], d["depth"], d["depth_conf_u8"] / 255.0
    pose = dict(zip(*read_poses_csv(f"{out_dir}/poses.csv"), strict=True))
    tpose = dict(zip(*read_poses_csv(f"{bundle_dir}/groundtruth/poses.csv"), strict=True))
    h, w = dep.shape[1:]
    K = b.camera.K.copy()
    K[:2] *= w / b.camera.width
    rows: dict[str, list[float]] = {}
    for k, i in enumerate(int(v) for v in idx):
        true = cv2.resize(read_depth(f"{bundle_dir}/groundtruth/depth/{i:06d}.npy").astype(np.float32), (w, h),
                          interpolation=cv2.INTER_AREA)
        ok = conf[k] >= 0.5
        r = np.where(ok, dep[k] - np.median(dep[k][ok] / true[ok]) * true, 0).astype(np.float32)
        r[ok] -= np.median(r[ok])
        lf = cv2.GaussianBlur(r, (0, 0), 40) / np.maximum(cv2.GaussianBlur(ok.astype(np.float32), (0, 0), 40), 1e-3)
        blur = dep[k] - cv2.GaussianBlur(true, (0, 0), 2.5)
        border = np.ones((h, w), bool)
        border[10:-10, 10:-10] = False
        stats = {"depth_m": float(np.median(true)), "std_m": float(np.std(r[ok])),
                 "mad_m": float(1.4826 * np.median(np.abs(r[ok]))),
                 "std_vs_blur2.5_m": float(np.std(blur[ok] - np.median(blur[ok]))),
                 "lowfreq40_m": float(np.std(lf[ok])), "holes": float(1 - ok.mean()),
                 "holes_at_border": float((~ok & border).sum() / max((~ok).sum(), 1))}
        stats.update({f"autocorr{lag}": _autocorr(r, ok, lag) for lag in (1, 2, 4, 8)})
        lab = resize_labels(read_label(f"{bundle_dir}/groundtruth/labels/{i:06d}.png"), h, w)
        noisy = perturb_depth(true, np.random.default_rng(i))
        sources = {"recon": (np.where(ok, dep[k], 0), pose.get(i)), "noisy": (noisy, tpose[i]),
                   "true": (true, tpose[i])}
        for name, (depth, T) in sources.items():
            if T is None:
                continue
            c = height_cues(depth, K, T, (h, w))
            g = (lab == GRASS) & c.valid
            if g.any():
                stats[f"grass_above_{name}_m"] = float(np.median(c.above[g]))
                stats[f"grass_rough_{name}_m"] = float(np.median(c.rough[g]))
        for key, v in stats.items():
            rows.setdefault(key, []).append(v)
    return {key: float(np.median(v)) for key, v in rows.items()}


def main(argv: list[str]) -> int:
    if len(argv) < 2 or len(argv) % 2:
        print(__doc__)
        return 2
    for bundle_dir, out_dir in zip(argv[::2], argv[1::2], strict=True):
        print(bundle_dir, out_dir)
        for key, v in frame_stats(bundle_dir, out_dir).items():
            print(f"  {key:>22}: {v:.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
