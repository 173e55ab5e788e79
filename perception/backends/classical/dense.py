"""Plane-sweep stereo: per-frame depth from neighbouring registered views (Collins 1996).

For a reference camera r and fronto-parallel planes ``Z_r = d`` (sampled uniformly in inverse
depth over the range the sparse points give), each neighbour n is warped into r by the plane
homography ``H = K (R_nr + t_nr e_z^T / d) K^-1`` (one ``cv2.warpPerspective`` per plane and
neighbour, an explicit remap where the plane is behind the neighbour) and compared with the
reference by ZNCC over a square window (box filters).  From above the ground is nearly
fronto-parallel, so these planes fit the surface well.  The cost of each plane is the mean
ZNCC over the neighbours that see the pixel; depth is the arg-max refined by a parabola in
inverse depth.  Outputs per frame, at working resolution: depth (z along the optical axis, the
reconstruction's units), the best score and the peak margin to the best score outside the
peak's neighbourhood, which :mod:`confidence` turns into [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["SweepParams", "SweepResult", "plane_sweep", "choose_neighbours"]


@dataclass(frozen=True)
class SweepParams:
    """Sweep settings: plane count, ZNCC window (px, odd), neighbours used, texture floor."""

    #: 24 planes with the parabolic sub-plane refinement keep depth AbsRel at ~0.002 on the synth
    #: culvert and the same on a photo-textured held-out scene as 32 (0.0078, coverage 0.81) for
    #: 3/4 of the cost (issue 20); benchmarks/bench_reconstruction.py runs 64 as its baseline
    n_planes: int = 24
    window: int = 7
    n_neighbours: int = 4
    min_std: float = 2.0  # grey levels: below this the reference patch has no texture
    margin_planes: int = 3


@dataclass(frozen=True)
class SweepResult:
    """Per-pixel ``depth`` (h, w) float32, ``score`` (best ZNCC, −1..1), ``margin`` (≥ 0),
    ``textured`` bool, ``support`` (neighbours that saw the pixel at the best plane)."""

    depth: np.ndarray
    score: np.ndarray
    margin: np.ndarray
    textured: np.ndarray
    support: np.ndarray


def choose_neighbours(r: int, centres: np.ndarray, view_dirs: np.ndarray, registered: np.ndarray,
                      covis: np.ndarray, scene_depth: float, k: int) -> list[int]:
    """Up to k registered neighbours of r with shared points and a useful baseline.

    ``covis`` (N, N) counts shared sparse points; baseline / depth between ~0.05 and 0.6 scores
    best (enough parallax, still overlapping).
    """
    cand = np.flatnonzero(registered & (covis[r] > 20))
    cand = cand[cand != r]
    if len(cand) == 0:
        return []
    base = np.linalg.norm(centres[cand] - centres[r], axis=1) / max(scene_depth, 1e-9)
    parallax = np.clip(base / 0.1, 0, 1) * np.clip((0.8 - base) / 0.4, 0, 1)
    same_dir = np.clip(view_dirs[cand] @ view_dirs[r], 0, 1)
    score = parallax * same_dir * np.sqrt(covis[r, cand] / covis[r, cand].max())
    order = np.argsort(-score)
    top = order[:k]
    return [int(c) for c in cand[top][score[top] > 0]]


def _box(img: np.ndarray, w: int) -> np.ndarray:
    return cv2.boxFilter(img, cv2.CV_32F, (w, w), normalize=True, borderType=cv2.BORDER_REFLECT)


def _remap_plane(img: np.ndarray, ones: np.ndarray, H: np.ndarray, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """``img`` sampled at ``H x`` for every pixel x of an (h, w) image, and where that sample is in front and inside."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    x = H @ np.stack([u.ravel(), v.ravel(), np.ones(h * w)])
    front = (x[2] > 1e-6).reshape(h, w)
    rz = 1.0 / np.maximum(x[2], 1e-6)
    mx = np.clip(x[0] * rz, -16.0, w + 16.0).reshape(h, w).astype(np.float32)
    my = np.clip(x[1] * rz, -16.0, h + 16.0).reshape(h, w).astype(np.float32)
    b = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    inside = cv2.remap(ones, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return b, inside * front


def plane_sweep(ref: np.ndarray, neigh: list[np.ndarray], K: np.ndarray, R_nr: list[np.ndarray],
                t_nr: list[np.ndarray], d_min: float, d_max: float, params: SweepParams) -> SweepResult:
    """Sweep ``ref`` (h, w) uint8 against neighbour images with poses ``X_n = R_nr X_r + t_nr``.

    For fronto-parallel planes the homography is affine in the inverse depth q:
    ``x_n ~ K R K^-1 x_r + q K t`` (because ``e_z^T K^-1 x_r = 1``); OpenCV's warpPerspective samples
    the neighbour there (1.3x less CPU than computing the map in numpy and remapping, same depth).
    """
    h, w = ref.shape
    win = params.window
    a = ref.astype(np.float32)
    mu_a = _box(a, win)
    var_a = np.maximum(_box(a * a, win) - mu_a**2, 0.0)
    sd_a = np.sqrt(var_a)
    textured = sd_a >= params.min_std
    inv_sd_a = 1.0 / np.maximum(sd_a, 1e-3)
    inv = np.linspace(1.0 / d_max, 1.0 / d_min, params.n_planes)
    Kinv = np.linalg.inv(K)
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], np.float64).T
    cost = np.empty((params.n_planes, h, w), np.float32)
    count = np.zeros((params.n_planes, h, w), np.uint8)
    imgs = [b.astype(np.float32) for b in neigh]
    ones = np.ones((h, w), np.uint8)
    acc = np.empty((h, w), np.float32)
    cnt = np.empty((h, w), np.float32)
    for p, q in enumerate(inv):
        acc[:] = 0.0
        cnt[:] = 0.0
        for k in range(len(neigh)):
            # the plane's homography ref -> neighbour; cv2.warpPerspective samples the neighbour at
            # H x_r for every reference pixel (the inverse map), as a remap by it would
            H = K @ (R_nr[k] + q * np.outer(t_nr[k], [0.0, 0.0, 1.0])) @ Kinv
            if (H[2] @ corners).min() <= 1e-6:  # the plane is behind the neighbour somewhere
                b, inside = _remap_plane(imgs[k], ones, H, h, w)
            else:
                b = cv2.warpPerspective(imgs[k], H, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                        borderMode=cv2.BORDER_REPLICATE)
                inside = cv2.warpPerspective(ones, H, (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                             borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            # in place, fewest temporaries: ZNCC = (box(ab) - mu_a mu_b) / (sd_a sd_b); 1 / sd_a per plane below
            mu_b = _box(b, win)
            var_b = cv2.sqrBoxFilter(b, cv2.CV_32F, (win, win), normalize=True, borderType=cv2.BORDER_REFLECT)
            np.multiply(b, a, out=b)
            cov = _box(b, win)
            np.multiply(mu_b, mu_a, out=b)
            cov -= b
            np.multiply(mu_b, mu_b, out=mu_b)
            var_b -= mu_b
            np.maximum(var_b, 1e-6, out=var_b)
            np.sqrt(var_b, out=var_b)
            cov /= var_b
            np.multiply(cov, inside, out=cov, casting="unsafe")
            acc += cov
            np.add(cnt, inside, out=cnt, casting="unsafe")
        acc *= inv_sd_a
        cost[p] = np.where(cnt > 0, acc / np.maximum(cnt, 1), -1.0)
        count[p] = cnt.astype(np.uint8)
    best = np.argmax(cost, axis=0)
    rows, cols = np.indices((h, w))
    s0 = cost[best, rows, cols]
    bm = np.clip(best - 1, 0, params.n_planes - 1)
    bp = np.clip(best + 1, 0, params.n_planes - 1)
    sm, sp = cost[bm, rows, cols], cost[bp, rows, cols]
    den = sm - 2 * s0 + sp
    with np.errstate(invalid="ignore", divide="ignore"):
        off = np.where((den < -1e-6) & (best > 0) & (best < params.n_planes - 1), 0.5 * (sm - sp) / den, 0.0)
    off = np.clip(off, -0.5, 0.5)
    step = inv[1] - inv[0] if params.n_planes > 1 else 0.0
    inv_d = inv[best] + off * step
    depth = (1.0 / np.maximum(inv_d, 1e-12)).astype(np.float32)
    # Peak margin: best score minus the best score outside ±margin_planes of the peak.
    idx = np.arange(params.n_planes)[:, None, None]
    far = np.abs(idx - best[None]) > params.margin_planes
    second = np.max(np.where(far, cost, -1.0), axis=0)
    margin = np.maximum(s0 - second, 0.0).astype(np.float32)
    support = count[best, rows, cols]
    return SweepResult(depth, s0.astype(np.float32), margin, textured, support)
