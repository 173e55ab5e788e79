"""pair_geometry: the vectorised cheirality test picks the pose cv2.recoverPose picks."""

from __future__ import annotations

import cv2
import numpy as np

from perception.backends.classical.pair_geometry import pose_from_essential, triangulation_angles_deg


def _scene(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Normalised matches (N, 2) of random points 4-8 units in front of camera i, and the true (R, t)."""
    rng = np.random.default_rng(seed)
    X = np.column_stack([rng.uniform(-3, 3, 300), rng.uniform(-2, 2, 300), rng.uniform(4, 8, 300)])
    R = cv2.Rodrigues(rng.normal(0, 0.1, 3))[0]
    t = rng.normal(0, 1, 3)
    t /= np.linalg.norm(t)
    Xj = X @ R.T + t
    return X[:, :2] / X[:, 2:], Xj[:, :2] / Xj[:, 2:], R, t


def test_pose_from_essential_recovers_the_motion_and_agrees_with_recover_pose() -> None:
    for seed in range(5):
        x1n, x2n, R, t = _scene(seed)
        E, _ = cv2.findEssentialMat(x1n, x2n, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=1e-4)
        R_e, t_e = pose_from_essential(E[:3], x1n, x2n)
        assert np.allclose(R_e, R, atol=1e-6) and np.allclose(t_e, t, atol=1e-6)
        _, R_cv, t_cv, _ = cv2.recoverPose(E[:3], x1n, x2n, np.eye(3))
        assert np.allclose(R_e, R_cv, atol=1e-9) and np.allclose(t_e, t_cv.ravel(), atol=1e-9)


def test_triangulation_angles_of_a_known_pair() -> None:
    """A point 1 unit in front of camera i, camera j 1 unit to the side: the rays meet at 45 degrees."""
    R, t = np.eye(3), np.array([-1.0, 0.0, 0.0])  # camera j's centre at x = 1 in camera i
    x1n, x2n = np.array([[0.0, 0.0]]), np.array([[-1.0, 0.0]])
    assert np.allclose(triangulation_angles_deg(R, t, x1n, x2n), 45.0)
