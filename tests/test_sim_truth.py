"""Sidecar truth of the sim's frames and its attachment to a captured bundle (mission.sim.truth, mission.sim_truth)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from mission.capture import DirectorySource
from mission.sim.camera import FrameWriter, load_scene_view
from mission.sim.config import SimConfig
from mission.sim.synth.generate import SynthParams, synthesize
from mission.sim.truth import default_truth_dir, pixel_digest, read_truth_index
from mission.sim_truth import attach_sim_truth, oracle_pipeline
from perception import atomic
from perception.bundle import BundleWriter, SurveyMeta, read_bundle
from perception.errors import InputError
from perception.groundtruth import read_depth, read_label, read_poses_csv
from perception.types import CameraModel


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth") / "culvert"
    synthesize(SynthParams(scene="culvert", seed=1, frames=6, width=160, height=120, altitude=20.0), root)
    return root


def _render(scene, tmp_path, image_format="png", n=6):
    """The sim camera's writer with truth over the scene bundle's true poses; returns (view, frames, truth, T)."""
    view = load_scene_view(scene)
    _, T = read_poses_csv(scene / "groundtruth" / "poses.csv")
    frames = tmp_path / "frames"
    truth = default_truth_dir(frames)
    w = FrameWriter(frames, image_format, truth_dir=truth, camera=view.camera)
    for i in range(n):
        rgb, depth, labels = view.render_truth(T[i], seed=i)
        w.write(rgb, T[i], 1_700_000_000.0 + i, depth, labels)
    return view, frames, truth, T[:n]


def _capture(frames, root, camera, keep, t0=100.0):
    """What the daemon's capture does: decode the written files, re-encode them under new indices/times."""
    src = DirectorySource(frames, include_existing=True)
    names = src._listing()
    with BundleWriter(root, camera, SurveyMeta(origin=(47.0, 8.0, 400.0))) as bw:
        for k in range(len(names) * 2 + 2):
            bw.add_odometry(t0 - 1 + 0.5 * k, (0.0, 0.0, 20.0), (1.0, 0.0, 0.0, 0.0))
        for j, i in enumerate(keep):
            frame = src._read(names[i])
            bw.add_frame(frame.image, t0 + 0.5 * j)
    return root


def test_sidecars_live_outside_the_frames_folder_and_key_decoded_pixels(scene, tmp_path):
    view, frames, truth, T = _render(scene, tmp_path, n=3)
    assert sorted(p.name for p in frames.iterdir()) == ["000000.png", "000001.png", "000002.png"]
    assert truth == tmp_path / "frames_truth" and not (frames / "index").exists()
    recs = read_truth_index(truth)
    assert len(recs) == 3
    src = DirectorySource(frames, include_existing=True)
    for name in src._listing():
        rec = recs[pixel_digest(src._read(name).image)]  # the digest of what the daemon decodes
        assert rec.file == name
        np.testing.assert_allclose(rec.T_wc, T[rec.index])
        assert read_depth(rec.depth_path).shape == (view.camera.height, view.camera.width)
    img = src._read("000000.png").image.copy()
    d = pixel_digest(img)
    img[5, 7, 1] ^= 1
    assert pixel_digest(img) != d


def test_attach_matches_captured_frames_by_pixels(scene, tmp_path):
    view, frames, truth, T = _render(scene, tmp_path)
    keep = [1, 2, 4, 5]  # the capture skipped frames 0 and 3 and renumbered the rest 0..3
    bundle = _capture(frames, tmp_path / "bundle", view.camera, keep)
    att = attach_sim_truth(bundle, truth, scene)
    assert list(att.frame_indices) == [0, 1, 2, 3] and list(att.sim_indices) == keep
    gt = bundle / "groundtruth"
    idx, poses = read_poses_csv(gt / "poses.csv")
    assert list(idx) == [0, 1, 2, 3]
    np.testing.assert_allclose(poses, T[keep])
    scene_gt = scene / "groundtruth"
    for j, i in enumerate(keep):
        # the sim's frame i is the scene bundle's frame i (same pose, same renderer): same truth arrays
        np.testing.assert_allclose(read_depth(gt / "depth" / f"{j:06d}.npy"),
                                   read_depth(scene_gt / "depth" / f"{i:06d}.npy"), rtol=1e-5)
        np.testing.assert_array_equal(read_label(gt / "labels" / f"{j:06d}.png"),
                                      read_label(scene_gt / "labels" / f"{i:06d}.png"))
    assert (gt / "terrain.npz").read_bytes() == (scene_gt / "terrain.npz").read_bytes()
    assert (gt / "scene.json").read_text() == (scene_gt / "scene.json").read_text()
    read_bundle(bundle)  # still a valid bundle: groundtruth/ holds no frame the reader would reject
    # attaching again replaces the folder whole, leaving no temporary behind
    (gt / "stale.txt").write_text("x")
    attach_sim_truth(bundle, truth, scene)
    assert not (gt / "stale.txt").exists()
    assert [p.name for p in bundle.iterdir() if p.name.startswith(".groundtruth")] == []


def test_jpeg_frames_match_through_their_decoded_pixels(scene, tmp_path):
    view, frames, truth, _ = _render(scene, tmp_path, "jpg", n=3)
    bundle = _capture(frames, tmp_path / "bundle", view.camera, [0, 2])
    assert list(attach_sim_truth(bundle, truth, scene).sim_indices) == [0, 2]


def test_attach_refuses_unknown_frames_wrong_camera_and_missing_scene(scene, tmp_path):
    view, frames, truth, _ = _render(scene, tmp_path, n=3)
    bundle = _capture(frames, tmp_path / "b1", view.camera, [0, 1])
    img = read_bundle(bundle).load_frame(1).image.copy()
    img[0, 0] = 255 - img[0, 0]
    atomic.write_image(bundle / "frames" / "000001.png", img)
    with pytest.raises(InputError, match=r"captured frame 1 matches no sidecar"):
        attach_sim_truth(bundle, truth, scene)
    assert not (bundle / "groundtruth").exists()
    guessed = CameraModel(160, 120, 0.8 * 160, 0.8 * 160, 79.5, 59.5)  # what a capture without a model assumes
    wrong = _capture(frames, tmp_path / "b2", guessed, [0])
    with pytest.raises(InputError, match="give the daemon the sim's camera model"):
        attach_sim_truth(wrong, truth, scene)
    ok = _capture(frames, tmp_path / "b3", view.camera, [0])
    with pytest.raises(InputError, match="no groundtruth/terrain.npz"):
        attach_sim_truth(ok, truth, tmp_path)
    with pytest.raises(InputError, match="no index/"):
        attach_sim_truth(ok, tmp_path / "nowhere", scene)


def test_truth_dir_may_not_be_the_frames_folder(scene, tmp_path):
    view = load_scene_view(scene)
    with pytest.raises(InputError, match="must not be the watched frames folder"):
        FrameWriter(tmp_path / "f", truth_dir=tmp_path / "f", camera=view.camera)
    with pytest.raises(InputError, match="truth_dir"):
        SimConfig(frames_dir=tmp_path / "f", truth_dir=tmp_path / "f")
    w = FrameWriter(tmp_path / "g", truth_dir=tmp_path / "g_truth", camera=view.camera)
    with pytest.raises(InputError, match="no depth/labels"):
        w.write(np.zeros((120, 160, 3), np.uint8), np.eye(4), 1.0)


def test_oracle_pipeline_runs_the_survey_on_the_captured_frames(scene, tmp_path):
    view, frames, truth, _ = _render(scene, tmp_path)
    bundle = _capture(frames, tmp_path / "bundle", view.camera, [0, 1, 2, 3, 4, 5])
    pipe = pickle.loads(pickle.dumps(oracle_pipeline(truth, scene)))  # the daemon's worker is spawned
    stages = []
    res = pipe(bundle, tmp_path / "out", None, progress=lambda s, f: stages.append((s, f)))
    assert stages[:2] == [("truth", 0.0), ("truth", 1.0)]
    assert res.report["inputs"]["bundle"] == str(bundle.resolve())
    assert res.report["backend"] == {"reconstruction": "oracle", "segmentation": "oracle"}
    assert res.report["reconstruction"]["total_frames"] == 6
    assert res.stopped_after == "trajectory" and res.plan is not None
    with pytest.raises(InputError, match="unknown oracle"):
        oracle_pipeline(truth, scene, "none")
