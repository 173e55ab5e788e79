"""Ortho mosaic: bilinear sampling at any size (tiled remap), colours from the nadir frame."""

from __future__ import annotations

import numpy as np

from perception.ortho import REMAP_TILE, ortho_mosaic, sample_bilinear


def _reference_bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    x0, y0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fx, fy = (u - x0)[:, None], (v - y0)[:, None]
    x1, y1 = np.minimum(x0 + 1, img.shape[1] - 1), np.minimum(y0 + 1, img.shape[0] - 1)
    f = img.astype(np.float64)
    return ((1 - fx) * (1 - fy) * f[y0, x0] + fx * (1 - fy) * f[y0, x1] + (1 - fx) * fy * f[y1, x0]
            + fx * fy * f[y1, x1])


def test_sample_bilinear_beyond_one_tile_and_remap_limit() -> None:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)
    n = REMAP_TILE + 40_001  # more than one tile, and more than cv2.remap's 32767 rows of an (n, 1) map
    u = rng.uniform(0, 78.99, n)
    v = rng.uniform(0, 58.99, n)
    got = sample_bilinear(img, u, v)
    assert got.shape == (n, 3)
    assert np.abs(got - _reference_bilinear(img, u, v)).max() < 1.0  # remap's fixed-point weights
    assert sample_bilinear(img, u[:0], v[:0]).shape == (0, 3)


def test_ortho_mosaic_of_a_map_with_more_than_32767_cells() -> None:
    # 250 x 200 cells of 0.1 m under a nadir camera at 30 m; the image is a horizontal ramp.
    rows, cols, res = 200, 250, 0.1
    H, W, f = 480, 640, 500.0
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    T_wc = np.eye(4)
    T_wc[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking down, image x along +x, image y along -y
    T_wc[:3, 3] = [12.5, 10.0, 30.0]
    ramp = np.repeat(np.repeat(np.linspace(0, 255, W)[None, :, None], H, 0), 3, 2).astype(np.uint8)
    height = np.zeros((rows, cols))
    known = np.ones((rows, cols), bool)
    known[:10] = False
    out = ortho_mosaic(height, known, 0.0, 0.0, res, [ramp], K[None], T_wc[None])
    assert out.shape == (rows, cols, 3) and rows * cols > 32767
    assert (out[:10] == 0).all()  # unknown cells stay black
    x = (np.arange(cols) + 0.5) * res
    u = f * (x - 12.5) / 30.0 + (W - 1) / 2
    expected = u * 255 / (W - 1)
    assert np.abs(out[100, :, 0].astype(float) - expected).max() <= 1.5
    assert np.abs(out[150, :, 1].astype(float) - expected).max() <= 1.5
