"""Survey flights over a synthetic scene: true body trajectory, camera poses and noisy odometry.

World frame ENU metres; body frame FLU (x forward, y left, z up); the camera looks straight down
with the image top towards body forward (``T_BODY_CAMERA``).  The vehicle flies a serpentine
(or straight, or two-strip lawnmower) line over the entrance at a constant height above the
scene's ground level, heading along track, with smooth wind-driven jitter of position and
attitude.  Odometry is the true body pose sampled at ``odom_rate_hz`` plus white noise, a slow
bias random walk and a constant clock offset: an odometry sample stamped ``t`` describes the
true pose at time ``t - time_offset_s``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from perception.errors import InputError
from perception.geometry import make_pose, matrix_to_quat_wxyz
from perception.types import Odometry

__all__ = [
    "T_BODY_CAMERA",
    "FlightPattern",
    "FlightSpec",
    "SurveyFlight",
    "fly_survey",
    "noisy_odometry",
    "camera_footprint_m",
]

FlightPattern = Literal["serpentine", "line", "lawnmower"]

#: Camera-to-body transform of the nadir camera: cam x -> body -y, cam y -> body -x,
#: cam z -> body -z (image top = forward), mounted 0.1 m below the body origin.
T_BODY_CAMERA = make_pose(np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]), np.array([0.0, 0.0, -0.1]))


@dataclass(frozen=True)
class FlightSpec:
    """What to fly: ``frames`` images at ``frame_rate_hz`` while moving ``path_m`` metres.

    ``centre_xy`` (2,) ENU metres is the middle of the track, ``heading_rad`` its direction (ENU,
    from +x counter-clockwise), ``altitude_m`` the height above ``ground_z``.  ``wind_m`` is the
    std of the wind-driven position jitter (m); the attitude jitter std is ``tilt_deg_per_m``
    times it (at least ``min_tilt_deg`` when there is wind).
    """

    centre_xy: tuple[float, float]
    heading_rad: float
    altitude_m: float
    ground_z: float = 0.0
    frames: int = 40
    frame_rate_hz: float = 2.0
    path_m: float = 40.0
    pattern: FlightPattern = "serpentine"
    amplitude_m: float = 3.0
    wind_m: float = 0.3
    tilt_deg_per_m: float = 4.0
    min_tilt_deg: float = 1.0
    odom_rate_hz: float = 20.0
    lead_s: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.frames < 2:
            raise InputError(f"flight needs at least 2 frames, got {self.frames}")
        if not (1.0 <= self.altitude_m <= 500.0):
            raise InputError(f"altitude_m={self.altitude_m} outside [1, 500] m")
        if self.frame_rate_hz <= 0 or self.odom_rate_hz < self.frame_rate_hz:
            raise InputError(
                f"rates: frame {self.frame_rate_hz} Hz, odometry {self.odom_rate_hz} Hz (must be >= frame rate)"
            )
        ratio = self.odom_rate_hz / self.frame_rate_hz
        if abs(ratio - round(ratio)) > 1e-9:
            raise InputError(
                f"odometry rate {self.odom_rate_hz} Hz must be a multiple of the frame rate {self.frame_rate_hz} Hz"
            )
        if self.path_m <= 0 or self.wind_m < 0:
            raise InputError(f"path_m={self.path_m} must be > 0 and wind_m={self.wind_m} >= 0")
        if self.pattern not in ("serpentine", "line", "lawnmower"):
            raise InputError(f"flight pattern {self.pattern!r} unknown")


@dataclass(frozen=True)
class SurveyFlight:
    """True trajectory: ``t`` (M,) s, ``T_world_body`` (M, 4, 4), ``velocity_enu_m_s`` (M, 3);
    ``frame_sample`` (N,) index into ``t`` of each frame; ``T_wc`` (N, 4, 4) true camera-to-world."""

    t: np.ndarray
    T_world_body: np.ndarray
    velocity_enu_m_s: np.ndarray
    frame_sample: np.ndarray
    T_wc: np.ndarray

    @property
    def frame_times(self) -> np.ndarray:
        return self.t[self.frame_sample]

    @property
    def path_length_m(self) -> float:
        c = self.T_wc[:, :3, 3]
        return float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum())


def _ou(rng: np.random.Generator, n: int, dt: float, tau: float, std: float, dims: int) -> np.ndarray:
    """Stationary Ornstein-Uhlenbeck samples (n, dims): smooth, correlated over ``tau`` seconds."""
    a = np.exp(-dt / tau)
    w = rng.standard_normal((n, dims)) * std * np.sqrt(1 - a * a)
    x = np.empty((n, dims))
    x[0] = rng.standard_normal(dims) * std
    for k in range(1, n):
        x[k] = a * x[k - 1] + w[k]
    return x


def _nominal_track(spec: FlightSpec, s: np.ndarray) -> np.ndarray:
    """Track points (M, 2) in along/cross coordinates at arc-length-like parameter ``s`` in [0, 1]."""
    L = spec.path_m
    if spec.pattern == "line":
        return np.stack([(s - 0.5) * L, np.zeros_like(s)], 1)
    if spec.pattern == "serpentine":
        return np.stack([(s - 0.5) * L, spec.amplitude_m * np.sin(2 * np.pi * s)], 1)
    # lawnmower: two strips joined by a half-circle turn of radius r
    r = max(spec.amplitude_m, 2.0)
    strip = (L - np.pi * r) / 2
    if strip <= 0:
        raise InputError(f"lawnmower path {L} m too short for a turn of radius {r} m")
    d = s * L
    out = np.empty((len(s), 2))
    a = d < strip
    b = (d >= strip) & (d < strip + np.pi * r)
    c = d >= strip + np.pi * r
    out[a] = np.stack([d[a] - strip / 2, -r + 0 * d[a]], 1)
    ang = (d[b] - strip) / r
    out[b] = np.stack([strip / 2 + r * np.sin(ang), -r * np.cos(ang)], 1)
    out[c] = np.stack([strip / 2 - (d[c] - strip - np.pi * r), r + 0 * d[c]], 1)
    return out


def fly_survey(spec: FlightSpec) -> SurveyFlight:
    """Simulate the flight: frames start ``lead_s`` after the first odometry sample and the
    odometry runs ``lead_s`` past the last frame."""
    rng = np.random.default_rng([spec.seed, 7])
    per = int(round(spec.odom_rate_hz / spec.frame_rate_hz))
    lead = int(round(spec.lead_s * spec.odom_rate_hz))
    m = lead * 2 + (spec.frames - 1) * per + 1
    dt = 1.0 / spec.odom_rate_hz
    t = np.arange(m) * dt
    frame_sample = lead + np.arange(spec.frames) * per
    t_f0, t_f1 = t[frame_sample[0]], t[frame_sample[-1]]
    s = (t - t_f0) / (t_f1 - t_f0)  # 0..1 over the frames, extrapolated a little at both ends
    track = _nominal_track(spec, s)  # every pattern extends straight beyond [0, 1]
    c, sn = np.cos(spec.heading_rad), np.sin(spec.heading_rad)
    R2 = np.array([[c, -sn], [sn, c]])
    xy = np.asarray(spec.centre_xy) + track @ R2.T
    vel_xy = np.gradient(xy, dt, axis=0)
    heading = np.unwrap(np.arctan2(vel_xy[:, 1], vel_xy[:, 0]))
    pos = np.column_stack([xy, np.full(m, spec.ground_z + spec.altitude_m)])
    if spec.wind_m > 0:
        pos += _ou(rng, m, dt, 2.5, spec.wind_m, 3) * np.array([1.0, 1.0, 0.3])
        tilt = max(spec.min_tilt_deg, spec.tilt_deg_per_m * spec.wind_m)
        att = np.radians(_ou(rng, m, dt, 0.8, tilt, 3) * np.array([1.0, 1.0, 0.4]))
    else:
        att = np.zeros((m, 3))
    rot = Rotation.from_euler("ZYX", np.column_stack([heading + att[:, 2], att[:, 1], att[:, 0]]))
    T_wb = np.tile(np.eye(4), (m, 1, 1))
    T_wb[:, :3, :3] = rot.as_matrix()
    T_wb[:, :3, 3] = pos
    vel = np.gradient(pos, dt, axis=0)
    T_wc = T_wb[frame_sample] @ T_BODY_CAMERA
    return SurveyFlight(t, T_wb, vel, frame_sample, T_wc)


def noisy_odometry(
    flight: SurveyFlight,
    noise_m: float = 0.0,
    bias_m_per_sqrt_s: float = 0.0,
    att_noise_deg: float = 0.0,
    vel_noise_m_s: float = 0.0,
    time_offset_s: float = 0.0,
    seed: int = 0,
) -> Odometry:
    """Odometry as a flight controller reports it: true body poses plus white position noise
    (std ``noise_m``), a bias random walk (std grows as ``bias_m_per_sqrt_s`` sqrt(t)), attitude
    noise and velocity noise, stamped ``t + time_offset_s``.  Quaternions are body-to-world."""
    for name, v in (
        ("noise_m", noise_m),
        ("bias_m_per_sqrt_s", bias_m_per_sqrt_s),
        ("att_noise_deg", att_noise_deg),
        ("vel_noise_m_s", vel_noise_m_s),
    ):
        if not (np.isfinite(v) and v >= 0):
            raise InputError(f"odometry {name}={v} must be finite and >= 0")
    if not np.isfinite(time_offset_s):
        raise InputError(f"odometry time_offset_s={time_offset_s} must be finite")
    rng = np.random.default_rng([seed, 11])
    m = len(flight.t)
    dt = float(flight.t[1] - flight.t[0])
    pos = flight.T_world_body[:, :3, 3].copy()
    pos += rng.standard_normal((m, 3)) * noise_m
    bias = np.cumsum(rng.standard_normal((m, 3)) * bias_m_per_sqrt_s * np.sqrt(dt), axis=0)
    pos += bias - bias[0]
    R = flight.T_world_body[:, :3, :3]
    if att_noise_deg > 0:
        R = Rotation.from_rotvec(np.radians(rng.standard_normal((m, 3)) * att_noise_deg)).as_matrix() @ R
    vel = flight.velocity_enu_m_s + rng.standard_normal((m, 3)) * vel_noise_m_s
    return Odometry(flight.t + time_offset_s, pos, matrix_to_quat_wxyz(R), vel)


def camera_footprint_m(altitude_m: float, width: int, height: int, fx: float, fy: float) -> tuple[float, float]:
    """Ground footprint (across-track, along-track) in metres of a nadir image at ``altitude_m``."""
    return altitude_m * width / fx, altitude_m * height / fy
