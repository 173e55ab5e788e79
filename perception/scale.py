"""Metric grounding: the Sim(3) that maps the reconstruction onto the platform's odometry.

Lee et al. (Sec. IV-A.2) fix the unknown similarity of a reconstruction from relative motion:
camera-centre displacements ``ΔC`` at strides η ∈ {1, 2, 4, 8} for the reconstruction (``ΔC_v``)
and for the platform (``ΔC_p``, odometry at the frame times), a closed-form Umeyama fit of
``ΔC_p ≈ s R ΔC_v`` on the stacked displacements, then ``t = C_p1 − s R C_v1``.

Beyond the paper:

* a robust variant — RANSAC over displacement pairs for the start, then IRLS with a Cauchy
  weight ``w = 1 / (1 + (r / c)²)`` — so odometry glitches do not bias the scale; the kernel
  ``c`` is sized from the odometry's own noise (``kernel_noise_factor × √(2d) σ``, σ from the
  odometry's second differences, d the measured axes): metres for 1 Hz GPS, centimetres for VIO,
  unless ``robust_scale_m`` fixes it; the translation is anchored on the median of
  ``C_p,i − s R C_v,i`` rather than on the first frame alone, whose odometry may itself be a glitch;
* an axis the odometry does not measure (constant to < 1 cm while the others are noisy: e.g. a
  flattened altitude) is left out of the residuals; the tilt then comes from gravity
  (attitudes) and the scale and heading from a 2-D similarity of the horizontal displacements;
* a quality guard: a fit with an inlier ratio below ``min_inlier_ratio``, fewer than
  ``min_inliers`` inlier displacements, an inlier residual RMS above ``max_residual_ratio`` of the
  displacement RMS, a median residual at some stride beyond both the kernel and
  ``MAX_STRIDE_DISTORTION`` of that stride's displacements (drift or distortion that noise does
  not explain), or a gravity check beyond ``max_gravity_check_deg`` raises
  :class:`ScaleInconsistent` (the motion would fix the scale; the two disagree);
* a residual report (RMS of ``‖ΔC_p − s R ΔC_v‖``, inlier ratio, per stride);
* an observability guard: hover (platform extent small in absolute terms or against the
  odometry noise) raises :class:`ScaleUnobservable` with the figures; displacements that are
  all parallel leave the rotation about the motion axis free, which is resolved with the
  gravity direction (odometry attitude vs. the reconstruction's own camera attitudes) when the
  axis is far enough from vertical, and raises otherwise.  A wrong scale is never returned
  silently.

Frames: reconstruction world (arbitrary scale) → world ENU metres.  Only registered frames with
valid odometry take part.  Pure numpy/scipy, no I/O.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np

from perception.association import (
    FrameAssociation,
    TimeOffsetEstimate,
    associate,
    estimate_time_offset,
    stacked_displacements,
)
from perception.config import CaptureConfig, ScaleConfig
from perception.errors import InputError, ScaleInconsistent, ScaleUnobservable
from perception.sim3 import kabsch_rotation, umeyama_vectors
from perception.types import CameraModel, Odometry, Reconstruction, SimilarityTransform

__all__ = [
    "MIN_OFF_AXIS_RATIO",
    "MIN_AXIS_GRAVITY_ANGLE_DEG",
    "Observability",
    "ResidualReport",
    "ScaleFit",
    "estimate_noise_m",
    "estimate_noise_per_axis_m",
    "unmeasured_axes",
    "kernel_width_m",
    "check_observability",
    "fit_relative_sim3",
    "residual_report",
    "ground_scale",
    "apply_to_reconstruction",
]

#: Rotation is determined when the platform displacements' RMS off their main axis exceeds the
#: displacement noise (√2 × position noise) by this factor (≈ 1/3 rad worst-case tilt per sample).
MIN_OFF_AXIS_RATIO = 3.0
#: Gravity resolves the free rotation only when the motion axis is at least this far from vertical.
MIN_AXIS_GRAVITY_ANGLE_DEG = 30.0
#: Odometry is never trusted below this position noise (m): RTK-grade; keeps noise-free ratios finite.
NOISE_FLOOR_M = 0.01
#: The altitude is unmeasured when it spans less than NOISE_FLOOR_M and its noise is below this
#: share of the horizontal noise (a real sensor is never that much quieter on one axis).
UNMEASURED_NOISE_RATIO = 0.05

#: A stride's median residual may exceed the white-noise kernel (GNSS errors are correlated over
#: a strip) by up to this share of its median displacement before the fit counts as distorted.
MAX_STRIDE_DISTORTION = 0.05

_UP = np.array([0.0, 0.0, 1.0])

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Observability:
    """Measured figures that decide whether the motion determines the similarity.

    ``extent_m``: robust diameter of the platform camera centres (2 × the 80th percentile of their
    distance to the median centre); ``noise_m``: per-axis odometry position noise (given, or
    estimated from second differences); ``off_axis_rms_m``: RMS of the platform displacements
    orthogonal to their main axis ``motion_axis`` (3,) (world ENU, unit);
    ``axis_gravity_angle_deg``: angle between that axis and the vertical (0–90).
    """

    n_frames: int
    n_displacements: int
    extent_m: float
    noise_m: float
    noise_source: str
    off_axis_rms_m: float
    motion_axis: np.ndarray
    axis_gravity_angle_deg: float
    min_displacement_m: float
    min_noise_ratio: float
    min_off_axis_ratio: float

    @property
    def scale_observable(self) -> bool:
        return self.extent_m >= self.min_displacement_m and self.extent_m >= self.min_noise_ratio * self.noise_m

    @property
    def rotation_observable(self) -> bool:
        """The displacements span two directions clearly above the noise."""
        return self.off_axis_rms_m >= self.min_off_axis_ratio * np.sqrt(2.0) * self.noise_m

    def describe(self) -> str:
        return (
            f"{self.n_frames} frames, extent {self.extent_m:.3f} m (need ≥ {self.min_displacement_m:.3f} m "
            f"and ≥ {self.min_noise_ratio:g} × noise {self.noise_m:.4f} m [{self.noise_source}]), "
            f"off-axis displacement RMS {self.off_axis_rms_m:.4f} m "
            f"(need ≥ {self.min_off_axis_ratio:g} × {np.sqrt(2.0) * self.noise_m:.4f} m), "
            f"motion axis {self.axis_gravity_angle_deg:.1f}° from vertical"
        )


@dataclass(frozen=True)
class ResidualReport:
    """Residuals ``r = ‖ΔC_p − s R ΔC_v‖`` (m) of a fit over the stacked displacements.

    Inliers are displacements with ``r ≤ inlier_threshold_m`` (the Cauchy width, where the weight
    falls to 1/2); ``rms_by_stride_m`` / ``median_by_stride_m`` map η → RMS / median.  Odometry
    noise alone leaves the same residual at every stride; a median growing with η beyond the
    kernel is drift or distortion that no similarity explains.
    """

    rms_m: float
    rms_inliers_m: float
    median_m: float
    max_m: float
    inlier_ratio: float
    inlier_threshold_m: float
    n_displacements: int
    rms_by_stride_m: dict[int, float]
    median_by_stride_m: dict[int, float]
    median_displacement_by_stride_m: dict[int, float]


@dataclass(frozen=True)
class ScaleFit:
    """Everything the scale stage found: the transform, the evidence, and what was left out.

    ``frame_mask`` (N,) marks the reconstruction entries that took part (registered and with
    odometry); ``association`` and ``time_offset`` are set by :func:`ground_scale`;
    ``gravity_check_deg`` is the angle between ``R g_v`` and the vertical (a cross-check of the
    attitudes when the rotation came from the displacements, ~0 when gravity resolved it);
    ``method`` names the estimator, ``iterations`` its IRLS iterations (0 for closed form);
    ``measured_axes`` (bool (3,)) the world axes whose odometry took part in the residuals.
    """

    sim: SimilarityTransform
    observability: Observability
    residuals: ResidualReport
    method: str
    iterations: int
    frame_mask: np.ndarray
    gravity_check_deg: float | None = None
    association: FrameAssociation | None = None
    time_offset: TimeOffsetEstimate | None = None
    measured_axes: np.ndarray | None = None

    def to_report(self) -> dict[str, Any]:
        """JSON-ready ``report.json`` ``scale`` section (DESIGN.md) plus the evidence behind it."""
        def f(x: float | None) -> float | None:
            return None if x is None or not np.isfinite(x) else float(x)

        obs = self.observability
        return {
            "s": float(self.sim.s),
            "R": self.sim.R.tolist(),
            "t": self.sim.t.tolist(),
            "residual_m": f(self.sim.residual_m),
            "observable": bool(self.sim.observable),
            "inlier_ratio": f(self.sim.inlier_ratio),
            "time_offset_s": f(self.sim.time_offset_s),
            "gravity_resolved": bool(self.sim.gravity_resolved),
            "gravity_check_deg": f(self.gravity_check_deg),
            "method": self.method,
            "measured_axes": None if self.measured_axes is None else
            [a for a, m in zip("xyz", self.measured_axes.tolist(), strict=True) if m],
            "frames_used": int(self.frame_mask.sum()),
            "frames_refused": [] if self.association is None else [
                {"position": i, "reason": r} for i, r in self.association.refused()
            ],
            "residuals": {
                "rms_m": f(self.residuals.rms_m), "rms_inliers_m": f(self.residuals.rms_inliers_m),
                "median_m": f(self.residuals.median_m), "max_m": f(self.residuals.max_m),
                "inlier_threshold_m": f(self.residuals.inlier_threshold_m),
                "rms_by_stride_m": {str(k): f(v) for k, v in self.residuals.rms_by_stride_m.items()},
                "median_by_stride_m": {str(k): f(v) for k, v in self.residuals.median_by_stride_m.items()},
                "median_displacement_by_stride_m": {
                    str(k): f(v) for k, v in self.residuals.median_displacement_by_stride_m.items()},
            },
            "time_offset": None if self.time_offset is None else {
                "offset_s": f(self.time_offset.offset_s), "residual_m": f(self.time_offset.residual_m),
                "residual_at_zero_m": f(self.time_offset.residual_at_zero_m),
                "at_bound": bool(self.time_offset.at_bound), "n_frames": int(self.time_offset.n_frames),
            },
            "observability": {
                "extent_m": f(obs.extent_m), "noise_m": f(obs.noise_m), "noise_source": obs.noise_source,
                "off_axis_rms_m": f(obs.off_axis_rms_m), "axis_gravity_angle_deg": f(obs.axis_gravity_angle_deg),
            },
        }


def _stride_labels(n: int, strides: Sequence[int]) -> np.ndarray:
    return np.concatenate([np.full(n - eta, eta) for eta in strides if 0 < eta < n] or [np.zeros(0, int)])


def estimate_noise_per_axis_m(centres: np.ndarray) -> np.ndarray:
    """Per-axis position noise (3,) (m) of a smooth path ``centres`` (N, 3) from second differences.

    For white noise σ, ``C[i+1] − 2C[i] + C[i−1]`` has per-axis std √6 σ; the median absolute
    value (× 1.4826) keeps turns and glitches from inflating it.  Zeros for N < 3.
    """
    c = np.asarray(centres, dtype=np.float64)
    if len(c) < 3:
        return np.zeros(c.shape[1] if c.ndim == 2 else 3)
    d2 = c[2:] - 2.0 * c[1:-1] + c[:-2]
    return np.asarray(1.4826 * np.median(np.abs(d2), axis=0) / np.sqrt(6.0))


def estimate_noise_m(centres: np.ndarray, axes: np.ndarray | None = None) -> float:
    """RMS over ``axes`` (bool (3,), default all) of :func:`estimate_noise_per_axis_m`."""
    per_axis = estimate_noise_per_axis_m(centres)
    if axes is not None:
        per_axis = per_axis[np.asarray(axes, bool)]
    return float(np.sqrt(np.mean(per_axis**2))) if per_axis.size else 0.0


def unmeasured_axes(centres: np.ndarray) -> np.ndarray:
    """Axes (bool (3,)) the odometry ``centres`` (N, 3) does not measure: only the altitude can be
    one, when it is constant to within :data:`NOISE_FLOOR_M` while the horizontal noise is above
    that floor and far larger (e.g. a GPS track with a flattened altitude).  Noise-free odometry
    never qualifies: there a constant altitude is a level flight, not a missing measurement."""
    out = np.zeros(3, bool)
    c = np.asarray(centres, dtype=np.float64)
    if len(c) < 3:
        return out
    noise = estimate_noise_per_axis_m(c)
    h_noise = float(noise[:2].max())
    out[2] = bool(np.ptp(c[:, 2]) < NOISE_FLOOR_M and h_noise >= NOISE_FLOOR_M
                  and noise[2] < UNMEASURED_NOISE_RATIO * h_noise)
    return out


def kernel_width_m(noise_m: float, n_axes: int, factor: float, min_m: float = 0.1) -> float:
    """Cauchy width (m) for displacement residuals: ``factor`` × the RMS norm √(2 n_axes) σ that
    per-axis position noise σ leaves on a displacement, at least ``min_m`` (the reconstruction's
    own noise, which smooth EKF odometry does not show)."""
    return float(max(factor * np.sqrt(2.0 * n_axes) * max(float(noise_m), NOISE_FLOOR_M), min_m))


def check_observability(
    C_p: np.ndarray,
    strides: Sequence[int],
    *,
    min_displacement_m: float,
    min_noise_ratio: float,
    noise_m: float | None = None,
    noise_source: str = "given",
    min_off_axis_ratio: float = MIN_OFF_AXIS_RATIO,
) -> Observability:
    """Observability figures of platform centres ``C_p`` (N, 3) (world ENU m); never raises."""
    C_p = np.asarray(C_p, dtype=np.float64)
    dp = stacked_displacements(C_p, strides)
    if noise_m is None:
        noise, source = estimate_noise_m(C_p), "second differences"
    else:
        noise, source = float(noise_m), noise_source
    noise = max(noise, NOISE_FLOOR_M)
    if len(C_p):
        dist = np.linalg.norm(C_p - np.median(C_p, axis=0), axis=1)
        extent = 2.0 * float(np.percentile(dist, 80))
    else:
        extent = 0.0
    if len(dp):
        _, sv, Vt = np.linalg.svd(dp, full_matrices=False)
        axis = Vt[0]
        off_rms = float(np.sqrt(np.sum(sv[1:] ** 2) / len(dp)))
    else:
        axis, off_rms = np.array([1.0, 0.0, 0.0]), 0.0
    angle = float(np.degrees(np.arccos(np.clip(abs(axis @ _UP), 0.0, 1.0))))
    return Observability(
        n_frames=len(C_p), n_displacements=len(dp), extent_m=extent, noise_m=noise, noise_source=source,
        off_axis_rms_m=off_rms, motion_axis=axis, axis_gravity_angle_deg=angle,
        min_displacement_m=float(min_displacement_m), min_noise_ratio=float(min_noise_ratio),
        min_off_axis_ratio=float(min_off_axis_ratio),
    )


def residual_report(
    sim: SimilarityTransform, C_v: np.ndarray, C_p: np.ndarray, strides: Sequence[int], inlier_threshold_m: float,
    measured: np.ndarray | None = None,
) -> ResidualReport:
    """Residuals of ``sim``'s (s, R) on the stacked displacements of ``C_v``/``C_p`` (N, 3), over the
    ``measured`` axes (bool (3,), default all)."""
    dv, dp = stacked_displacements(C_v, strides), stacked_displacements(C_p, strides)
    axes = np.ones(3, bool) if measured is None else np.asarray(measured, bool)
    r = np.linalg.norm((dp - sim.s * dv @ sim.R.T)[:, axes], axis=1)
    if len(r) == 0:
        raise InputError("residual report: no displacements (need at least 2 frames)")
    labels = _stride_labels(len(C_v), strides)
    inl = r <= inlier_threshold_m
    return ResidualReport(
        rms_m=float(np.sqrt(np.mean(r**2))),
        rms_inliers_m=float(np.sqrt(np.mean(r[inl] ** 2))) if inl.any() else float("nan"),
        median_m=float(np.median(r)),
        max_m=float(r.max()),
        inlier_ratio=float(inl.mean()),
        inlier_threshold_m=float(inlier_threshold_m),
        n_displacements=len(r),
        rms_by_stride_m={int(eta): float(np.sqrt(np.mean(r[labels == eta] ** 2))) for eta in np.unique(labels)},
        median_by_stride_m={int(eta): float(np.median(r[labels == eta])) for eta in np.unique(labels)},
        median_displacement_by_stride_m={
            int(eta): float(np.median(np.linalg.norm(dp[labels == eta][:, axes], axis=1)))
            for eta in np.unique(labels)
        },
    )


def _gravity_in_recon(R_v: np.ndarray, R_p: np.ndarray) -> tuple[np.ndarray, float]:
    """World-up direction expressed in the reconstruction frame, and its spread (deg).

    Frame i's camera sees world up as ``R_p,iᵀ e_z``; the same camera in the reconstruction has
    rotation ``R_v,i``, so recon-frame up is ``R_v,i R_p,iᵀ e_z``.  Averaged over frames.
    """
    g = np.einsum("nij,nkj,k->ni", R_v, R_p, _UP)
    mean = g.mean(axis=0)
    norm = np.linalg.norm(mean)
    if norm < 1e-9:
        raise ScaleUnobservable("gravity direction in the reconstruction is undefined (attitudes disagree)")
    mean = mean / norm
    spread = float(np.degrees(np.sqrt(np.mean(np.arccos(np.clip(g @ mean, -1.0, 1.0)) ** 2))))
    return mean, spread


def _solve(dv: np.ndarray, dp: np.ndarray, w: np.ndarray, g_v: np.ndarray | None) -> tuple[float, np.ndarray]:
    """Weighted (s, R); with ``g_v`` the rotation also maps recon-up ``g_v`` onto world up."""
    if g_v is None:
        return umeyama_vectors(dv, dp, w)
    H = (dp * w[:, None]).T @ dv
    lam = np.sqrt(float(w @ np.sum(dp**2, axis=1)) * float(w @ np.sum(dv**2, axis=1)))
    R, _ = kabsch_rotation(H + lam * np.outer(_UP, g_v))
    s = float(w @ np.einsum("ij,ij->i", dp, dv @ R.T)) / float(w @ np.sum(dv**2, axis=1))
    return s, R


def _ransac_start(
    dv: np.ndarray, dp: np.ndarray, c: float, rng: np.random.Generator, n_hyp: int = 256, n_score: int = 2000
) -> tuple[float, np.ndarray] | None:
    """Best (s, R) over minimal two-displacement hypotheses, scored by the Cauchy loss."""
    m = len(dv)
    i, j = rng.integers(0, m, n_hyp), rng.integers(0, m, n_hyp)
    a1, a2, b1, b2 = dv[i], dv[j], dp[i], dp[j]
    H = np.einsum("hi,hj->hij", b1, a1) + np.einsum("hi,hj->hij", b2, a2)
    R, d = kabsch_rotation(H)
    na = np.sum(a1**2, axis=1) + np.sum(a2**2, axis=1)
    s = d.sum(axis=1) / np.where(na > 0, na, np.inf)
    sin_b = np.linalg.norm(np.cross(b1, b2), axis=1) / np.maximum(
        np.linalg.norm(b1, axis=1) * np.linalg.norm(b2, axis=1), 1e-300
    )
    good = (sin_b > 0.1) & (s > 0) & np.isfinite(s)
    if not good.any():
        return None
    R, s = R[good], s[good]
    sub = rng.choice(m, size=min(m, n_score), replace=False)
    pred = s[:, None, None] * np.einsum("hij,nj->hni", R, dv[sub])
    cost = np.log1p(np.sum((dp[sub][None] - pred) ** 2, axis=2) / c**2).sum(axis=1)
    k = int(np.argmin(cost))
    return float(s[k]), R[k]


def _tilt_to_up(g_v: np.ndarray) -> np.ndarray:
    """The smallest rotation (3, 3) taking the unit vector ``g_v`` onto world up."""
    axis = np.cross(g_v, _UP)
    sin, cos = float(np.linalg.norm(axis)), float(g_v @ _UP)
    if sin < 1e-12:
        return np.eye(3) if cos > 0 else np.diag([1.0, -1.0, -1.0])
    k = axis / sin
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + sin * Kx + (1.0 - cos) * Kx @ Kx


def _solve_planar(u: np.ndarray, dp: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    """Weighted 2-D similarity (s, yaw) with ``dp ≈ s Rz(yaw) u`` on horizontal vectors (M, 2)."""
    A, B = u[:, 0] + 1j * u[:, 1], dp[:, 0] + 1j * dp[:, 1]
    z = np.sum(w * np.conj(A) * B) / max(float(np.sum(w * np.abs(A) ** 2)), 1e-300)
    return float(abs(z)), float(np.angle(z))


def _ransac_planar(
    u: np.ndarray, dp: np.ndarray, c: float, rng: np.random.Generator, n_hyp: int = 256, n_score: int = 2000
) -> tuple[float, float] | None:
    """Best (s, yaw) over one-displacement hypotheses (a 2-D vector fixes both), Cauchy-scored."""
    A, B = u[:, 0] + 1j * u[:, 1], dp[:, 0] + 1j * dp[:, 1]
    i = rng.integers(0, len(A), n_hyp)
    ok = (np.abs(A[i]) > 0) & (np.abs(B[i]) > 0)
    if not ok.any():
        return None
    z = B[i[ok]] / A[i[ok]]
    sub = rng.choice(len(A), size=min(len(A), n_score), replace=False)
    cost = np.log1p(np.abs(B[sub][None] - z[:, None] * A[sub][None]) ** 2 / c**2).sum(axis=1)
    k = int(np.argmin(cost))
    return float(abs(z[k])), float(np.angle(z[k]))


def _rz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def fit_relative_sim3(
    C_v: np.ndarray,
    C_p: np.ndarray,
    *,
    strides: Sequence[int] = (1, 2, 4, 8),
    robust: bool = False,
    robust_scale_m: float | None = None,
    kernel_noise_factor: float = 2.0,
    min_kernel_m: float = 0.25,
    min_displacement_m: float = 2.0,
    min_noise_ratio: float = 10.0,
    noise_m: float | None = None,
    noise_source: str = "given",
    measured: np.ndarray | None = None,
    R_v: np.ndarray | None = None,
    R_p: np.ndarray | None = None,
    resolve_with_gravity: bool = True,
    anchor: Literal["first", "median"] | None = None,
    min_off_axis_ratio: float = MIN_OFF_AXIS_RATIO,
    min_inlier_ratio: float = 0.5,
    min_inliers: int = 12,
    max_residual_ratio: float = 0.25,
    max_gravity_check_deg: float = 10.0,
    max_iterations: int = 100,
    seed: int = 0,
) -> ScaleFit:
    """Sim(3) with ``C_p ≈ s R C_v + t`` from reconstruction/platform centres (N, 3), in order.

    ``C_v`` reconstruction camera centres (any scale), ``C_p`` platform camera centres (world ENU
    m) of the same frames.  ``R_v``/``R_p`` (N, 3, 3) camera-to-world rotations of the same
    frames in each frame; they resolve parallel motion and an unmeasured altitude with gravity.
    ``measured`` (bool (3,), default all) names the world axes the odometry measures; only z may
    be unmeasured.  ``robust_scale_m`` None sizes the Cauchy kernel (and inlier threshold) from
    ``noise_m`` (:func:`kernel_width_m`).  ``anchor`` picks the translation: ``"first"`` (the
    paper, default of the plain fit) or ``"median"`` of the per-frame translations (default of
    the robust fit).  Raises :class:`ScaleUnobservable` when the motion does not determine the
    transform and :class:`ScaleInconsistent` when the fit fails the quality guard.
    """
    C_v = np.asarray(C_v, dtype=np.float64)
    C_p = np.asarray(C_p, dtype=np.float64)
    if C_v.ndim != 2 or C_v.shape[1] != 3 or C_v.shape != C_p.shape:
        raise InputError(f"camera centres must be two (N, 3) arrays of one shape, got {C_v.shape}, {C_p.shape}")
    if not (np.all(np.isfinite(C_v)) and np.all(np.isfinite(C_p))):
        raise InputError("camera centres contain NaN or inf (refused frames must be left out)")
    if robust_scale_m is not None and not robust_scale_m > 0:
        raise InputError(f"robust_scale_m must be positive, got {robust_scale_m}")
    axes = np.ones(3, bool) if measured is None else np.asarray(measured, bool).reshape(3)
    if not axes[:2].all():
        raise ScaleUnobservable(f"the odometry does not measure a horizontal axis (measured x, y, z: {axes.tolist()})")
    planar = not axes[2]
    n = len(C_v)
    if n < 3:
        raise ScaleUnobservable(f"only {n} frames with a reconstruction pose and odometry (need at least 3)")
    if noise_m is None:
        noise_m, noise_source = estimate_noise_m(C_p, axes), "second differences"
    obs = check_observability(
        C_p, strides, min_displacement_m=min_displacement_m, min_noise_ratio=min_noise_ratio,
        noise_m=noise_m, noise_source=noise_source, min_off_axis_ratio=min_off_axis_ratio,
    )
    if not obs.scale_observable:
        raise ScaleUnobservable(f"platform motion too small to fix the scale (hover?): {obs.describe()}")
    dv, dp = stacked_displacements(C_v, strides), stacked_displacements(C_p, strides)
    recon_motion = float(np.max(np.linalg.norm(dv, axis=1)))
    if recon_motion <= 1e-12 * max(1.0, float(np.max(np.abs(C_v)))):
        raise ScaleUnobservable(f"reconstruction camera centres do not move (largest displacement {recon_motion:.3g})")
    c = float(robust_scale_m) if robust_scale_m is not None else kernel_width_m(
        obs.noise_m, int(axes.sum()), kernel_noise_factor, min_kernel_m)

    have_att = R_v is not None and R_p is not None
    g_v: np.ndarray | None = None
    gravity_spread = None
    if have_att:
        R_v = np.asarray(R_v, dtype=np.float64)
        R_p = np.asarray(R_p, dtype=np.float64)
        if R_v.shape != (n, 3, 3) or R_p.shape != (n, 3, 3):
            raise InputError(f"attitudes must be ({n}, 3, 3), got {R_v.shape} and {R_p.shape}")
    if planar:
        if not resolve_with_gravity or not have_att:
            why = "gravity resolution disabled" if not resolve_with_gravity else "no attitudes given"
            raise ScaleUnobservable(
                f"the odometry does not measure altitude and the tilt cannot come from gravity ({why}): "
                f"{obs.describe()}"
            )
        g_v, gravity_spread = _gravity_in_recon(R_v, R_p)  # type: ignore[arg-type]
        log.info("odometry altitude unmeasured: tilt from gravity (attitude spread %.2f deg), scale and "
                 "heading from the horizontal displacements", gravity_spread)
    elif not obs.rotation_observable:
        if not resolve_with_gravity or not have_att:
            why = "gravity resolution disabled" if not resolve_with_gravity else "no attitudes given"
            raise ScaleUnobservable(
                f"all displacements are parallel, rotation about the motion axis is free ({why}): {obs.describe()}"
            )
        if obs.axis_gravity_angle_deg < MIN_AXIS_GRAVITY_ANGLE_DEG:
            raise ScaleUnobservable(
                f"all displacements are parallel and the motion axis is within {MIN_AXIS_GRAVITY_ANGLE_DEG:g}° of "
                f"vertical, so gravity cannot fix the rotation about it: {obs.describe()}"
            )
        g_v, gravity_spread = _gravity_in_recon(R_v, R_p)  # type: ignore[arg-type]
        log.warning(
            "displacements are parallel; rotation about the motion axis taken from gravity "
            "(attitude spread %.2f deg): %s", gravity_spread, obs.describe(),
        )

    if planar:
        R_tilt = _tilt_to_up(g_v)  # type: ignore[arg-type]
        u, dp2 = (dv @ R_tilt.T)[:, :2], dp[:, :2]

        def solve(w: np.ndarray) -> tuple[float, np.ndarray]:
            sc, yaw = _solve_planar(u, dp2, w)
            return sc, _rz(yaw) @ R_tilt
    else:
        def solve(w: np.ndarray) -> tuple[float, np.ndarray]:
            return _solve(dv, dp, w, g_v)

    s, R = solve(np.ones(len(dv)))
    iterations, method = 0, "umeyama" if g_v is None else "umeyama+gravity"
    if planar:
        method = "planar-umeyama+gravity"
    if robust:
        rng = np.random.default_rng(seed)
        if planar:
            start_p = _ransac_planar(u, dp2, c, rng)
            if start_p is not None:
                s, R = start_p[0], _rz(start_p[1]) @ R_tilt
        elif g_v is None:
            start = _ransac_start(dv, dp, c, rng)
            if start is not None:
                s, R = start
        for iterations in range(1, max_iterations + 1):  # noqa: B007 - the count is reported
            r2 = np.sum(((dp - s * dv @ R.T)[:, axes]) ** 2, axis=1)
            w = 1.0 / (1.0 + r2 / c**2)
            s_new, R_new = solve(w)
            done = abs(s_new - s) <= 1e-13 * abs(s) and np.max(np.abs(R_new - R)) <= 1e-13
            s, R = s_new, R_new
            if done:
                break
        method = ("ransac+" if g_v is None or planar else "") + ("planar-" if planar else "") + "irls-cauchy" + (
            "+gravity" if g_v is not None else "")
    if not (np.isfinite(s) and s > 0):
        raise ScaleUnobservable(f"fitted scale {s!r} is not positive; the motions disagree: {obs.describe()}")

    anchor = anchor or ("median" if robust else "first")
    if anchor == "first":
        t = C_p[0] - s * R @ C_v[0]
    elif anchor == "median":
        t = np.median(C_p - s * C_v @ R.T, axis=0)
    else:
        raise InputError(f"anchor must be 'first' or 'median', got {anchor!r}")

    provisional = SimilarityTransform(s=s, R=R, t=t)
    report = residual_report(provisional, C_v, C_p, strides, c, axes)
    gravity_check = None
    if have_att:
        gv, _ = _gravity_in_recon(R_v, R_p) if g_v is None else (g_v, gravity_spread)  # type: ignore[arg-type]
        gravity_check = float(np.degrees(np.arccos(np.clip((R @ gv) @ _UP, -1.0, 1.0))))
    _check_quality(report, float(np.sqrt(np.mean(np.sum(dp[:, axes] ** 2, axis=1)))),
                   gravity_check if g_v is None else gravity_spread, g_v is not None, obs,
                   min_inlier_ratio=min_inlier_ratio, min_inliers=min_inliers,
                   max_residual_ratio=max_residual_ratio, max_gravity_check_deg=max_gravity_check_deg)
    sim = SimilarityTransform(
        s=float(s), R=R, t=t,
        residual_m=report.rms_inliers_m if robust else report.rms_m,
        inlier_ratio=report.inlier_ratio,
        observable=True,
        gravity_resolved=g_v is not None,
    )
    return ScaleFit(sim, obs, report, method, iterations, np.ones(n, bool), gravity_check, measured_axes=axes)


def _check_quality(
    report: ResidualReport, displacement_rms_m: float, gravity_deg: float | None, gravity_resolved: bool,
    obs: Observability, *, min_inlier_ratio: float, min_inliers: int, max_residual_ratio: float,
    max_gravity_check_deg: float,
) -> None:
    """Raise :class:`ScaleInconsistent` naming every failed criterion of a finished fit.

    ``gravity_deg`` is the gravity check (fitted R against the attitudes) or, when gravity fixed
    the rotation, the attitudes' own spread; ``None`` without attitudes (not checked).
    """
    n_in = int(round(report.inlier_ratio * report.n_displacements))
    ratio = report.rms_inliers_m / displacement_rms_m if n_in and displacement_rms_m > 0 else float("inf")
    failed = []
    if report.inlier_ratio < min_inlier_ratio:
        failed.append(f"inlier ratio {report.inlier_ratio:.3f} < {min_inlier_ratio:g}")
    if n_in < min_inliers:
        failed.append(f"{n_in} inlier displacements < {min_inliers}")
    if not ratio <= max_residual_ratio:
        failed.append(f"inlier residual RMS {report.rms_inliers_m:.3g} m is {ratio:.3f} of the displacement RMS "
                      f"{displacement_rms_m:.3g} m (> {max_residual_ratio:g})")
    for eta, med in report.median_by_stride_m.items():
        moved = report.median_displacement_by_stride_m[eta]
        if med > report.inlier_threshold_m and med > MAX_STRIDE_DISTORTION * moved:
            failed.append(
                f"median residual at stride {eta} is {med:.3g} m, beyond the noise kernel "
                f"{report.inlier_threshold_m:.3g} m and {100 * med / moved:.0f} % of its median displacement "
                f"{moved:.3g} m (> {100 * MAX_STRIDE_DISTORTION:g} %; medians by stride: "
                + ", ".join(f"{k}: {v:.3g}" for k, v in report.median_by_stride_m.items()) + " m)")
            break
    if gravity_deg is not None and gravity_deg > max_gravity_check_deg:
        what = "attitude spread about gravity" if gravity_resolved else "gravity check"
        failed.append(f"{what} {gravity_deg:.1f}° > {max_gravity_check_deg:g}°")
    if failed:
        raise ScaleInconsistent(
            "reconstruction and odometry disagree beyond the odometry noise: " + "; ".join(failed)
            + f" (kernel {report.inlier_threshold_m:.3g} m, all-displacement RMS {report.rms_m:.3g} m over "
            f"{report.n_displacements}; {obs.describe()})"
        )


def ground_scale(
    recon: Reconstruction,
    frame_t: np.ndarray,
    odometry: Odometry,
    camera: CameraModel,
    *,
    scale: ScaleConfig | None = None,
    capture: CaptureConfig | None = None,
    noise_m: float | None = None,
) -> ScaleFit:
    """Sim(3) from ``recon`` (any scale) to world ENU metres using the platform's odometry.

    ``frame_t`` (N,) capture time of each reconstruction entry (frame clock, s).  Only entries
    that are ``recon.registered`` and associable with odometry (``capture.max_odometry_gap_s``)
    take part; the returned :class:`ScaleFit` says which and why the others did not.  With
    ``scale.estimate_time_offset`` a constant clock offset is searched first and reported in
    ``sim.time_offset_s``.  ``noise_m`` (per-axis odometry position noise, m) defaults to an
    estimate from the odometry samples spanning the used frames.
    """
    scale = scale or ScaleConfig.model_validate({})
    capture = capture or CaptureConfig.model_validate({})
    frame_t = np.asarray(frame_t, dtype=np.float64)
    if frame_t.shape != (len(recon.T_wc),):
        raise InputError(f"frame_t must hold one time per recon entry ({len(recon.T_wc)}), got {frame_t.shape}")
    registered = np.asarray(recon.registered, bool)
    offset_est = None
    offset = 0.0
    if scale.estimate_time_offset:
        offset_est = estimate_time_offset(
            frame_t, recon.camera_centres, odometry, camera, max_offset_s=scale.max_time_offset_s,
            max_gap_s=capture.max_odometry_gap_s, strides=scale.strides, mask=registered,
        )
        offset = offset_est.offset_s
        log.info("time offset %.4f s (residual %.4f m, %.4f m at 0)", offset, offset_est.residual_m,
                 offset_est.residual_at_zero_m)
        if offset_est.at_bound:
            log.warning("time offset %.3f s is at the edge of the ±%.3f s search range; the true offset "
                        "may lie outside it", offset, scale.max_time_offset_s)
    assoc = associate(frame_t, odometry, camera, max_gap_s=capture.max_odometry_gap_s, time_offset_s=offset)
    use = registered & assoc.valid
    if use.sum() < 3:
        raise ScaleUnobservable(
            f"only {int(use.sum())} of {len(use)} frames are registered and have odometry "
            f"({int(registered.sum())} registered, {assoc.n_valid} associated; need at least 3)"
        )
    # Odometry samples spanning the used frames: denser than frames, so true accelerations bias
    # the noise estimate less; they also tell which axes the odometry does not measure.
    t_used = assoc.t_odometry[use]
    k = np.searchsorted(odometry.t, [t_used.min(), t_used.max()])
    samples = odometry.position_enu_m[max(k[0] - 1, 0): k[1] + 1]
    measured = ~unmeasured_axes(samples)
    noise_source = "given"
    if noise_m is None:
        noise_source = "odometry second differences"
        noise_m = estimate_noise_m(samples, measured)
    fit = fit_relative_sim3(
        recon.T_wc[use, :3, 3], assoc.T_world_camera[use, :3, 3],
        strides=scale.strides, robust=scale.robust, robust_scale_m=scale.robust_scale_m,
        kernel_noise_factor=scale.kernel_noise_factor, min_kernel_m=scale.min_kernel_m,
        min_displacement_m=scale.min_displacement_m, min_noise_ratio=scale.min_noise_ratio, noise_m=noise_m,
        noise_source=noise_source, measured=measured,
        R_v=recon.T_wc[use, :3, :3], R_p=assoc.T_world_camera[use, :3, :3],
        min_inlier_ratio=scale.min_inlier_ratio, min_inliers=scale.min_inliers,
        max_residual_ratio=scale.max_residual_ratio, max_gravity_check_deg=scale.max_gravity_check_deg,
    )
    return replace(
        fit, sim=replace(fit.sim, time_offset_s=float(offset)), frame_mask=use,
        association=assoc, time_offset=offset_est,
    )


def apply_to_reconstruction(recon: Reconstruction, sim: SimilarityTransform) -> Reconstruction:
    """``recon`` in world ENU metres: poses R' = R R_wc, t' = s R t_wc + t; depth × s; ``metric``.

    Every entry's pose is mapped (unregistered ones stay meaningless); depth is along the optical
    axis so it scales by ``s``; confidences and intrinsics are unchanged.
    """
    if not (np.isfinite(sim.s) and sim.s > 0):
        raise InputError(f"similarity scale must be positive and finite, got {sim.s}")
    return replace(
        recon,
        T_wc=sim.apply_poses(recon.T_wc),
        depth=(recon.depth * np.float32(sim.s)).astype(recon.depth.dtype, copy=False),
        metric=True,
    )
