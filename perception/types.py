"""Typed, frozen dataclasses that cross module boundaries (DESIGN.md "Types at boundaries").

Arrays are numpy; shapes and frames are stated per field.  Validation happens in
``__post_init__`` and raises :class:`InputError`, never ``assert``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from perception.errors import InputError
from perception.geometry import interpolate_poses, make_pose, quat_wxyz_to_matrix

__all__ = [
    "CameraModel",
    "Frame",
    "Odometry",
    "Reconstruction",
    "SimilarityTransform",
    "SemanticCloud",
    "TraversabilityMap",
    "Zone",
    "Trajectory",
    "Waypoint",
    "MissionPlan",
    "TERRAIN_CLASSES",
]

#: Terrain class ids (fixed, DESIGN.md).
TERRAIN_CLASSES: dict[int, str] = {
    0: "unknown",
    1: "paved",
    2: "soil",
    3: "grass",
    4: "gravel",
    5: "rock",
    6: "water",
    7: "vegetation",
    8: "structure",
    9: "vehicle",
    10: "opening",
}


def _finite(name: str, a: np.ndarray) -> None:
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} contains NaN or inf")


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera of the processed images; ``T_body_camera`` (4, 4) maps camera to body."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = ()
    T_body_camera: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise InputError(f"camera size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise InputError(f"focal lengths must be positive, got fx={self.fx} fy={self.fy}")
        T = np.asarray(self.T_body_camera, dtype=np.float64)
        if T.shape != (4, 4):
            raise InputError(f"T_body_camera must be 4x4, got {T.shape}")
        _finite("T_body_camera", T)
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise InputError("T_body_camera rotation is not orthonormal")
        object.__setattr__(self, "T_body_camera", T)
        object.__setattr__(self, "distortion", tuple(float(d) for d in self.distortion))

    @property
    def K(self) -> np.ndarray:
        """Intrinsic matrix (3, 3) in pixels."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> CameraModel:
        """The same camera for images resized to ``width`` x ``height`` (pixel-centre convention)."""
        sx, sy = width / self.width, height / self.height
        return CameraModel(
            width, height, self.fx * sx, self.fy * sy,
            (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
            self.distortion, self.T_body_camera,
        )


@dataclass(frozen=True)
class Frame:
    """One captured image: ``image`` (H, W, 3) uint8 RGB, stamped ``t`` seconds."""

    index: int
    t: float
    image: np.ndarray
    path: Path | None = None

    def __post_init__(self) -> None:
        img = self.image
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise InputError(f"frame {self.index}: image must be (H, W, 3) uint8, got {img.shape} {img.dtype}")
        if not np.isfinite(self.t):
            raise InputError(f"frame {self.index}: timestamp is not finite")


@dataclass(frozen=True)
class Odometry:
    """Vehicle odometry samples in world ENU.

    ``t`` (N,) strictly increasing seconds; ``position_enu_m`` (N, 3); ``quat_wxyz`` (N, 4)
    Hamilton body-to-world; ``velocity_enu_m_s`` (N, 3).
    """

    t: np.ndarray
    position_enu_m: np.ndarray
    quat_wxyz: np.ndarray
    velocity_enu_m_s: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.t)
        for name, a, shape in (
            ("position_enu_m", self.position_enu_m, (n, 3)),
            ("quat_wxyz", self.quat_wxyz, (n, 4)),
            ("velocity_enu_m_s", self.velocity_enu_m_s, (n, 3)),
        ):
            if np.shape(a) != shape:
                raise InputError(f"odometry {name} must have shape {shape}, got {np.shape(a)}")
        for name in ("t", "position_enu_m", "quat_wxyz", "velocity_enu_m_s"):
            arr = np.asarray(getattr(self, name), dtype=np.float64)
            _finite(f"odometry {name}", arr)
            object.__setattr__(self, name, arr)
        if n and np.any(np.diff(self.t) <= 0):
            bad = int(np.argmax(np.diff(self.t) <= 0)) + 1
            raise InputError(f"odometry times not strictly increasing at sample {bad} (t={self.t[bad]:.6f})")
        if n and np.any(np.linalg.norm(self.quat_wxyz, axis=1) < 1e-9):
            raise InputError("odometry contains a zero quaternion")

    def __len__(self) -> int:
        return len(self.t)

    @property
    def T_world_body(self) -> np.ndarray:
        """Body-to-world poses (N, 4, 4)."""
        out = np.tile(np.eye(4), (len(self.t), 1, 1))
        out[:, :3, :3] = quat_wxyz_to_matrix(self.quat_wxyz)
        out[:, :3, 3] = self.position_enu_m
        return out

    def poses_at(self, t_query: np.ndarray) -> np.ndarray:
        """Body-to-world poses (M, 4, 4) at ``t_query`` (linear position, slerp rotation)."""
        return interpolate_poses(self.t, self.T_world_body, t_query)

    def camera_poses_at(self, t_query: np.ndarray, camera: CameraModel) -> np.ndarray:
        """Camera-to-world poses (M, 4, 4) at ``t_query`` through ``camera.T_body_camera``."""
        return self.poses_at(t_query) @ camera.T_body_camera


@dataclass(frozen=True)
class Reconstruction:
    """Multi-view reconstruction, at arbitrary scale unless ``metric``.

    ``T_wc`` (N, 4, 4) camera-to-world; ``K`` (N, 3, 3) in pixels of the depth maps, which a
    backend may hold below the frames' resolution; ``depth`` (N, H, W) float32 along the
    optical axis (0 = none); ``depth_conf`` (N, H, W) float32 in [0, 1]; ``frame_indices`` (N,)
    bundle frame index of each entry; ``registered`` (N,) bool (poses of unregistered frames are
    meaningless and their depth is 0).
    """

    T_wc: np.ndarray
    K: np.ndarray
    depth: np.ndarray
    depth_conf: np.ndarray
    frame_indices: np.ndarray
    registered: np.ndarray
    backend: str
    metric: bool = False

    def __post_init__(self) -> None:
        n = len(self.T_wc)
        if self.T_wc.shape != (n, 4, 4) or self.K.shape != (n, 3, 3):
            raise InputError(f"reconstruction poses/intrinsics shapes {self.T_wc.shape} {self.K.shape}")
        if self.depth.shape[0] != n or self.depth.shape != self.depth_conf.shape:
            raise InputError(f"reconstruction depth {self.depth.shape} vs conf {self.depth_conf.shape}")
        if self.frame_indices.shape != (n,) or self.registered.shape != (n,):
            raise InputError("reconstruction frame_indices/registered must have one entry per frame")

    @property
    def camera_centres(self) -> np.ndarray:
        """Camera centres (N, 3) in the reconstruction's world frame."""
        return self.T_wc[:, :3, 3].copy()


@dataclass(frozen=True)
class SimilarityTransform:
    """``x_world = s R x_recon + t``: scale ``s``, rotation ``R`` (3, 3), translation ``t`` (3,).

    ``residual_m`` is the RMS of the fitted displacements, ``inlier_ratio`` the share kept by the
    robust fit, ``time_offset_s`` the estimated odometry clock offset, ``gravity_resolved`` whether
    the rotation's free axis came from the odometry attitude.
    """

    s: float
    R: np.ndarray
    t: np.ndarray
    residual_m: float = 0.0
    inlier_ratio: float = 1.0
    observable: bool = True
    time_offset_s: float = 0.0
    gravity_resolved: bool = False

    def apply_points(self, xyz: np.ndarray) -> np.ndarray:
        """Transform points (..., 3)."""
        return self.s * np.asarray(xyz) @ self.R.T + self.t

    def apply_poses(self, T_wc: np.ndarray) -> np.ndarray:
        """Transform camera-to-world poses (N, 4, 4): R' = R R_wc, t' = s R t_wc + t."""
        out = np.array(T_wc, dtype=np.float64, copy=True)
        out[:, :3, :3] = self.R @ T_wc[:, :3, :3]
        out[:, :3, 3] = self.apply_points(T_wc[:, :3, 3])
        return out

    @property
    def matrix(self) -> np.ndarray:
        """4x4 matrix of the similarity."""
        return make_pose(self.s * self.R, self.t)


@dataclass(frozen=True)
class SemanticCloud:
    """Metric points in world ENU with semantics.

    ``xyz`` (N, 3) float64; ``class_id`` (N,) uint8 (TERRAIN_CLASSES); ``instance_id`` (N,) int32
    (-1 none); ``confidence`` (N,) float32 in [0, 1]; ``class_prob`` (N, C) float32 or None.
    """

    xyz: np.ndarray
    class_id: np.ndarray
    instance_id: np.ndarray
    confidence: np.ndarray
    class_prob: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.xyz)
        if self.xyz.shape != (n, 3):
            raise InputError(f"cloud xyz must be (N, 3), got {self.xyz.shape}")
        for name in ("class_id", "instance_id", "confidence"):
            if getattr(self, name).shape != (n,):
                raise InputError(f"cloud {name} must have shape ({n},), got {getattr(self, name).shape}")
        _finite("cloud xyz", self.xyz)
        _finite("cloud confidence", self.confidence)

    def __len__(self) -> int:
        return len(self.xyz)


@dataclass(frozen=True)
class TraversabilityMap:
    """BEV grid; every layer (rows, cols) indexed ``[row, col]``, rows along +y, cols along +x.

    Cell (i, j) covers x in [x0 + j res, x0 + (j+1) res), y in [y0 + i res, y0 + (i+1) res).
    ``known`` is False where a cell has no points (T = 0 there, never selectable).
    """

    x0: float
    y0: float
    res: float
    height: np.ndarray
    slope: np.ndarray
    roughness: np.ndarray
    clearance: np.ndarray
    T_geo: np.ndarray
    T_sem: np.ndarray
    conf: np.ndarray
    T: np.ndarray
    class_id: np.ndarray
    count: np.ndarray
    known: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.T.shape  # type: ignore[return-value]

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """World x (cols,) and y (rows,) of the cell centres."""
        rows, cols = self.shape
        return self.x0 + (np.arange(cols) + 0.5) * self.res, self.y0 + (np.arange(rows) + 0.5) * self.res

    def cell_of(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Row and column indices of world points (..., 2) (may fall outside the grid)."""
        xy = np.asarray(xy, dtype=np.float64)
        return (
            np.floor((xy[..., 1] - self.y0) / self.res).astype(int),
            np.floor((xy[..., 0] - self.x0) / self.res).astype(int),
        )

    def layers(self) -> dict[str, np.ndarray]:
        """Every layer by its ``maps.npz`` name."""
        return {
            "height": self.height, "slope": self.slope, "roughness": self.roughness,
            "clearance": self.clearance, "T_geo": self.T_geo, "T_sem": self.T_sem,
            "conf": self.conf, "T": self.T, "class": self.class_id, "count": self.count,
            "known": self.known,
        }


@dataclass(frozen=True)
class Zone:
    """A ranked deployment-zone candidate; ``xyz`` world ENU metres (z = terrain height);
    ``approach_m`` how far short of the entrance the UGV path ends (NaN without a path)."""

    rank: int
    xyz: np.ndarray
    T: float
    J: float
    reachable: bool
    reason: str = ""
    ugv_path_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    ugv_path_m: float = float("nan")
    lat_lon_alt: tuple[float, float, float] | None = None
    approach_m: float = float("nan")


@dataclass(frozen=True)
class Trajectory:
    """Sampled trajectory in world ENU: ``t`` (N,), ``pos``/``vel``/``acc`` (N, 3)."""

    t: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray


@dataclass(frozen=True)
class Waypoint:
    """A planner waypoint: ``pos_enu_m`` (3,), speed to fly towards it, seconds to hold there."""

    pos_enu_m: np.ndarray
    speed_m_s: float
    hold_s: float = 0.0


@dataclass(frozen=True)
class MissionPlan:
    """What the autopilot will fly: waypoints then the deployment action at the last one."""

    waypoints: tuple[Waypoint, ...]
    action: str  # "winch" or "land"
    zone: Zone | None = None
