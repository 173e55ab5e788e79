"""Training-time depth noise that mimics the classical reconstruction, for the height cues.

The classifier learns its height cues from a bundle's true depth, but in a survey they come from
the reconstruction, whose depth is smoother and noisier (``weights/README.md``): on flat grass
``above`` reads 0.13-0.16 m instead of 0.04 and ``rough`` 0.03-0.08 m instead of 0.005-0.02.
:func:`perturb_depth` gives a true depth map those errors, measured on two train-split bundles at
480x360 (culvert seed 150 at 28 m, field seed 152 at 16 m; recon depth 320x240 against truth,
``benchmarks/recon_depth_error.py``):

* the window of the depth matching: the recon is closest to the truth blurred with a Gaussian of
  2-3 px (320 px wide) — residual std 0.21 -> 0.17 m (culvert), 0.12 -> 0.10 m (field);
* per-pixel noise, correlated over ~1.4 px (autocorrelation 0.86 / 0.63 / 0.28-0.35 / 0.06-0.14
  at lags 1 / 2 / 4 / 8 px) with std 0.24-0.36 % of the depth (1.4826 MAD on flat ground) and a heavy
  tail (2-3.5 % of flat pixels beyond 3 of those std, a Gaussian has 0.3 %);
* a low-frequency part of 0.1-0.2 % of the depth (std of the residual blurred at 40 px);
* holes (confidence < 0.5): 2.5-28 % of a frame (medians 5 % and 15 %), 35-60 % of them within
  10 px of the border, the rest small blobs, many at depth edges.

Noise scales with the depth (a survey keeps its overlap, so its baseline grows with altitude) and
lengths with the depth map's width.  Per frame every magnitude is drawn from its range.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from perception.errors import InputError

__all__ = ["DepthNoise", "perturb_depth"]

_REF_WIDTH = 320.0  # depth-map width (pixels) the lengths below were measured at


@dataclass(frozen=True)
class DepthNoise:
    """Ranges (low, high), each drawn per frame; stds are fractions of the frame's median depth,
    lengths pixels of a 320 px wide depth map.  ``clean_share`` of the frames keep true depth."""

    blur_px: tuple[float, float] = (1.5, 3.0)
    pixel_rel: tuple[float, float] = (0.0015, 0.003)
    pixel_corr_px: float = 1.4
    outlier_share: tuple[float, float] = (0.01, 0.04)
    outlier_gain: float = 4.0
    smooth_rel: tuple[float, float] = (0.0005, 0.002)
    smooth_cells: int = 4
    hole_share: tuple[float, float] = (0.04, 0.16)
    hole_border_px: float = 10.0
    clean_share: float = 0.25

    def __post_init__(self) -> None:
        ranges = (self.blur_px, self.pixel_rel, self.outlier_share, self.smooth_rel, self.hole_share)
        if any(len(r) != 2 or not 0 <= r[0] <= r[1] for r in ranges):
            raise InputError(f"depth noise: ranges must be 0 <= low <= high, got {self}")
        if self.hole_share[1] >= 0.9 or self.outlier_share[1] > 0.5 or not 0 <= self.clean_share <= 1:
            raise InputError(f"depth noise: hole share < 0.9, outlier share <= 0.5, clean share in 0..1, got {self}")
        if self.pixel_corr_px < 0 or self.outlier_gain < 0 or self.smooth_cells < 1 or self.hole_border_px < 0:
            raise InputError(f"depth noise: lengths and gains must be >= 0, smooth_cells >= 1, got {self}")


def _unit_field(rng: np.random.Generator, shape: tuple[int, int], sigma_px: float) -> np.ndarray:
    """White noise blurred with ``sigma_px`` and rescaled to zero mean, unit std."""
    f: np.ndarray = rng.standard_normal(shape).astype(np.float32)
    if sigma_px > 0.3:
        f = cv2.GaussianBlur(f, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
    return ((f - f.mean()) / max(float(f.std()), 1e-6)).astype(np.float32)


def perturb_depth(depth: np.ndarray, rng: np.random.Generator, noise: DepthNoise | None = None) -> np.ndarray:
    """A copy of ``depth`` (H, W) metres (0 = none) with reconstruction-like errors and holes (0).

    Deterministic for a given ``rng`` state; ``clean_share`` is not applied here (the caller
    decides which frames are perturbed)."""
    n = noise or DepthNoise()
    d = np.asarray(depth, np.float32)
    if d.ndim != 2:
        raise InputError(f"depth noise: (H, W) depth expected, got {d.shape}")
    ok = np.isfinite(d) & (d > 0)
    if ok.mean() < 0.05:
        return d.copy()
    h, w = d.shape
    px = w / _REF_WIDTH
    med = float(np.median(d[ok]))

    def draw(r: tuple[float, float]) -> float:
        return float(rng.uniform(r[0], r[1]))

    blur, rel, out_share, smooth, holes = (draw(r) for r in (n.blur_px, n.pixel_rel, n.outlier_share,
                                                              n.smooth_rel, n.hole_share))
    fill = np.where(ok, d, med).astype(np.float32)
    z = cv2.GaussianBlur(fill, (0, 0), blur * px, borderType=cv2.BORDER_REFLECT) if blur * px > 0.3 else fill
    pix = _unit_field(rng, (h, w), n.pixel_corr_px * px)
    gate = _unit_field(rng, (h, w), n.pixel_corr_px * px)
    tail = gate > np.quantile(gate, 1.0 - out_share)
    pix = pix * np.where(tail, n.outlier_gain, 1.0).astype(np.float32)
    c = n.smooth_cells
    low = cv2.resize(rng.standard_normal((c, c + 1)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    low = (low - low.mean()) / max(float(low.std()), 1e-6)
    z = z + med * (rel * pix + smooth * low)
    # holes: the most "hole-like" pixels — near the border, at depth edges, in random blobs
    yy, xx = np.mgrid[0:h, 0:w]
    edge_dist = np.minimum(np.minimum(yy, h - 1 - yy), np.minimum(xx, w - 1 - xx)).astype(np.float32)
    border = edge_dist < n.hole_border_px * px
    gy, gx = np.gradient(fill)
    step = np.hypot(gx, gy) > 0.01 * med / px  # >1 % of the depth per 320-px pixel
    score = _unit_field(rng, (h, w), 2.0 * px) + 1.5 * border + 1.0 * step
    hole = score > np.quantile(score, 1.0 - holes)
    return np.where(ok & ~hole, np.maximum(z, 1e-3), 0.0).astype(np.float32)
