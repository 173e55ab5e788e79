"""Image evidence of openings in each registered frame: dark compact blobs and grates, sized in metres.

Seen from above, a hidden-space entrance is darker than the ground around it (a void gets little
light) or barred (a grate: dark and bright bars at one period).  Every threshold is in metres on
the ground and becomes pixels through the frame's own ground sample distance (depth / focal), so a
culvert mouth at 60 m (a few pixels) is judged by the same rule as at 20 m.  The frame's metric
depth places each pixel in the world, so evidence from several frames meets at one point:
:mod:`~perception.segmentation.openings` asks each frame that sees a candidate whether it looks
dark or barred there, and an opening seen in one frame only stays weak evidence.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from perception.cloud import unproject_depth
from perception.errors import InputError
from perception.types import Frame, Reconstruction

__all__ = ["ViewParams", "OpeningView", "Blob", "views_from", "view_size", "view_image", "view_blobs", "probe"]


@dataclass(frozen=True)
class ViewParams:
    """Metres on the ground unless named.  ``dark_contrast``: a pixel is dark this far below its
    local background brightness (a Gaussian of ``background_m``); ``close_m`` joins a grate's bars
    and a drain's tiles into one blob; a blob is an entrance candidate when its side lies in
    [``min_size_m``, ``max_size_m``] and it fills ``min_fill`` of its bounding box (a shadow is long)."""

    max_px: int = 320 * 240
    min_conf: float = 0.5
    background_m: float = 3.0
    dark_contrast: float = 0.35
    close_m: float = 0.3
    min_size_m: float = 0.5
    max_size_m: float = 4.0
    min_fill: float = 0.3
    ring_m: float = 1.0
    core_m: float = 0.6

    def __post_init__(self) -> None:
        if not (0 < self.min_size_m < self.max_size_m) or not 0 < self.dark_contrast < 1 or self.max_px < 64:
            raise InputError(f"opening view params: invalid {self}")


@dataclass(frozen=True)
class OpeningView:
    """One registered frame: ``image`` (h, w, 3) uint8 RGB at its depth map's resolution (or below);
    ``xyz`` (h, w, 3) float32 world ENU metres of each pixel, NaN without confident depth; ``K``
    (3, 3) in pixels of ``image``; ``T_wc`` (4, 4) camera-to-world; ``gsd_m`` metres per pixel;
    ``lum`` (h, w) float32 luminance in [0, 1] and ``background`` (h, w) its local mean (a
    Gaussian of ``ViewParams.background_m``), against which darkness is measured."""

    index: int
    image: np.ndarray
    xyz: np.ndarray
    K: np.ndarray
    T_wc: np.ndarray
    gsd_m: float
    lum: np.ndarray
    background: np.ndarray


@dataclass(frozen=True)
class Blob:
    """A dark compact blob in frame ``index``: world centre ``xyz`` (3,), ``radius_m``, mean contrast."""

    index: int
    xyz: np.ndarray
    radius_m: float
    contrast: float


def view_size(depth_shape: tuple[int, ...], params: ViewParams | None = None) -> tuple[int, int]:
    """(width, height) of the view of a frame whose depth map is ``depth_shape`` (h, w): at most ``max_px``."""
    p = params or ViewParams()
    h, w = depth_shape[:2]
    s = min(1.0, (p.max_px / float(h * w)) ** 0.5)
    return (max(8, round(w * s)), max(8, round(h * s))) if s < 1.0 else (w, h)


def view_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``image`` (H, W, 3) at a view's ``size`` (width, height), area-resampled; as it is when already that size,
    so a caller may pass frames it reduced with this function while decoding them for another stage."""
    if image.shape[1::-1] == tuple(size):
        return image
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def views_from(recon: Reconstruction, frames: Sequence[Frame], params: ViewParams | None = None) -> list[OpeningView]:
    """One :class:`OpeningView` per registered, metric frame of ``recon`` found in ``frames``
    (matched by index), at most ``max_px`` pixels each.  ``frames`` may hold images already reduced
    to :func:`view_size` by :func:`view_image` (the pipeline does it while segmentation decodes them)."""
    p = params or ViewParams()
    want = {int(i): k for k, i in enumerate(recon.frame_indices) if recon.registered[k]}
    out = []
    for f in frames:
        k = want.get(int(f.index))
        if k is None:
            continue
        depth, conf, K = recon.depth[k], recon.depth_conf[k], recon.K[k].astype(np.float64)
        h, w = depth.shape
        w2, h2 = view_size(depth.shape, p)
        if (w2, h2) != (w, h):
            depth = cv2.resize(depth, (w2, h2), interpolation=cv2.INTER_NEAREST)
            conf = cv2.resize(conf, (w2, h2), interpolation=cv2.INTER_NEAREST)
            K = np.diag([w2 / w, h2 / h, 1.0]) @ K
            h, w = h2, w2
        image = view_image(f.image, (w, h))
        ok = (depth > 0) & (conf >= p.min_conf) & np.isfinite(depth)
        if ok.sum() < 16:
            continue
        d = np.where(ok, depth, np.nan).astype(np.float64)
        T = recon.T_wc[k].astype(np.float64)
        pts, flat = unproject_depth(d, K, T)
        xyz = np.full((h * w, 3), np.nan, np.float32)
        xyz[flat] = pts
        xyz = xyz.reshape(h, w, 3)
        gsd = float(np.nanmedian(d) / K[0, 0])
        lum = image.astype(np.float32).mean(axis=2) / 255.0
        bg = cv2.GaussianBlur(lum, (0, 0), max(1.0, p.background_m / gsd))
        out.append(OpeningView(int(f.index), image, xyz, K, T, gsd, lum, bg))
    return out


def view_blobs(view: OpeningView, params: ViewParams | None = None) -> list[Blob]:
    """Dark compact blobs of ``view`` sized like an entrance (``min_size_m``..``max_size_m``)."""
    p = params or ViewParams()
    contrast = 1.0 - view.lum / np.maximum(view.background, 0.02)
    dark = (contrast >= p.dark_contrast).astype(np.uint8)
    r = int(round(p.close_m / view.gsd_m / 2))
    if r >= 1:
        dark = cv2.morphologyEx(dark, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(dark, connectivity=8)
    out = []
    lo, hi = p.min_size_m / view.gsd_m, p.max_size_m / view.gsd_m
    for k in range(1, n):
        x, y, w, h, area = (int(v) for v in stats[k])
        side = area ** 0.5
        if not (lo * 0.7 <= side and max(w, h) <= hi) or area < p.min_fill * w * h:
            continue
        m = lab[y:y + h, x:x + w] == k
        pts = view.xyz[y:y + h, x:x + w][m]
        pts = pts[np.isfinite(pts).all(axis=1)]
        if len(pts) < max(3, 0.3 * area):
            continue
        out.append(Blob(view.index, np.median(pts, axis=0).astype(np.float64), 0.5 * side * view.gsd_m,
                        float(contrast[y:y + h, x:x + w][m].mean())))
    return out


def _grate_score(patch: np.ndarray) -> float:
    """Share of the non-DC spectral power of ``patch`` (h, w) in its strongest frequency pair, above
    what a random texture of that size puts there: ~0 for texture, towards 1 for parallel bars."""
    h, w = patch.shape
    if min(h, w) < 8:
        return 0.0
    win = np.outer(np.hanning(h), np.hanning(w))
    spec = np.abs(np.fft.fft2((patch - patch.mean()) * win)) ** 2
    fy, fx = np.meshgrid(np.fft.fftfreq(h), np.fft.fftfreq(w), indexing="ij")
    f = np.hypot(fy, fx)
    band = (f >= 3.0 / min(h, w)) & (f <= 0.45)  # at least 3 bars across the patch, below Nyquist
    total = spec[band].sum()
    if total <= 0:
        return 0.0
    peak = 2.0 * spec[band].max() / total  # a real pattern's peak and its mirror
    chance = 8.0 / band.sum()
    return float(np.clip((peak - chance) / (1.0 - chance), 0.0, 1.0))


def probe(view: OpeningView, xyz: np.ndarray, radius_m: float, params: ViewParams | None = None
          ) -> tuple[float, float] | None:
    """Contrast (the footprint's 30th brightness percentile below its local background, 1 = black) and
    grate score of a disk of ``radius_m`` (at most ``core_m``: a large mouth is judged on its core)
    at world ``xyz`` (3,) in ``view``; None when the frame does not see the disk whole (its ring,
    beyond ``ring_m``, may be cut by the frame's edge)."""
    p = params or ViewParams()
    R, t = view.T_wc[:3, :3], view.T_wc[:3, 3]
    cam = R.T @ (np.asarray(xyz, np.float64) - t)
    if cam[2] <= 0:
        return None
    u, v = view.K[0, 0] * cam[0] / cam[2] + view.K[0, 2], view.K[1, 1] * cam[1] / cam[2] + view.K[1, 2]
    r_px = max(1.0, min(radius_m, p.core_m) * view.K[0, 0] / cam[2])
    out_px = r_px + max(2.0, p.ring_m * view.K[0, 0] / cam[2])
    h, w = view.image.shape[:2]
    if not (r_px <= u < w - r_px and r_px <= v < h - r_px):
        return None
    x0, x1 = max(0, int(u - out_px)), min(w, int(u + out_px) + 1)
    y0, y1 = max(0, int(v - out_px)), min(h, int(v + out_px) + 1)
    lum = view.lum[y0:y1, x0:x1]
    yy, xx = np.mgrid[y0:y1, x0:x1]
    d = np.hypot(xx - u, yy - v)
    core_m = d <= r_px
    inner = lum[core_m]
    if len(inner) == 0 or np.count_nonzero((d > r_px + 1) & (d <= out_px)) < 4:
        return None
    bg = float(np.median(view.background[y0:y1, x0:x1][core_m]))
    contrast = 1.0 - float(np.percentile(inner, 30)) / max(bg, 0.02)
    s = int(np.ceil(r_px))
    core = view.lum[max(0, int(v) - s):int(v) + s + 1, max(0, int(u) - s):int(u) + s + 1]
    return contrast, _grate_score(core)
