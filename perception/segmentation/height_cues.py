"""Per-pixel height cues from metric depth and pose, for the terrain classifier.

Colour alone confuses vegetation, structures and vehicles with the ground they stand on; their
height above the *local* ground does not.  For one frame the depth (H_d, W_d) metres along the
optical axis is back-projected with ``K`` and ``T_wc`` (camera-to-world, world ENU, z up) to a
world-height map ``z`` and resampled to the processed image size (h, w).  On a coarse grid
(``coarse_px`` processed pixels per cell):

* ``above`` = z − open(z): the white top-hat with a ``ground_window_m`` square — what stands up
  from a ground that varies slowly over that distance (≥ 0, metres);
* ``below`` = close(z) − z: the black top-hat with a ``pit_window_m`` square — pits and sunken
  water (≥ 0, metres);
* ``rough``: the std of z in a 5×5 processed-pixel window (metres), canopy versus flat roofs.

Pixels without depth are marked invalid and excluded from the region statistics.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from perception.errors import InputError
from perception.types import Reconstruction

__all__ = ["HeightCues", "HeightCueParams", "height_cues", "recon_height_cues"]


@dataclass(frozen=True)
class HeightCueParams:
    """Window sizes (metres on the ground) and the coarse grid step (processed pixels)."""

    ground_window_m: float = 12.0
    pit_window_m: float = 3.0
    coarse_px: int = 4

    def __post_init__(self) -> None:
        if self.ground_window_m <= 0 or self.pit_window_m <= 0 or self.coarse_px < 1:
            raise InputError(f"height cues: windows must be > 0 m and coarse_px >= 1, got {self}")


@dataclass(frozen=True)
class HeightCues:
    """Height cues of one processed frame: ``above``, ``below``, ``rough`` (h, w) float32 metres,
    ``valid`` (h, w) bool (depth available)."""

    above: np.ndarray
    below: np.ndarray
    rough: np.ndarray
    valid: np.ndarray


def _world_z(depth: np.ndarray, K: np.ndarray, T_wc: np.ndarray) -> np.ndarray:
    """World z (H_d, W_d) float32 of every depth pixel (NaN where depth <= 0 or not finite)."""
    Hd, Wd = depth.shape
    Kinv = np.linalg.inv(K)
    r = T_wc[2, :3] @ Kinv  # z row of R K^-1: z = d * (r0 u + r1 v + r2) + t_z
    u = np.arange(Wd, dtype=np.float64)
    v = np.arange(Hd, dtype=np.float64)
    ray = (r[0] * u[None, :] + r[1] * v[:, None] + r[2]).astype(np.float32)
    z = depth * ray + np.float32(T_wc[2, 3])
    return np.where(np.isfinite(depth) & (depth > 0), z, np.nan).astype(np.float32)


def _square(n: int) -> np.ndarray:
    return np.ones((n, n), np.uint8)


def height_cues(depth: np.ndarray, K: np.ndarray, T_wc: np.ndarray, size_hw: tuple[int, int],
                params: HeightCueParams | None = None) -> HeightCues:
    """Height cues at processed size ``size_hw`` = (h, w) of one frame.

    ``depth`` (H_d, W_d) metres along the optical axis (0 = none), ``K`` (3, 3) in depth pixels,
    ``T_wc`` (4, 4) camera-to-world in a metric z-up world.
    """
    p = params or HeightCueParams()
    depth = np.asarray(depth, np.float32)
    if depth.ndim != 2 or np.shape(K) != (3, 3) or np.shape(T_wc) != (4, 4):
        raise InputError(f"height cues: depth (H, W), K (3, 3), T_wc (4, 4) expected, got "
                         f"{depth.shape} {np.shape(K)} {np.shape(T_wc)}")
    h, w = size_hw
    z_full = _world_z(depth, np.asarray(K, np.float64), np.asarray(T_wc, np.float64))
    ok_full = np.isfinite(z_full)
    zeros = np.zeros((h, w), np.float32)
    if ok_full.mean() < 0.05:
        return HeightCues(zeros, zeros, zeros, np.zeros((h, w), bool))
    fill = float(np.median(z_full[ok_full]))
    z = cv2.resize(np.where(ok_full, z_full, fill), (w, h), interpolation=cv2.INTER_AREA)
    valid = cv2.resize(ok_full.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
    # metres per processed pixel at the median depth
    m_per_px = float(np.median(depth[ok_full])) / float(K[0, 0]) * depth.shape[1] / w
    c = p.coarse_px
    hc, wc = max(1, h // c), max(1, w // c)
    zc = cv2.resize(z, (wc, hc), interpolation=cv2.INTER_AREA)
    kg = int(np.clip(round(p.ground_window_m / (m_per_px * c)), 3, 2 * max(hc, wc) + 1)) | 1
    kp = int(np.clip(round(p.pit_window_m / (m_per_px * c)), 3, 2 * max(hc, wc) + 1)) | 1
    ground = cv2.morphologyEx(zc, cv2.MORPH_OPEN, _square(kg), borderType=cv2.BORDER_REPLICATE)
    closed = cv2.morphologyEx(zc, cv2.MORPH_CLOSE, _square(kp), borderType=cv2.BORDER_REPLICATE)
    ground = cv2.resize(ground, (w, h), interpolation=cv2.INTER_LINEAR)
    closed = cv2.resize(closed, (w, h), interpolation=cv2.INTER_LINEAR)
    above = np.maximum(z - ground, 0)
    below = np.maximum(closed - z, 0)
    mu = cv2.blur(z, (5, 5))
    rough = np.sqrt(np.maximum(cv2.blur(z * z, (5, 5)) - mu * mu, 0))
    f32 = np.float32
    return HeightCues(np.where(valid, above, 0).astype(f32), np.where(valid, below, 0).astype(f32),
                      np.where(valid, rough, 0).astype(f32), valid)


def recon_height_cues(recon: Reconstruction | None, frame_index: int, size_hw: tuple[int, int],
                      params: HeightCueParams | None = None, min_conf: float = 0.5) -> HeightCues | None:
    """Cues of bundle frame ``frame_index`` from ``recon``; None when the reconstruction is absent,
    not metric, or does not hold that frame as registered.  Depth below ``min_conf`` is ignored."""
    if recon is None or not recon.metric:
        return None
    hit = np.flatnonzero(recon.frame_indices == frame_index)
    if len(hit) == 0 or not recon.registered[hit[0]]:
        return None
    i = int(hit[0])
    depth = np.where(recon.depth_conf[i] >= min_conf, recon.depth[i], 0)
    return height_cues(depth, recon.K[i], recon.T_wc[i], size_hw, params)
