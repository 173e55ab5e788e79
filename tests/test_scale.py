"""Metric grounding: association, time offset, Sim(3) from relative motion, robustness, guards."""

from __future__ import annotations

import json

import numpy as np
import pytest
from motion_synth import camera, corrupt_odometry, make_flight, random_sim, reconstruction_from
from scipy.spatial.transform import Rotation

from perception.association import associate, estimate_time_offset, stacked_displacements
from perception.config import CaptureConfig, ScaleConfig
from perception.errors import InputError, ScaleUnobservable
from perception.scale import apply_to_reconstruction, estimate_noise_m, fit_relative_sim3, ground_scale
from perception.sim3 import umeyama, umeyama_vectors
from perception.types import Odometry


def _rot_err_deg(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(A.T @ B).magnitude()))


def _setup(kind: str = "lawnmower", seed: int = 0, **kw):
    flight = make_flight(kind, seed=seed, **kw)
    sim = random_sim(seed)
    return flight, sim, reconstruction_from(flight.T_wc_true, sim)


def _shift_clock(odo: Odometry, dt: float) -> Odometry:
    return Odometry(odo.t + dt, odo.position_enu_m, odo.quat_wxyz, odo.velocity_enu_m_s)


# --- Umeyama core -------------------------------------------------------------------------------

def test_umeyama_points_and_vectors_recover_known_similarity():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(50, 3))
    sim = random_sim(3)
    y = sim.apply_points(x)
    s, R, t = umeyama(x, y)
    assert s == pytest.approx(sim.s, rel=1e-12) and np.allclose(R, sim.R, atol=1e-12) and np.allclose(t, sim.t, atol=1e-9)
    s2, R2 = umeyama_vectors(x, sim.s * x @ sim.R.T)
    assert s2 == pytest.approx(sim.s, rel=1e-12) and np.allclose(R2, sim.R, atol=1e-12)
    assert np.linalg.det(R2) == pytest.approx(1.0)


def test_umeyama_rejects_bad_input():
    with pytest.raises(InputError, match="no spread"):
        umeyama(np.ones((5, 3)), np.ones((5, 3)))
    with pytest.raises(InputError, match="same shape"):
        umeyama(np.zeros((5, 3)), np.zeros((4, 3)))
    with pytest.raises(InputError, match="weights"):
        umeyama_vectors(np.eye(3), np.eye(3), weights=np.array([1.0, -1.0, 1.0]))


# --- association --------------------------------------------------------------------------------

def test_association_matches_interpolated_camera_poses():
    flight = make_flight("lawnmower", seed=1)
    a = associate(flight.frame_t, flight.odometry, camera(), max_gap_s=0.5)
    assert a.valid.all() and a.n_valid == len(flight.frame_t) and a.refused() == []
    assert np.allclose(a.T_world_camera, flight.T_wc_true, atol=1e-12)
    assert np.all(a.gap_s <= 0.05 + 1e-12)


def test_association_refuses_frames_beyond_gap_with_reasons():
    flight = make_flight("lawnmower", seed=1)
    odo = flight.odometry
    keep = (odo.t < 10.0) | (odo.t > 13.0)  # a 3 s odometry dropout
    holed = Odometry(odo.t[keep], odo.position_enu_m[keep], odo.quat_wxyz[keep], odo.velocity_enu_m_s[keep])
    frame_t = np.concatenate([flight.frame_t, [-1.0, odo.t[-1] + 3.0]])
    a = associate(frame_t, holed, camera(), max_gap_s=CaptureConfig().max_odometry_gap_s)
    brute_gap = np.abs(frame_t[:, None] - holed.t[None, :]).min(axis=1)  # independent of searchsorted
    in_hole = brute_gap > 0.5
    in_hole[-2:] = False
    assert in_hole.sum() >= 3
    assert np.allclose(a.gap_s[:-2], brute_gap[:-2])
    expected_valid = ~in_hole
    expected_valid[-2:] = False
    assert np.array_equal(a.valid, expected_valid)
    assert np.all(np.isnan(a.T_world_camera[~a.valid]))
    assert all("nearest odometry sample" in a.reasons[i] for i in np.flatnonzero(in_hole))
    assert "outside the odometry span" in a.reasons[-1] and "outside" in a.reasons[-2]
    assert [i for i, _ in a.refused()] == list(np.flatnonzero(~expected_valid))
    # frames just inside the gap threshold stay valid
    near = (brute_gap > 0.2) & (brute_gap <= 0.5)
    assert a.valid[near].all() and near.any()


def test_ground_scale_uses_only_registered_and_associated_frames():
    flight, sim, recon = _setup(seed=2)
    registered = np.ones(len(flight.frame_t), bool)
    registered[5:9] = False
    bad = recon.T_wc.copy()
    bad[5:9, :3, 3] = 1e6  # garbage poses of unregistered frames must not matter
    from dataclasses import replace

    recon = replace(recon, T_wc=bad, registered=registered)
    odo = flight.odometry
    keep = (odo.t < 30.0) | (odo.t > 32.0)
    holed = Odometry(odo.t[keep], odo.position_enu_m[keep], odo.quat_wxyz[keep], odo.velocity_enu_m_s[keep])
    fit = ground_scale(recon, flight.frame_t, holed, camera(), scale=ScaleConfig(robust=False))
    assert np.array_equal(fit.frame_mask, registered & fit.association.valid)
    assert (~fit.association.valid).sum() >= 1
    use = fit.frame_mask
    direct = fit_relative_sim3(
        recon.T_wc[use, :3, 3], fit.association.T_world_camera[use, :3, 3],
        R_v=recon.T_wc[use, :3, :3], R_p=fit.association.T_world_camera[use, :3, :3],
    )
    assert fit.sim.s == direct.sim.s and np.array_equal(fit.sim.R, direct.sim.R)
    # frames near the dropout are interpolated across it (still within the gap rule): small error only
    assert fit.sim.s == pytest.approx(sim.s, rel=2e-3)
    report = fit.to_report()
    json.dumps(report, allow_nan=False)  # report.json-ready: no NaN, plain types
    assert report["frames_used"] == int(fit.frame_mask.sum()) and len(report["frames_refused"]) >= 1


# --- Sim(3) from relative motion ----------------------------------------------------------------

@pytest.mark.parametrize("robust", [False, True])
def test_known_sim3_recovered_noise_free(robust):
    flight, sim, recon = _setup(seed=4)
    fit = ground_scale(recon, flight.frame_t, flight.odometry, camera(), scale=ScaleConfig(robust=robust))
    assert fit.sim.s == pytest.approx(sim.s, rel=1e-9)
    assert np.allclose(fit.sim.R, sim.R, atol=1e-9)
    assert np.allclose(fit.sim.t, sim.t, atol=1e-9 * max(1.0, np.abs(sim.t).max()))
    assert fit.sim.residual_m < 1e-9 and fit.sim.inlier_ratio == 1.0 and not fit.sim.gravity_resolved
    assert fit.gravity_check_deg < 1e-6
    metric = apply_to_reconstruction(recon, fit.sim)
    assert metric.metric and np.allclose(metric.T_wc, flight.T_wc_true, atol=1e-8)
    assert np.allclose(metric.depth, recon.depth * sim.s, rtol=1e-6)
    assert np.array_equal(metric.depth_conf, recon.depth_conf) and metric.depth.dtype == recon.depth.dtype


def test_paper_translation_anchor_is_first_camera():
    flight, sim, recon = _setup(seed=5)
    odo = corrupt_odometry(flight.odometry, noise_m=0.05, seed=5)
    a = associate(flight.frame_t, odo, camera(), max_gap_s=0.5)
    fit = fit_relative_sim3(recon.camera_centres, a.camera_centres, robust=False)
    assert np.allclose(fit.sim.t, a.camera_centres[0] - fit.sim.s * fit.sim.R @ recon.camera_centres[0])
    dv = stacked_displacements(recon.camera_centres, (1, 2, 4, 8))
    dp = stacked_displacements(a.camera_centres, (1, 2, 4, 8))
    assert len(dv) == 79 + 78 + 76 + 72
    rms = np.sqrt(np.mean(np.sum((dp - fit.sim.s * dv @ fit.sim.R.T) ** 2, axis=1)))
    assert fit.sim.residual_m == pytest.approx(rms) and fit.residuals.rms_m == pytest.approx(rms)
    assert set(fit.residuals.rms_by_stride_m) == {1, 2, 4, 8}


@pytest.mark.parametrize("seed", range(5))
def test_scale_error_below_one_percent_with_5cm_noise(seed):
    flight, sim, recon = _setup(seed=seed)
    assert np.sum(np.linalg.norm(np.diff(flight.T_wc_true[:, :3, 3], axis=0), axis=1)) >= 10.0
    odo = corrupt_odometry(flight.odometry, noise_m=0.05, seed=100 + seed)
    for robust in (False, True):
        fit = ground_scale(recon, flight.frame_t, odo, camera(), scale=ScaleConfig(robust=robust))
        assert abs(fit.sim.s / sim.s - 1.0) < 0.01
        assert _rot_err_deg(fit.sim.R, sim.R) < 1.5
        assert 0.03 < fit.sim.residual_m < 0.3  # ~√2·5 cm per axis, i.e. ~0.12 m per displacement


def test_robust_resists_glitches_while_plain_degrades():
    plain_err, robust_err, plain_res, robust_res = [], [], [], []
    for seed in range(6):
        flight, sim, recon = _setup(seed=seed)
        odo = corrupt_odometry(flight.odometry, noise_m=0.05, glitch_fraction=0.10, glitch_m=2.0, seed=seed)
        p = ground_scale(recon, flight.frame_t, odo, camera(), scale=ScaleConfig(robust=False))
        r = ground_scale(recon, flight.frame_t, odo, camera(), scale=ScaleConfig(robust=True))
        plain_err.append(abs(p.sim.s / sim.s - 1.0))
        robust_err.append(abs(r.sim.s / sim.s - 1.0))
        plain_res.append(p.residuals.rms_m)
        robust_res.append(r.residuals.rms_inliers_m)
        assert r.method == "ransac+irls-cauchy" and r.iterations >= 1
        assert 0.5 < r.sim.inlier_ratio < 0.95  # the glitches are seen as outliers
    assert max(robust_err) < 0.01
    assert max(plain_err) > 0.01  # the plain fit breaks the 1 % bound the robust one keeps
    assert np.mean(plain_err) > 2.0 * np.mean(robust_err)
    assert min(plain_res) > 3.0 * max(robust_res)


def test_time_offset_estimate_recovers_known_offset():
    flight, sim, recon = _setup(seed=3)
    for true_offset in (-0.17, 0.23):
        odo = _shift_clock(flight.odometry, true_offset)  # t_odometry = t_frame + offset
        est = estimate_time_offset(flight.frame_t, recon.camera_centres, odo, camera(), max_offset_s=0.5, max_gap_s=0.5)
        assert est.offset_s == pytest.approx(true_offset, abs=1e-3)
        assert est.residual_m < 1e-3 < est.residual_at_zero_m and not est.at_bound
        noisy = corrupt_odometry(odo, noise_m=0.02, seed=7)
        est = estimate_time_offset(flight.frame_t, recon.camera_centres, noisy, camera(), max_offset_s=0.5, max_gap_s=0.5)
        assert est.offset_s == pytest.approx(true_offset, abs=0.01)
    fit = ground_scale(recon, flight.frame_t, odo, camera(), scale=ScaleConfig(estimate_time_offset=True))
    assert fit.sim.time_offset_s == pytest.approx(0.23, abs=1e-3) and fit.time_offset is not None
    assert fit.sim.s == pytest.approx(sim.s, rel=1e-6)
    assert fit.to_report()["time_offset_s"] == pytest.approx(0.23, abs=1e-3)


# --- observability guard ------------------------------------------------------------------------

@pytest.mark.parametrize("noise", [0.0, 0.05])
@pytest.mark.parametrize("robust", [False, True])
def test_hover_raises(noise, robust):
    flight, _, recon = _setup("hover", seed=1)
    odo = corrupt_odometry(flight.odometry, noise_m=noise, seed=2)
    with pytest.raises(ScaleUnobservable, match=r"too small.*extent 0\.\d+ m"):
        ground_scale(recon, flight.frame_t, odo, camera(), scale=ScaleConfig(robust=robust))


@pytest.mark.parametrize("noise", [0.0, 0.05])
def test_pure_vertical_raises(noise):
    flight, _, recon = _setup("vertical", seed=1)
    odo = corrupt_odometry(flight.odometry, noise_m=noise, seed=2)
    with pytest.raises(ScaleUnobservable, match=r"parallel.*vertical.*0\.\d° from vertical"):
        ground_scale(recon, flight.frame_t, odo, camera())


@pytest.mark.parametrize("robust", [False, True])
@pytest.mark.parametrize("noise", [0.0, 0.05])
def test_collinear_horizontal_resolved_with_gravity(noise, robust):
    flight, sim, recon = _setup("line", seed=1)
    odo = corrupt_odometry(flight.odometry, noise_m=noise, seed=2)
    fit = ground_scale(recon, flight.frame_t, odo, camera(), scale=ScaleConfig(robust=robust))
    assert fit.sim.gravity_resolved and "gravity" in fit.method and fit.to_report()["gravity_resolved"] is True
    assert not fit.observability.rotation_observable and fit.observability.axis_gravity_angle_deg > 80
    tol_deg = 1e-6 if noise == 0 else 0.3
    assert _rot_err_deg(fit.sim.R, sim.R) < tol_deg
    assert abs(fit.sim.s / sim.s - 1.0) < (1e-9 if noise == 0 else 0.01)


def test_collinear_without_attitudes_raises():
    flight, _, recon = _setup("line", seed=1)
    odo = corrupt_odometry(flight.odometry, noise_m=0.05, seed=2)
    C_p = associate(flight.frame_t, odo, camera(), max_gap_s=0.5).camera_centres
    with pytest.raises(ScaleUnobservable, match="parallel.*no attitudes"):
        fit_relative_sim3(recon.camera_centres, C_p)
    with pytest.raises(ScaleUnobservable, match="gravity resolution disabled"):
        fit_relative_sim3(
            recon.camera_centres, C_p, R_v=recon.T_wc[:, :3, :3], R_p=flight.T_wc_true[:, :3, :3],
            resolve_with_gravity=False,
        )


def test_too_few_frames_and_frozen_reconstruction_raise():
    flight, _, recon = _setup(seed=0)
    from dataclasses import replace

    few = replace(recon, registered=np.r_[np.ones(2, bool), np.zeros(len(recon.T_wc) - 2, bool)])
    with pytest.raises(ScaleUnobservable, match="only 2 of 80 frames"):
        ground_scale(few, flight.frame_t, flight.odometry, camera())
    frozen = recon.T_wc.copy()
    frozen[:, :3, 3] = 1.0
    with pytest.raises(ScaleUnobservable, match="reconstruction camera centres do not move"):
        ground_scale(replace(recon, T_wc=frozen), flight.frame_t, flight.odometry, camera())


def test_noise_estimate_tracks_true_noise():
    flight = make_flight("lawnmower", seed=0)
    for sigma in (0.02, 0.05, 0.1):
        odo = corrupt_odometry(flight.odometry, noise_m=sigma, seed=9)
        assert estimate_noise_m(odo.position_enu_m) == pytest.approx(sigma, rel=0.15)


# --- noise-sized kernel, unmeasured altitude, quality guard (issue 18) ----------------------------

def _gps_flight(noise_m: float, seed: int = 0, flatten_z: bool = True, legs: int = 3):
    """A caliterra-like survey: 150 m legs 40 m apart at 5 m/s, true altitude 50 -> 60 m, 1 Hz GPS
    with ``noise_m`` horizontal noise and (``flatten_z``) an altitude flattened to one value;
    frames every 2 s on the fixes' stamps.  Returns (noisy odometry, frame times, true T_wc)."""
    from perception.geometry import matrix_to_quat_wxyz

    rng = np.random.default_rng(seed)
    corners = [np.array([0.0, 0.0])]
    for k in range(legs):
        x_end = 150.0 if k % 2 == 0 else 0.0
        corners.append(np.array([x_end, 40.0 * k]))
        if k < legs - 1:
            corners.append(np.array([x_end, 40.0 * (k + 1)]))
    pts = np.array(corners)
    knots = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    t = np.arange(0.0, knots[-1] / 5.0, 1.0)
    s = 5.0 * t
    xy = np.stack([np.interp(s, knots, pts[:, i]) for i in range(2)], axis=1)
    z = 50.0 + 10.0 * t / t[-1]
    vel = np.gradient(xy, t, axis=0)
    yaw = np.unwrap(np.arctan2(vel[:, 1], vel[:, 0]))
    quat = matrix_to_quat_wxyz(Rotation.from_euler("z", yaw[:, None]).as_matrix())
    true = Odometry(t, np.column_stack([xy, z]), quat, np.zeros((len(t), 3)))
    frame_t = t[::2]
    T_true = true.camera_poses_at(frame_t, camera())
    pos = true.position_enu_m.copy()
    pos[:, :2] += rng.normal(0.0, noise_m, (len(t), 2))
    if flatten_z:
        pos[:, 2] = 53.715
    else:
        pos[:, 2] += rng.normal(0.0, noise_m, len(t))
    return Odometry(t, pos, quat, true.velocity_enu_m_s), frame_t, T_true


@pytest.mark.parametrize("seed", range(3))
def test_gps_noise_flattened_altitude_scale_within_gps_noise(seed):
    odo, frame_t, T_true = _gps_flight(noise_m=1.5, seed=seed)
    sim = random_sim(seed)
    recon = reconstruction_from(T_true, sim)
    fit = ground_scale(recon, frame_t, odo, camera(), capture=CaptureConfig(max_odometry_gap_s=0.5))
    assert fit.measured_axes.tolist() == [True, True, False] and "planar" in fit.method
    assert fit.to_report()["measured_axes"] == ["x", "y"]
    assert 0.7 < fit.observability.noise_m < 2.5  # the GPS's metres, estimated from the odometry
    assert fit.residuals.inlier_threshold_m > 3.0  # a kernel in metres, not the VIO-grade 0.3 m
    assert fit.sim.inlier_ratio > 0.8
    assert abs(fit.sim.s / sim.s - 1.0) < 0.02
    # mapped camera centres agree with the GPS horizontally within its noise (√2 σ ≈ 2.1 m RMS)
    c = fit.sim.apply_points(recon.camera_centres)[:, :2]
    gps = associate(frame_t, odo, camera(), max_gap_s=0.5).camera_centres[:, :2]
    assert np.sqrt(np.mean(np.sum((c - gps) ** 2, axis=1))) < 3.0
    assert np.sqrt(np.mean(np.sum((c - T_true[:, :2, 3]) ** 2, axis=1))) < 1.5


def test_same_flight_with_vio_noise_gets_a_centimetre_kernel():
    odo, frame_t, T_true = _gps_flight(noise_m=0.02, seed=1, flatten_z=False)
    sim = random_sim(1)
    fit = ground_scale(reconstruction_from(T_true, sim), frame_t, odo, camera())
    assert fit.measured_axes.all() and "planar" not in fit.method
    assert fit.residuals.inlier_threshold_m < 0.3
    assert abs(fit.sim.s / sim.s - 1.0) < 1e-3


def test_flattened_altitude_without_attitudes_refused():
    odo, frame_t, T_true = _gps_flight(noise_m=1.5, seed=0)
    recon = reconstruction_from(T_true, random_sim(0))
    C_p = associate(frame_t, odo, camera(), max_gap_s=0.5).camera_centres
    with pytest.raises(ScaleUnobservable, match="does not measure altitude.*no attitudes"):
        fit_relative_sim3(recon.camera_centres, C_p, robust=True, measured=np.array([True, True, False]))


def test_frames_that_do_not_match_the_flight_are_refused():
    from perception.errors import ScaleInconsistent

    odo, frame_t, T_true = _gps_flight(noise_m=1.5, seed=2)
    rng = np.random.default_rng(5)
    shuffled = reconstruction_from(T_true[rng.permutation(len(T_true))], random_sim(2))
    with pytest.raises(ScaleInconsistent, match="disagree.*inlier ratio 0\\.\\d+ < 0\\.5"):
        ground_scale(shuffled, frame_t, odo, camera())


def test_a_handful_of_inliers_is_never_observable():
    from perception.errors import ScaleInconsistent

    flight, sim, recon = _setup(seed=3)
    C_v = recon.camera_centres.copy()
    C_p = associate(flight.frame_t, flight.odometry, camera(), max_gap_s=0.5).camera_centres
    rng = np.random.default_rng(0)
    C_v[6:] = C_v[6:][rng.permutation(len(C_v) - 6)] + rng.normal(0, 2.0 / sim.s, (len(C_v) - 6, 3))
    with pytest.raises(ScaleInconsistent, match="inlier"):
        fit_relative_sim3(C_v, C_p, robust=True, noise_m=0.05)
    # six exact frames spread over the flight: all inliers, yet too few displacements (11) to trust
    six = np.linspace(0, len(C_p) - 1, 6).astype(int)
    with pytest.raises(ScaleInconsistent, match="11 inlier displacements < 12"):
        fit_relative_sim3(recon.camera_centres[six], C_p[six], robust=True, noise_m=0.05)


def test_gravity_check_off_is_refused():
    from perception.errors import ScaleInconsistent

    flight, sim, recon = _setup(seed=1)
    odo = corrupt_odometry(flight.odometry, noise_m=0.05, seed=1)
    tilt = Rotation.from_euler("x", 25, degrees=True).as_matrix()
    from dataclasses import replace

    T = recon.T_wc.copy()
    T[:, :3, :3] = tilt @ T[:, :3, :3]  # attitudes 25° off the motion's rotation
    with pytest.raises(ScaleInconsistent, match="gravity check 2\\d\\.\\d° > 10°"):
        ground_scale(replace(recon, T_wc=T), flight.frame_t, odo, camera())
    fit = ground_scale(recon, flight.frame_t, odo, camera())  # consistent attitudes pass
    assert fit.gravity_check_deg < 2.0


def test_reconstruction_distorted_beyond_the_gps_noise_is_refused():
    """caliterra's failure mode: the images' scale drifts against the GPS's (there per-line scales
    run 26..45); here step lengths double along the flight, which no similarity explains."""
    from perception.errors import ScaleInconsistent

    odo, frame_t, T_true = _gps_flight(noise_m=1.5, seed=4)
    grow = 1.0 + np.linspace(0.0, 1.0, len(T_true))[1:, None]
    warped = T_true.copy()
    warped[1:, :2, 3] = T_true[0, :2, 3] + np.cumsum(np.diff(T_true[:, :2, 3], axis=0) * grow, axis=0)
    with pytest.raises(ScaleInconsistent, match="median residual at stride 8 .* of its median displacement"):
        ground_scale(reconstruction_from(warped, random_sim(4)), frame_t, odo, camera())


def test_scale_inconsistent_has_its_own_exit_code_and_is_a_refusal():
    from perception.errors import EXIT_CODES, ScaleInconsistent, exit_code_for

    exc = ScaleInconsistent("disagree")
    assert isinstance(exc, ScaleUnobservable)  # the pipeline's scale refusal path catches it
    assert exit_code_for(exc) == 23 and exit_code_for(ScaleUnobservable("hover")) == 20
    assert sorted(EXIT_CODES.values()) == sorted(set(EXIT_CODES.values()))  # distinct codes
