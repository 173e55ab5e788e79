"""The simulated vehicle's scene loading (a real synth bundle) and atomic frame writer."""

from __future__ import annotations

import os

import numpy as np
import pytest

from mission.sim.camera import FrameWriter, load_scene_view
from mission.sim.synth.generate import SynthParams, synthesize
from perception.bundle import read_bundle
from perception.errors import InputError
from perception.groundtruth import read_poses_csv


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth") / "vent"
    synthesize(SynthParams(scene="vent", seed=2, frames=3, width=160, height=120, altitude=15.0), root)
    return root


def test_scene_view_from_a_synth_bundle_matches_its_truth(bundle):
    view = load_scene_view(bundle)
    b = read_bundle(bundle)
    assert view.origin == pytest.approx(b.meta.origin)
    assert view.altitude_m == 15.0 and view.camera.width == 160
    np.testing.assert_allclose(view.camera.T_body_camera, b.camera.T_body_camera)
    # the regenerated terrain renders the bundle's first frame from its true pose (up to sensor noise)
    _, T = read_poses_csv(bundle / "groundtruth" / "poses.csv")
    rendered = view.render(T[0]).astype(float)
    recorded = b.load_frame(0).image.astype(float)
    assert np.abs(rendered - recorded).mean() < 4.0
    x0, x1, y0, y1 = view.area_enu_m
    ex0, ex1, ey0, ey1 = view.scene.extent
    assert ex0 < x0 < x1 < ex1 and ey0 < y0 < y1 < ey1


def test_scene_kinds_and_errors(tmp_path):
    view = load_scene_view("field:3", camera_width=80)
    assert view.scene.kind == "field" and view.scene.seed == 3 and view.camera.width == 80
    assert np.isfinite(view.ground_z_enu(0.0, 0.0)) and view.ground_z_enu(1e4, 1e4) == view.scene.ground_z
    with pytest.raises(InputError, match="neither a synth bundle"):
        load_scene_view("lava")
    with pytest.raises(InputError, match="not a synth bundle"):
        load_scene_view(tmp_path)


def test_frame_writer_is_atomic_and_stamps_mtime(tmp_path):
    w = FrameWriter(tmp_path / "frames", "png", tmp_path / "poses.csv")
    T = np.eye(4)
    T[:3, 3] = [1, 2, 20]
    p = w.write(np.full((8, 10, 3), 100, np.uint8), T, 1_700_000_000.25)
    w.write(np.zeros((8, 10, 3), np.uint8), T, 1_700_000_000.75)
    assert sorted(f.name for f in (tmp_path / "frames").iterdir()) == ["000000.png", "000001.png"]
    assert os.stat(p).st_mtime == pytest.approx(1_700_000_000.25)
    idx, poses = read_poses_csv(tmp_path / "poses.csv")
    assert list(idx) == [0, 1] and np.allclose(poses[1], T)
