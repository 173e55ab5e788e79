"""Two-view geometric verification with explicit handling of near-planar (nadir) scenes.

From above, the ground is close to a plane, so a homography explains most matches and the
essential matrix is poorly conditioned (the 5-point solver's two-fold planar ambiguity).  Both
models are fitted with MAGSAC++ and compared with Torr's GRIC (geometric robust information
criterion, Torr 1998): the lower score wins.  When H wins, the relative pose comes from the
homography decomposition (Malis & Vargas 2007, cv2.decomposeHomographyMat); among the solutions
that keep the points in front of both cameras we take the one that best explains *all* matches
as an essential matrix (off-plane parallax decides), then the plane normal closest to the optical
axis (the nadir prior) breaks ties.

Relative pose convention: ``X_j = R X_i + t`` (camera i to camera j, OpenCV axes), ``‖t‖ = 1``.
Points are working-image pixels; ``K`` (3, 3) their intrinsics.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["PairGeometry", "verify_pair", "gric", "sampson_sq", "triangulation_angles_deg", "pose_from_essential"]


@dataclass(frozen=True)
class PairGeometry:
    """A verified pair: inlier ``matches`` (K, 2) keypoint indices, chosen ``model`` 'E' or 'H',
    relative pose ``R`` (3, 3), ``t`` (3,) unit (camera i → j), GRIC scores and the median
    triangulation angle (deg) of the inliers under that pose."""

    i: int
    j: int
    matches: np.ndarray
    model: str
    R: np.ndarray
    t: np.ndarray
    gric_E: float
    gric_H: float
    median_angle_deg: float

    @property
    def n_inliers(self) -> int:
        return len(self.matches)


def _hom(x: np.ndarray) -> np.ndarray:
    return np.hstack([x, np.ones((len(x), 1))])


def sampson_sq(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Squared Sampson distance (px²) of matches (N, 2) under the fundamental matrix F."""
    h1, h2 = _hom(x1), _hom(x2)
    Fx1 = h1 @ F.T
    Ftx2 = h2 @ F
    num = np.einsum("ij,ij->i", h2, Fx1) ** 2
    den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
    return num / np.maximum(den, 1e-12)


def _homography_sq(H: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Symmetric transfer error (px², mean of both directions) under H (x2 ~ H x1)."""
    def transfer(M: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        p = _hom(a) @ M.T
        p = p[:, :2] / np.where(np.abs(p[:, 2:]) < 1e-12, 1e-12, p[:, 2:])
        return np.sum((p - b) ** 2, axis=1)

    try:
        Hi = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return np.full(len(x1), np.inf)
    return 0.5 * (transfer(H, x1, x2) + transfer(Hi, x2, x1))


def gric(err_sq: np.ndarray, sigma: float, d: int, k: int, r: int = 4) -> float:
    """Torr's GRIC: Σ min(e²/σ², 2(r−d)) + n d ln r + k ln(r n); lower is better."""
    n = len(err_sq)
    rho = np.minimum(err_sq / sigma**2, 2.0 * (r - d))
    return float(rho.sum() + n * d * np.log(r) + k * np.log(r * n))


def _midpoints(R: np.ndarray, t: np.ndarray, x1n: np.ndarray, x2n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Midpoint triangulation of normalised matches (N, 2) under ``X_j = R X_i + t``: the points
    (N, 3) in camera i and the centre of camera j there (3,).  The 2x2 normal equations of the two
    ray lengths are solved in closed form (vectorised; ~20x less CPU than cv2.triangulatePoints)."""
    r1 = _hom(x1n)
    r2 = _hom(x2n) @ R  # ray of camera j expressed in camera i: R^T r2
    c2 = -R.T @ t
    # least squares of l1 r1 - l2 r2 = c2: [[a, -b], [-b, c]] (l1, l2) = (r1.c2, -r2.c2)
    a = np.einsum("ij,ij->i", r1, r1)
    b = np.einsum("ij,ij->i", r1, r2)
    c = np.einsum("ij,ij->i", r2, r2)
    e, f = r1 @ c2, -(r2 @ c2)
    det = a * c - b * b
    det = np.where(np.abs(det) < 1e-12, 1e-12, det)
    l1, l2 = (c * e + b * f) / det, (b * e + a * f) / det
    X = 0.5 * (r1 * l1[:, None] + (c2 + r2 * l2[:, None]))
    return X, c2


def triangulation_angles_deg(R: np.ndarray, t: np.ndarray, x1n: np.ndarray, x2n: np.ndarray) -> np.ndarray:
    """Angles (deg) between the two viewing rays of normalised matches (N, 2) under (R, t)."""
    X, c2 = _midpoints(R, t, x1n, x2n)
    v1 = X / np.linalg.norm(X, axis=1, keepdims=True)
    v2 = X - c2
    v2 /= np.linalg.norm(v2, axis=1, keepdims=True)
    cos = np.clip(np.einsum("ij,ij->i", v1, v2), -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def _cheiral_count(R: np.ndarray, t: np.ndarray, x1n: np.ndarray, x2n: np.ndarray,
                   max_depth: float = np.inf) -> int:
    """Matches whose midpoint lies in front of both cameras (and within ``max_depth`` of each, in units of ‖t‖)."""
    X, _ = _midpoints(R, t, x1n, x2n)
    z1 = X[:, 2]
    z2 = X @ R[2] + t[2]
    return int(np.sum((z1 > 0) & (z2 > 0) & (z1 < max_depth) & (z2 < max_depth)))


def pose_from_essential(E: np.ndarray, x1n: np.ndarray, x2n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (R, t) of ``E``'s four decompositions that puts the most matches (N, 2, normalised) in
    front of both cameras, points farther than 50 baselines not counted (as cv2.recoverPose does;
    its triangulation by SVD per point cost half of a pair's verification)."""
    R1, R2, t_cv = cv2.decomposeEssentialMat(E)
    t = np.asarray(t_cv, np.float64).ravel()
    t /= max(float(np.linalg.norm(t)), 1e-12)
    Ra, Rb = np.asarray(R1, np.float64), np.asarray(R2, np.float64)
    cands = [(Ra, t), (Ra, -t), (Rb, t), (Rb, -t)]
    counts = [_cheiral_count(R, tt, x1n, x2n, max_depth=50.0) for R, tt in cands]
    return cands[int(np.argmax(counts))]


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def _pose_from_homography(H: np.ndarray, K: np.ndarray, x1: np.ndarray, x2: np.ndarray,
                          x1n: np.ndarray, x2n: np.ndarray, thr_px: float) -> tuple[np.ndarray, np.ndarray] | None:
    n_sol, Rs, ts, ns = cv2.decomposeHomographyMat(H, K)
    Kinv = np.linalg.inv(K)
    best, best_key = None, None
    for R, t, nrm in zip(Rs, ts, ns, strict=True):
        t = t.ravel()
        if np.linalg.norm(t) < 1e-9:
            continue
        t = t / np.linalg.norm(t)
        front = _cheiral_count(R, t, x1n, x2n)
        F = Kinv.T @ _skew(t) @ R @ Kinv
        e_in = int(np.sum(sampson_sq(F, x1, x2) < thr_px**2))
        key = (front > 0.9 * len(x1n), e_in, abs(float(nrm.ravel()[2])))
        if best_key is None or key > best_key:
            best, best_key = (R, t), key
    del n_sol
    return best


def verify_pair(i: int, j: int, xy_i: np.ndarray, xy_j: np.ndarray, putative: np.ndarray, K: np.ndarray, *,
                thr_px: float = 1.5, min_inliers: int = 30) -> PairGeometry | None:
    """Verify ``putative`` matches (N, 2) between keypoints ``xy_i``/``xy_j`` (working px).

    None when the pair does not hold up.

    Returns the inliers of the essential matrix (they include off-plane points that H rejects),
    the GRIC-selected motion model and its relative pose.
    """
    if len(putative) < min_inliers:
        return None
    x1 = np.ascontiguousarray(xy_i[putative[:, 0]], dtype=np.float64)
    x2 = np.ascontiguousarray(xy_j[putative[:, 1]], dtype=np.float64)
    E, maskE = cv2.findEssentialMat(x1, x2, K, method=cv2.USAC_MAGSAC, prob=0.999, threshold=thr_px)
    H, maskH = cv2.findHomography(x1, x2, cv2.USAC_MAGSAC, thr_px * 2.0, confidence=0.999)
    if E is None or maskE is None or E.shape != (3, 3):
        if H is None or maskH is None:
            return None
        inl = maskH.ravel().astype(bool)
    else:
        inl = maskE.ravel().astype(bool)
        if H is not None and maskH is not None and maskH.sum() > inl.sum():
            inl = inl | maskH.ravel().astype(bool)
    if inl.sum() < min_inliers:
        return None
    Kinv = np.linalg.inv(K)
    x1n = (_hom(x1) @ Kinv.T)[:, :2]
    x2n = (_hom(x2) @ Kinv.T)[:, :2]
    sig = thr_px / 2.0
    g_E = np.inf
    if E is not None and E.shape == (3, 3):
        F = Kinv.T @ E @ Kinv
        g_E = gric(sampson_sq(F, x1, x2), sig, d=3, k=5)
    g_H = gric(_homography_sq(H, x1, x2), sig, d=2, k=8) if H is not None else np.inf
    pose = None
    model = "E"
    if g_H < g_E and H is not None:
        pose = _pose_from_homography(H, K, x1[inl], x2[inl], x1n[inl], x2n[inl], thr_px)
        model = "H"
    if pose is None and E is not None and E.shape == (3, 3):
        pose = pose_from_essential(E, x1n[inl], x2n[inl])
        model = "E"
    if pose is None:
        return None
    R, t = pose
    # Keep only matches consistent with the chosen motion (Sampson on its own E).
    F = Kinv.T @ _skew(t) @ R @ Kinv
    inl &= sampson_sq(F, x1, x2) < (2.0 * thr_px) ** 2
    if inl.sum() < min_inliers:
        return None
    ang = triangulation_angles_deg(R, t, x1n[inl], x2n[inl])
    return PairGeometry(i, j, putative[inl], model, R, t, float(g_E), float(g_H), float(np.median(ang)))
