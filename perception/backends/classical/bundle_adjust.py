"""Sparse bundle adjustment with scipy's ``least_squares`` ('trf', robust loss, sparse analytic Jacobian).

Cameras are world-to-camera ``X_c = R X_w + t`` with ``R`` as a rotation vector; the first
camera listed in ``fixed`` is held constant (gauge); scale stays free and is normalised later.
Optional focal refinement adds one shared multiplicative factor on fx, fy.  Residuals are
reprojection errors in working pixels; the Huber loss (scale ``f_scale_px``) bounds outliers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import csr_matrix
from scipy.spatial.transform import Rotation

__all__ = ["BAResult", "rotate", "project", "bundle_adjust"]


@dataclass(frozen=True)
class BAResult:
    """Refined ``rvec`` (N, 3), ``t`` (N, 3), ``points`` (P, 3), focal factor, final RMS (px)."""

    rvec: np.ndarray
    t: np.ndarray
    points: np.ndarray
    focal_factor: float
    rms_px: float
    n_eval: int


def rotate(rvec: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Rotate points X (M, 3) by per-row rotation vectors rvec (M, 3) (Rodrigues, vectorised)."""
    theta = np.linalg.norm(rvec, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(theta > 1e-12, rvec / theta, 0.0)
    cos, sin = np.cos(theta), np.sin(theta)
    dot = np.sum(k * X, axis=1, keepdims=True)
    return X * cos + np.cross(k, X) * sin + k * dot * (1.0 - cos)


def project(rvec: np.ndarray, t: np.ndarray, X: np.ndarray, K: np.ndarray, focal_factor: float = 1.0) -> np.ndarray:
    """Pixels (M, 2) of world points X (M, 3) in cameras (rvec, t) (M, 3) each."""
    Xc = rotate(rvec, X) + t
    z = np.where(np.abs(Xc[:, 2]) < 1e-9, 1e-9, Xc[:, 2])
    u = focal_factor * K[0, 0] * Xc[:, 0] / z + K[0, 2]
    v = focal_factor * K[1, 1] * Xc[:, 1] / z + K[1, 2]
    return np.stack([u, v], axis=1)


def bundle_adjust(rvec: np.ndarray, t: np.ndarray, points: np.ndarray, cam_idx: np.ndarray, pt_idx: np.ndarray,
                  xy: np.ndarray, K: np.ndarray, fixed: np.ndarray, *, refine_focal: bool = False,
                  f_scale_px: float = 1.5, max_nfev: int = 30) -> BAResult:
    """Refine cameras (N) and points (P) from observations ``cam_idx``/``pt_idx``/``xy`` (M,).

    ``fixed`` (N,) bool marks cameras held constant (at least the gauge camera).  Rotations are
    updated multiplicatively, ``R = exp(ω) R0`` with ω starting at 0, and the Jacobian is analytic
    (``∂X_c/∂ω ≈ −[R X]×``, exact at ω = 0), so each iteration costs one residual evaluation.
    """
    n_cam, n_pt, m = len(rvec), len(points), len(cam_idx)
    free = np.flatnonzero(~fixed)
    cam_slot = np.full(n_cam, -1)
    cam_slot[free] = np.arange(len(free))
    n_c = 6 * len(free)
    n_f = 1 if refine_focal else 0
    n_params = n_c + 3 * n_pt + n_f
    R0 = Rotation.from_rotvec(rvec).as_matrix()
    slot = cam_slot[cam_idx]
    has = slot >= 0
    obs_has = np.flatnonzero(has)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        Rm, tt = R0.copy(), t.copy()
        c = x[:n_c].reshape(-1, 6)
        Rm[free] = Rotation.from_rotvec(c[:, :3]).as_matrix() @ R0[free]
        tt[free] = c[:, 3:]
        pts = x[n_c:n_c + 3 * n_pt].reshape(-1, 3)
        f = float(x[-1]) if refine_focal else 1.0
        return Rm, tt, pts, f

    def camera_points(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        Rm, tt, pts, f = unpack(x)
        RX = np.einsum("nij,nj->ni", Rm[cam_idx], pts[pt_idx])
        return Rm, RX, RX + tt[cam_idx], f

    def fun(x: np.ndarray) -> np.ndarray:
        _, _, Xc, f = camera_points(x)
        z = np.where(np.abs(Xc[:, 2]) < 1e-9, 1e-9, Xc[:, 2])
        uv = np.stack([f * fx * Xc[:, 0] / z + cx, f * fy * Xc[:, 1] / z + cy], axis=1)
        return (uv - xy).ravel()

    # The Jacobian's sparsity is fixed: its (row, col) pattern and the CSR order of its entries are
    # computed once, so each evaluation only fills the values (no COO sort per iteration).
    rows_u, rows_v = 2 * np.arange(m), 2 * np.arange(m) + 1
    rows, cols = [], []
    for r_idx in (rows_u, rows_v):
        ro = r_idx[obs_has]
        for k in range(3):
            rows += [ro, ro, r_idx]
            cols += [6 * slot[obs_has] + k, 6 * slot[obs_has] + 3 + k, n_c + 3 * pt_idx + k]
    if refine_focal:
        rows += [rows_u, rows_v]
        cols += [np.full(m, n_params - 1), np.full(m, n_params - 1)]
    rows_a, cols_a = np.concatenate(rows), np.concatenate(cols)
    pattern = csr_matrix((np.arange(1, len(rows_a) + 1, dtype=np.float64), (rows_a, cols_a)), shape=(2 * m, n_params))
    order = pattern.data.astype(np.int64) - 1  # CSR slot -> entry in the concatenated value list
    indices, indptr = pattern.indices.copy(), pattern.indptr.copy()

    def jac(x: np.ndarray) -> csr_matrix:
        Rm, RX, Xc, f = camera_points(x)
        z = np.where(np.abs(Xc[:, 2]) < 1e-9, 1e-9, Xc[:, 2])
        iz = 1.0 / z
        # dπ/dXc has four non-zeros per observation: row u = (a, 0, b), row v = (0, c, d)
        a, b = f * fx * iz, -f * fx * Xc[:, 0] * iz**2
        c, d = f * fy * iz, -f * fy * Xc[:, 1] * iz**2
        Rc = Rm[cam_idx]
        # d(RX)/dω = −[RX]×, whose rows are (0, RX2, −RX1), (−RX2, 0, RX0), (RX1, −RX0, 0)
        zero = np.zeros(m)
        sk = ((zero, RX[:, 2], -RX[:, 1]), (-RX[:, 2], zero, RX[:, 0]), (RX[:, 1], -RX[:, 0], zero))
        vals = []
        for comp, (p0, row, p2) in enumerate(((a, 0, b), (c, 1, d))):
            for k in range(3):
                j_w = p0 * sk[row][k] + p2 * sk[2][k]
                j_t = p0 if k == row else (p2 if k == 2 else zero)
                j_pt = p0 * Rc[:, row, k] + p2 * Rc[:, 2, k]
                vals += [j_w[obs_has], j_t[obs_has], j_pt]
            del comp
        if refine_focal:
            vals += [fx * Xc[:, 0] * iz, fy * Xc[:, 1] * iz]
        return csr_matrix((np.concatenate(vals)[order], indices, indptr), shape=(2 * m, n_params))

    x0 = np.concatenate([np.hstack([np.zeros((len(free), 3)), t[free]]).ravel(), points.ravel(), [1.0] * n_f])
    res = least_squares(fun, x0, jac=jac, method="trf", loss="huber", f_scale=f_scale_px,
                        x_scale=1.0, max_nfev=max_nfev, xtol=1e-8, ftol=1e-6, tr_solver="lsmr")
    Rm, tt, pts, f = unpack(res.x)
    r = res.fun.reshape(-1, 2)
    return BAResult(Rotation.from_matrix(Rm).as_rotvec(), tt, pts, f, float(np.sqrt(np.mean(np.sum(r**2, axis=1)))),
                    int(res.nfev))
