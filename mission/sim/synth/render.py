"""Pinhole rendering of a :class:`SynthScene` by ray marching its height field.

Every pixel's ray is marched (vectorised over the whole image) from the top of the terrain's
height range down to its bottom in a fixed number of steps, the first step that ends below the
surface is refined by bisection, and the hit point is shaded from the scene's lit texture
(bilinear, from a mip level matched to the ground sample distance) and labelled from its class
grid (nearest cell).  The first crossing along the ray is the visible surface, so occlusion is
exact up to the step size (a z-buffer in ray order).

Conventions: OpenCV camera (x right, y down, z forward), ``T_wc`` (4, 4) camera-to-world in
world ENU metres, depth in metres along the optical axis, 0 (and label 0) where a ray leaves the
terrain without hitting it.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import cv2
import numpy as np

from mission.sim.synth.scene import SynthScene
from perception.errors import InputError
from perception.types import CameraModel

__all__ = ["Renderer", "RenderOptions", "render_view"]


@dataclass(frozen=True)
class RenderOptions:
    """Ray-marching and sensor settings.

    ``z_step_m`` is the vertical march step (rays are at most ~50° off vertical, so the horizontal
    step is about the same); ``bisect`` refinement iterations give a precision of
    ``z_step_m / 2**bisect``.  ``noise_std`` (grey levels) and ``vignetting`` (relative darkening
    at the image corner) imitate a real sensor; ``seed`` makes the noise deterministic.
    """

    z_step_m: float = 0.08
    bisect: int = 8
    noise_std: float = 0.0
    vignetting: float = 0.0
    seed: int = 0


class Renderer:
    """Holds a scene's float32 height grid and texture pyramid so that frames render quickly."""

    def __init__(self, scene: SynthScene) -> None:
        self.scene = scene
        self.height = np.ascontiguousarray(scene.height, dtype=np.float32)
        self.labels = np.ascontiguousarray(scene.class_id)
        self.h_min = float(self.height.min())
        self.h_max = float(self.height.max())
        pyr = [np.ascontiguousarray(scene.radiance)]
        while min(pyr[-1].shape[:2]) > 64 and len(pyr) < 6:
            pyr.append(cv2.pyrDown(pyr[-1]))
        self.pyramid = pyr

    def _height_range(self, C: np.ndarray, d: np.ndarray, down: np.ndarray) -> tuple[float, float]:
        """Bottom and top (m) of the terrain inside the view frustum, to march only that slab.

        Every ray between heights ``z_lo`` and ``z_hi`` lies in the box spanned by the image-corner
        rays at those two heights, so the terrain's range over that box bounds the march.
        """
        lo, hi = self.h_min - 0.05, self.h_max + 0.05
        corners = d[[0, 0, -1, -1], [0, -1, 0, -1]]
        if not down.all() or C[2] <= hi:
            return lo, hi
        sc = self.scene
        lam = (C[2] - np.array([hi, lo]))[:, None] / -corners[None, :, 2]  # (2 heights, 4 corners)
        x = C[0] + lam * corners[None, :, 0]
        y = C[1] + lam * corners[None, :, 1]
        rows, cols = self.height.shape
        j0 = int(np.clip(np.floor((x.min() - sc.x0) / sc.res) - 2, 0, cols))
        j1 = int(np.clip(np.ceil((x.max() - sc.x0) / sc.res) + 2, 0, cols))
        i0 = int(np.clip(np.floor((y.min() - sc.y0) / sc.res) - 2, 0, rows))
        i1 = int(np.clip(np.ceil((y.max() - sc.y0) / sc.res) + 2, 0, rows))
        if j0 >= j1 or i0 >= i1:
            return lo, hi
        window = self.height[i0:i1, j0:j1]
        return float(window.min()) - 0.05, float(window.max()) + 0.05

    def render(
        self, T_wc: np.ndarray, camera: CameraModel, options: RenderOptions | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """RGB (H, W, 3) uint8, depth (H, W) float32 metres along the optical axis, labels (H, W) uint8."""
        opt = options or RenderOptions()
        T = np.asarray(T_wc, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise InputError(f"render: T_wc must be a finite 4x4 matrix, got shape {T.shape}")
        sc = self.scene
        W, H = camera.width, camera.height
        R, C = T[:3, :3], T[:3, 3]
        uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        d_cam = np.stack([(uu - camera.cx) / camera.fx, (vv - camera.cy) / camera.fy, np.ones_like(uu)], -1)
        d = d_cam @ R.T  # world direction per unit depth (H, W, 3)
        dz = d[..., 2]
        down = dz < -1e-6
        dz_safe = np.where(down, dz, -1.0)
        bottom, top = self._height_range(C, d, down)
        lam0 = np.where(down, np.maximum((C[2] - top) / -dz_safe, 0.0), 0.0)
        lam1 = np.where(down, (C[2] - bottom) / -dz_safe, 0.0)
        n_steps = max(int(np.ceil((top - bottom) / opt.z_step_m)), 2)
        dlam = (lam1 - lam0) / n_steps

        # pixel coordinates on the height grid: col = (x - x0)/res - 0.5
        inv = 1.0 / sc.res
        col0 = ((C[0] + lam0 * d[..., 0] - sc.x0) * inv - 0.5).astype(np.float32)
        row0 = ((C[1] + lam0 * d[..., 1] - sc.y0) * inv - 0.5).astype(np.float32)
        z0 = (C[2] + lam0 * dz).astype(np.float32)
        dcol = (dlam * d[..., 0] * inv).astype(np.float32)
        drow = (dlam * d[..., 1] * inv).astype(np.float32)
        dzs = (dlam * dz).astype(np.float32)

        col, row, z = col0.copy(), row0.copy(), z0.copy()
        first = np.full((H, W), n_steps + 1, np.int16)
        far_below = np.float32(-1e6)
        for k in range(1, n_steps + 1):
            col += dcol
            row += drow
            z += dzs
            h = cv2.remap(
                self.height, col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=float(far_below)
            )
            hit = (h >= z) & (first > n_steps)
            first[hit] = k
        found = (first <= n_steps) & down
        # bisection between step k-1 (above) and k (below)
        kf = np.where(found, first, 1).astype(np.float32)
        lo = kf - 1.0
        hi = kf.copy()
        for _ in range(opt.bisect):
            mid = 0.5 * (lo + hi)
            h = cv2.remap(
                self.height,
                col0 + mid * dcol,
                row0 + mid * drow,
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=float(far_below),
            )
            below = h >= z0 + mid * dzs
            hi = np.where(below, mid, hi)
            lo = np.where(below, lo, mid)
        t_hit = hi
        col_h = col0 + t_hit * dcol
        row_h = row0 + t_hit * drow
        depth = np.where(found, lam0 + t_hit.astype(np.float64) * dlam, 0.0).astype(np.float32)

        labels = cv2.remap(
            self.labels,
            np.floor(col_h + 0.5),
            np.floor(row_h + 0.5),
            cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
        labels[~found] = 0
        gsd = float(np.median(depth[found])) / camera.fx if found.any() else sc.res
        level = int(np.clip(np.floor(np.log2(max(gsd / sc.res, 1e-6)) + 0.5), 0, len(self.pyramid) - 1))
        s = np.float32(2.0**-level)
        tex = self.pyramid[level]
        rgb = cv2.remap(
            tex, (col_h + 0.5) * s - 0.5, (row_h + 0.5) * s - 0.5, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        rgb[~found] = 0
        if opt.vignetting > 0 or opt.noise_std > 0:
            img = rgb.astype(np.float32)
            if opt.vignetting > 0:
                r2 = ((uu - camera.cx) ** 2 + (vv - camera.cy) ** 2) / (camera.cx**2 + camera.cy**2)
                img *= (1.0 - opt.vignetting * r2).astype(np.float32)[..., None]
            if opt.noise_std > 0:
                rng = np.random.default_rng(opt.seed)
                # asarray, not .astype: img.shape is untyped (cv2 MatLike), so the stub picks the scalar overload
                img += np.asarray(rng.normal(0.0, opt.noise_std, img.shape), dtype=np.float32)
            rgb = np.clip(img + 0.5, 0, 255).astype(np.uint8)
            rgb[~found] = 0
        return rgb, depth, labels


_CACHE: weakref.WeakKeyDictionary[SynthScene, Renderer] = weakref.WeakKeyDictionary()


def render_view(
    scene: SynthScene, T_wc: np.ndarray, camera: CameraModel, options: RenderOptions | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render ``scene`` from camera-to-world pose ``T_wc`` (4, 4): (rgb uint8, depth float32 m, labels uint8).

    Renderer state is cached per scene, so rendering many frames of one scene is cheap.
    """
    r = _CACHE.get(scene)
    if r is None:
        r = _CACHE[scene] = Renderer(scene)
    return r.render(T_wc, camera, options)
