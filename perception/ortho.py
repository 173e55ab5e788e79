"""Ortho mosaic and semantic-map images on the BEV grid, for reports and reviews.

Each known cell centre ``(x, y, h)`` is projected into every frame; the frame where it lands
nearest the image centre gives its colour (bilinear), so seams fall between frames, not inside
them.  No occlusion test: from a nadir camera the nearest-to-centre view is the least occluded.

Memory: O(known cells) for the colours and distances plus one frame at a time; pixels are
sampled in tiles of at most :data:`REMAP_TILE` points, so any map size works (``cv2.remap``
refuses maps with a side of 32768 or more).
"""

from __future__ import annotations

import cv2
import numpy as np

from perception.geometry import pose_inverse
from perception.types import TERRAIN_CLASSES

__all__ = ["ortho_mosaic", "CLASS_COLOURS", "semantic_map_rgb", "legend", "sample_bilinear", "REMAP_TILE"]

#: Points per ``cv2.remap`` call, laid out as (REMAP_TILE // _TILE_COLS, _TILE_COLS): both sides
#: stay far below OpenCV's limit of 32767 and the temporaries stay small.
_TILE_COLS = 1024
REMAP_TILE = 256 * _TILE_COLS

#: RGB colour per terrain class id, for maps and legends.
CLASS_COLOURS: dict[int, tuple[int, int, int]] = {
    0: (60, 60, 60), 1: (170, 170, 170), 2: (160, 110, 60), 3: (90, 180, 70), 4: (200, 190, 150),
    5: (120, 100, 90), 6: (40, 90, 200), 7: (20, 110, 30), 8: (200, 60, 60), 9: (240, 160, 0), 10: (255, 0, 255),
}


def sample_bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``img`` (H, W[, C]) sampled at pixel coordinates ``u`` (x), ``v`` (y), each (n,): (n[, C]) float32.

    Bilinear, points outside the image read 0; any n (tiled, see :data:`REMAP_TILE`).
    """
    n = len(u)
    out = np.zeros((n, *img.shape[2:]), np.float32)
    for a in range(0, n, REMAP_TILE):
        b = min(n, a + REMAP_TILE)
        rows = -(-(b - a) // _TILE_COLS)
        mx = np.zeros(rows * _TILE_COLS, np.float32)
        my = np.zeros(rows * _TILE_COLS, np.float32)
        mx[: b - a], my[: b - a] = u[a:b], v[a:b]
        tile = cv2.remap(img, mx.reshape(rows, _TILE_COLS), my.reshape(rows, _TILE_COLS), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        out[a:b] = tile.reshape(rows * _TILE_COLS, *img.shape[2:])[: b - a]
    return out


def ortho_mosaic(
    height: np.ndarray, known: np.ndarray, x0: float, y0: float, res: float,
    images: list[np.ndarray], K: np.ndarray, T_wc: np.ndarray,
) -> np.ndarray:
    """RGB (rows, cols, 3) uint8 on the grid (rows along +y); unknown or unseen cells black.

    ``images`` RGB (H, W, 3) per frame; ``K`` (N, 3, 3); ``T_wc`` (N, 4, 4) metric, world ENU.
    """
    rows, cols = height.shape
    jj, ii = np.meshgrid(np.arange(cols), np.arange(rows))
    sel = known & np.isfinite(height)
    pw = np.column_stack([x0 + (jj[sel] + 0.5) * res, y0 + (ii[sel] + 0.5) * res, height[sel]])
    best_d = np.full(len(pw), np.inf)
    colour = np.zeros((len(pw), 3), np.float32)
    T_cw = pose_inverse(np.asarray(T_wc))
    for img, Ki, Tcw in zip(images, K, T_cw, strict=True):
        h, w = img.shape[:2]
        pc = pw @ Tcw[:3, :3].T + Tcw[:3, 3]
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = Ki[0, 0] * pc[:, 0] / z + Ki[0, 2]
            v = Ki[1, 1] * pc[:, 1] / z + Ki[1, 2]
        inside = (z > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
        d = np.hypot(u - (w - 1) / 2, v - (h - 1) / 2)
        better = inside & (d < best_d)
        if not np.any(better):
            continue
        colour[better] = sample_bilinear(img, u[better], v[better]).reshape(-1, 3)
        best_d[better] = d[better]
    out = np.zeros((rows, cols, 3), np.uint8)
    out[sel] = np.clip(colour, 0, 255).astype(np.uint8)
    return out


def semantic_map_rgb(class_id: np.ndarray, known: np.ndarray) -> np.ndarray:
    """RGB (rows, cols, 3) of a class layer; unknown cells black."""
    lut = np.zeros((256, 3), np.uint8)
    for c, rgb in CLASS_COLOURS.items():
        lut[c] = rgb
    out = lut[np.asarray(class_id, np.uint8)]
    out[~known] = 0
    return out


def legend(classes: list[int] | None = None, row_px: int = 22) -> np.ndarray:
    """RGB legend image listing each class colour and name."""
    classes = sorted(TERRAIN_CLASSES) if classes is None else classes
    img = np.full((row_px * len(classes) + 8, 170, 3), 255, np.uint8)
    for k, c in enumerate(classes):
        y = 4 + k * row_px
        cv2.rectangle(img, (6, y + 3), (24, y + row_px - 3), CLASS_COLOURS[c], -1)
        cv2.putText(img, f"{c} {TERRAIN_CLASSES[c]}", (32, y + row_px - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (0, 0, 0), 1, cv2.LINE_AA)
    return img
