"""perception.backends.classical.dense: the plane sweep's warps and a known plane's depth."""

from __future__ import annotations

import cv2
import numpy as np

from perception.backends.classical.dense import SweepParams, _remap_plane, plane_sweep


def _texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = rng.random((h // 4, w // 4)).astype(np.float32) * 255
    return cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC).clip(0, 255).astype(np.uint8)


def test_warp_perspective_matches_the_explicit_remap() -> None:
    """The fast path (cv2.warpPerspective with the inverse map) samples where the remap by H does."""
    h, w = 60, 80
    img = _texture(h, w).astype(np.float32)
    H = np.array([[1.02, 0.01, 3.5], [-0.01, 0.99, -2.0], [1e-4, -5e-5, 1.0]])
    ref_b, ref_inside = _remap_plane(img, np.ones((h, w), np.uint8), H, h, w)
    b = cv2.warpPerspective(img, H, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                            borderMode=cv2.BORDER_REPLICATE)
    inside = cv2.warpPerspective(np.ones((h, w), np.uint8), H, (w, h),
                                 flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT)
    core = ref_inside.astype(bool)
    assert np.mean(inside.astype(bool) == core) > 0.99  # boundary pixels may round differently
    assert np.max(np.abs(b - ref_b)[core]) < 0.5  # grey levels (OpenCV's fixed-point interpolation)


def test_remap_plane_marks_points_behind_the_camera_outside() -> None:
    h, w = 20, 30
    H = np.eye(3)
    H[2] = [0.0, 0.0, -1.0]  # w < 0 everywhere: the plane is behind the neighbour
    _, inside = _remap_plane(np.ones((h, w), np.float32), np.ones((h, w), np.uint8), H, h, w)
    assert not inside.any()


def test_plane_sweep_recovers_a_fronto_parallel_plane() -> None:
    """A textured plane at depth 10 seen by two neighbours translated sideways: depth within 1 %."""
    h, w, f, depth = 96, 128, 100.0, 10.0
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    big = _texture(3 * h, 3 * w, seed=1)
    ref = big[h:2 * h, w:2 * w]
    neigh, R_nr, t_nr = [], [], []
    for dx in (-0.8, 0.8):  # neighbour centre at x = dx: X_n = X_r - (dx, 0, 0), image shift -f dx / depth
        shift = int(round(f * dx / depth))
        neigh.append(big[h:2 * h, w + shift:2 * w + shift])
        R_nr.append(np.eye(3))
        t_nr.append(np.array([-shift * depth / f, 0.0, 0.0]))
    res = plane_sweep(ref, neigh, K, R_nr, t_nr, 6.0, 16.0, SweepParams(n_planes=32))
    good = res.textured & (res.support == 2)
    assert good.mean() > 0.5
    assert np.median(np.abs(res.depth[good] - depth) / depth) < 0.01
