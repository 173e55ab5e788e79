"""Reconstruction registry and the classical backend: registration, depth, confidence, failures."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from perception.backends.classical.features import extract_features, match_pair
from perception.backends.classical.pair_geometry import verify_pair
from perception.config import ReconstructionConfig
from perception.errors import InputError, ReconstructionFailed
from perception.eval_depth import depth_metrics
from perception.reconstruction import BACKENDS, backend_names, reconstruct
from perception.resample import resize_nearest
from perception.trajectory_metrics import align_sim3, ate, path_length_m
from perception.types import Frame
from tests.recon_synth import make_tiny_scene

CFG = ReconstructionConfig(working_width=320)


@pytest.fixture(scope="module")
def scene():
    return make_tiny_scene(n_frames=8)


@pytest.fixture(scope="module")
def recon(scene):
    calls: list[tuple[float, str]] = []
    rec = reconstruct(scene.frames, scene.camera, "classical", CFG, progress=lambda f, m: calls.append((f, m)))
    return rec, calls


def test_registry_names_and_unknown_backend(scene):
    assert {"classical", "vggt"} <= set(backend_names())
    assert BACKENDS["vggt"].endswith("reconstruct_vggt")
    with pytest.raises(InputError, match=r"'colmap'.*classical.*vggt"):
        reconstruct(scene.frames, scene.camera, backend="colmap")


def test_registry_imports_no_backend_until_asked():
    code = ("import sys, perception.reconstruction; "
            "print(any(m.startswith(('torch', 'perception.backends.')) for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_too_few_frames(scene):
    with pytest.raises(ReconstructionFailed, match="2 frames"):
        reconstruct(scene.frames[:2], scene.camera, config=CFG)


def test_featureless_frames_fail_with_reason(scene):
    black = [Frame(i, float(i), np.zeros_like(scene.frames[0].image)) for i in range(5)]
    with pytest.raises(ReconstructionFailed, match=r"0 of 5 frames registered.*fewer than .* features.*\[0, 1, 2, 3, 4\]"):
        reconstruct(black, scene.camera, config=CFG)


def test_unregistered_frame_is_reported_not_dropped(scene):
    frames = list(scene.frames[:5]) + [Frame(99, 99.0, np.zeros_like(scene.frames[0].image))]
    rec = reconstruct(frames, scene.camera, config=CFG)
    assert rec.frame_indices.tolist() == [0, 1, 2, 3, 4, 99]
    assert rec.registered.tolist() == [True] * 5 + [False]
    assert np.all(rec.depth[5] == 0) and np.all(rec.depth_conf[5] == 0)


def test_frame_size_mismatch_is_input_error(scene):
    bad = list(scene.frames[:3]) + [Frame(7, 7.0, np.zeros((10, 10, 3), np.uint8))]
    with pytest.raises(InputError, match="frame 7"):
        reconstruct(bad, scene.camera, config=CFG)


def test_registration_accuracy(scene, recon):
    rec, calls = recon
    assert rec.registered.all()
    assert rec.backend == "classical" and not rec.metric
    np.testing.assert_allclose(rec.T_wc[0], np.eye(4), atol=1e-9)
    err = ate(rec.T_wc, scene.T_wc)
    assert err.rmse <= 0.005 * path_length_m(scene.T_wc)
    # K is in pixels of the depth maps (held at the dense resolution, half the working width)
    h, w = rec.depth.shape[1:]
    assert w == 160 and h == round(scene.camera.height * 160 / scene.camera.width)
    np.testing.assert_allclose(rec.K[0], scene.camera.scaled(w, h).K, atol=1e-9)
    fr = [f for f, _ in calls]
    assert fr == sorted(fr) and fr[-1] == 1.0 and all(isinstance(m, str) for _, m in calls)


def test_depth_accuracy_and_confidence(scene, recon):
    rec, _ = recon
    assert rec.depth.shape == rec.depth_conf.shape and rec.depth.shape[1:] < scene.depth.shape[1:]
    assert rec.depth_conf.min() >= 0.0 and rec.depth_conf.max() <= 1.0
    s = align_sim3(rec.T_wc, scene.T_wc).s
    m = depth_metrics(rec.depth * s, rec.depth_conf, scene.depth)  # compared at the truth's pixels
    d, conf = (resize_nearest(a, *scene.depth.shape[1:]) for a in (rec.depth * s, rec.depth_conf))
    assert m["depth_absrel"] < 0.05
    assert m["depth_delta1"] > 0.95
    assert m["depth_conf_coverage"] > 0.5
    # Confidence predicts error: confident pixels are more accurate than the rest.
    rel = np.abs(d - scene.depth) / scene.depth
    has = d > 0
    hi, lo = has & (conf >= 0.5), has & (conf < 0.5)
    assert lo.sum() > 100
    assert np.mean(rel[hi]) < 0.5 * np.mean(rel[lo])


def test_homography_dominant_pair_recovers_motion(scene):
    """From above the scene is almost planar: GRIC should pick H and the pose must still be right."""
    flat = make_tiny_scene(n_frames=3, spacing_m=3.0, seed=3)
    K = flat.camera.K
    f = [extract_features(fr.image[..., 0], 2000) for fr in flat.frames[:2]]
    g = verify_pair(0, 1, f[0].xy, f[1].xy, match_pair(f[0], f[1]), K)
    assert g is not None and g.n_inliers > 100
    T_rel = np.linalg.inv(flat.T_wc[1]) @ flat.T_wc[0]  # camera 0 → camera 1
    t_true = T_rel[:3, 3] / np.linalg.norm(T_rel[:3, 3])
    assert np.degrees(np.arccos(np.clip(g.t @ t_true, -1, 1))) < 3.0
    dR = g.R @ T_rel[:3, :3].T
    assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 0.5
    assert g.model in ("H", "E") and np.isfinite(g.gric_H)


def test_depth_metrics_definitions():
    gt = np.full((1, 2, 2), 10.0)
    pred = np.array([[[11.0, 10.0], [20.0, 0.0]]])
    conf = np.array([[[1.0, 0.6, 0.2, 1.0]]]).reshape(1, 2, 2)
    m = depth_metrics(pred, conf, gt)
    assert m["depth_absrel"] == pytest.approx(0.05)
    assert m["depth_delta1"] == pytest.approx(1.0)
    assert m["depth_conf_coverage"] == pytest.approx(0.5)
    none = depth_metrics(pred, np.zeros_like(conf), gt)
    assert none["depth_absrel"] is None and none["depth_conf_coverage"] == 0.0
    with pytest.raises(InputError, match="shape"):
        depth_metrics(pred, conf[:, :1], gt)


def test_bundle_adjustment_refines_focal_when_observable():
    """A 3-D configuration makes focal length observable: BA recovers a 5 % focal error."""
    from perception.backends.classical.bundle_adjust import bundle_adjust, project

    rng = np.random.default_rng(0)
    n, n_pt, m = 5, 60, 600
    rvec = rng.normal(0, 0.2, (n, 3))
    t = rng.normal(0, 1.5, (n, 3)) + [0.0, 0.0, 5.0]
    pts = rng.normal(0, 1.5, (n_pt, 3))
    ci, pi = rng.integers(0, n, m), rng.integers(0, n_pt, m)
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    xy = project(rvec[ci], t[ci], pts[pi], K, 1.05)
    fixed = np.arange(n) == 0
    plain = bundle_adjust(rvec, t, pts, ci, pi, xy, K, fixed, max_nfev=50)
    res = bundle_adjust(rvec, t, pts, ci, pi, xy, K, fixed, refine_focal=True, max_nfev=50)
    assert res.focal_factor == pytest.approx(1.05, abs=1e-4)
    assert res.rms_px < 1e-3 < plain.rms_px
