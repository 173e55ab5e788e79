"""Synthetic survey generator: determinism, geometric consistency of the ground truth, bundles."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mission.sim.synth import (
    T_BODY_CAMERA,
    SynthParams,
    make_scene,
    render_view,
    synthesize,
    traversability_truth,
)
from mission.sim.synth.generate import camera_for, plan_scene
from perception.bundle import read_bundle
from perception.errors import InputError
from perception.geometry import pose_inverse
from perception.groundtruth import read_depth, read_label, read_poses_csv, read_scene, read_terrain

SMALL = dict(width=160, height=120, frames=5, altitude=15.0, path_m=12.0)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return synthesize(SynthParams(scene="culvert", seed=3, **SMALL), tmp_path_factory.mktemp("b") / "culvert")


def _unproject(depth: np.ndarray, K: np.ndarray, T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (M, 3) of the pixels with depth > 0, and those pixels' (row, col) mask."""
    valid = depth > 0
    v, u = np.nonzero(valid)
    d = depth[valid].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(d)], 1) * d[:, None]
    return rays @ T_wc[:3, :3].T + T_wc[:3, 3], valid


def test_same_seed_identical_bytes(bundle: Path, tmp_path: Path) -> None:
    again = synthesize(SynthParams(scene="culvert", seed=3, **SMALL), tmp_path / "again")
    a, b = _files(bundle), _files(again)
    assert a.keys() == b.keys()
    assert "groundtruth/terrain.npz" in a and "frames/000004.png" in a
    different = [k for k in a if a[k] != b[k]]
    assert different == []


def test_different_seeds_differ() -> None:
    s1, s2 = make_scene("field", 1, (50, 40)), make_scene("field", 2, (50, 40))
    assert not np.array_equal(s1.height, s2.height)
    assert not np.array_equal(s1.radiance, s2.radiance)
    assert np.mean(s1.class_id != s2.class_id) > 0.1


@pytest.mark.parametrize("kind", ["culvert", "vent", "field"])
def test_scene_has_classes_relief_and_one_opening(kind: str) -> None:
    s = make_scene(kind, 5, (60, 60))
    present = set(np.unique(s.class_id).tolist())
    assert {1 if kind != "field" else 2, 3, 5, 7, 10} <= present
    rocks = s.class_id == 5
    ground = np.median(s.height[s.class_id == 3])
    assert np.percentile(s.height[rocks], 99) - ground > 0.2  # rocks are bumps, not just colour
    veg = s.class_id == 7
    assert 1.0 <= np.max(s.height[veg]) - ground <= 5.0
    # the entrance is the centroid of the single opening region
    from scipy import ndimage

    _, n = ndimage.label(s.class_id == 10)
    assert n == 1
    assert s.class_at(s.entrance_xyz[:2]) == 10
    assert s.radiance[s.class_id == 10].mean() < 60  # a dark hole


def test_depth_matches_terrain_height(bundle: Path) -> None:
    b = read_bundle(bundle)
    scene, _ = plan_scene(SynthParams(scene="culvert", seed=3, **SMALL))
    _, poses = read_poses_csv(bundle / "groundtruth/poses.csv")
    for i in (0, len(b.frames) - 1):
        depth = read_depth(bundle / f"groundtruth/depth/{i:06d}.npy")
        assert depth.dtype == np.float32 and depth.shape == (120, 160)
        pts, valid = _unproject(depth, b.camera.K, poses[i])
        assert valid.mean() > 0.99
        err = np.abs(pts[:, 2] - scene.height_at(pts[:, :2]))
        assert np.median(err) < 0.01
        assert np.percentile(err, 95) < 0.05


def test_terrain_point_projects_where_its_depth_says(bundle: Path) -> None:
    b = read_bundle(bundle)
    scene, _ = plan_scene(SynthParams(scene="culvert", seed=3, **SMALL))
    terrain = read_terrain(bundle / "groundtruth/terrain.npz")
    _, poses = read_poses_csv(bundle / "groundtruth/poses.csv")
    # true terrain points on open flat ground (GT-traversable cell centres), heights from the scene
    r, c = np.nonzero(terrain.traversable)
    xy = np.stack([terrain.x0 + (c + 0.5) * terrain.res, terrain.y0 + (r + 0.5) * terrain.res], 1)
    X = np.column_stack([xy, scene.height_at(xy)])
    K = b.camera.K
    seen = np.ones(len(X), bool)
    uvz = []
    for i in (0, len(poses) - 1):
        Xc = X @ pose_inverse(poses[i])[:3, :3].T + pose_inverse(poses[i])[:3, 3]
        u = K[0, 0] * Xc[:, 0] / Xc[:, 2] + K[0, 2]
        v = K[1, 1] * Xc[:, 1] / Xc[:, 2] + K[1, 2]
        seen &= (u >= 0) & (u <= 159) & (v >= 0) & (v <= 119)
        uvz.append((u, v, Xc[:, 2], read_depth(bundle / f"groundtruth/depth/{i:06d}.npy")))
    assert seen.sum() > 50  # the two frames overlap on open ground
    for u, v, z, depth in uvz:
        d = depth[np.round(v[seen]).astype(int), np.round(u[seen]).astype(int)]
        err = np.abs(d - z[seen])
        assert np.percentile(err, 95) < 0.03


def test_labels_agree_with_terrain_classes(bundle: Path) -> None:
    b = read_bundle(bundle)
    terrain = read_terrain(bundle / "groundtruth/terrain.npz")
    _, poses = read_poses_csv(bundle / "groundtruth/poses.csv")
    agree = []
    for i in range(len(b.frames)):
        depth = read_depth(bundle / f"groundtruth/depth/{i:06d}.npy")
        labels = read_label(bundle / f"groundtruth/labels/{i:06d}.png")
        assert labels.dtype == np.uint8 and labels.shape == depth.shape
        pts, valid = _unproject(depth, b.camera.K, poses[i])
        r = np.floor((pts[:, 1] - terrain.y0) / terrain.res).astype(int)
        c = np.floor((pts[:, 0] - terrain.x0) / terrain.res).astype(int)
        agree.append(np.mean(terrain.class_id[r, c] == labels[valid]))
    assert np.mean(agree) >= 0.95


def test_ground_truth_files(bundle: Path) -> None:
    b = read_bundle(bundle)
    assert len(b.frames) == 5
    assert np.allclose(b.camera.T_body_camera, T_BODY_CAMERA)
    terrain = read_terrain(bundle / "groundtruth/terrain.npz")
    assert terrain.res == pytest.approx(0.25)
    assert terrain.traversable.any() and (~terrain.traversable).any()
    assert terrain.extra["ortho"].shape == terrain.height.shape + (3,)
    assert set(np.unique(terrain.traversable[np.isin(terrain.class_id, (4, 5, 6, 7, 8, 9, 10))])) == {False}
    scene = read_scene(bundle / "groundtruth/scene.json")
    assert scene["kind"] == "culvert" and len(scene["entrance"]["xyz"]) == 3
    assert b.meta.target_hint is None  # the entrance is truth: a survey must find it, not read it
    assert b.meta.origin is not None
    survey = json.loads((bundle / "survey.json").read_text())
    assert survey["created"].startswith("2024-")


def test_camera_is_nadir_and_flight_translates(bundle: Path) -> None:
    _, poses = read_poses_csv(bundle / "groundtruth/poses.csv")
    optical_axis = poses[:, :3, 2]
    assert np.all(optical_axis[:, 2] < -0.98)  # looking down within ~11 degrees
    path = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum()
    assert path >= 10.0
    assert np.ptp(poses[:, 2, 3]) < 2.0


def test_odometry_noise_and_time_offset(tmp_path: Path) -> None:
    base = dict(scene="field", seed=1, frames=12, width=64, height=48, altitude=8.0, path_m=12.0, wind=0.5)
    root = synthesize(SynthParams(**base, odom_noise=0.05, odom_bias=0.0, time_offset=0.4), tmp_path / "odo")
    b = read_bundle(root)
    _, T_wc = read_poses_csv(root / "groundtruth/poses.csv")
    true_body = T_wc @ pose_inverse(T_BODY_CAMERA)
    t = b.frame_times

    def residual(offset: float) -> np.ndarray:
        return b.odometry.poses_at(t + offset)[:, :3, 3] - true_body[:, :3, 3]

    good = residual(0.4)
    assert 0.02 < np.std(good) < 0.1
    assert np.sqrt(np.mean(residual(0.0) ** 2)) > 3 * np.sqrt(np.mean(good**2))
    assert read_scene(root / "groundtruth/scene.json")["time_offset_s"] == 0.4
    clean = synthesize(SynthParams(**base, odom_noise=0.0, odom_bias=0.0, odom_att_noise_deg=0.0), tmp_path / "clean")
    bc = read_bundle(clean)
    assert np.abs(bc.odometry.poses_at(bc.frame_times)[:, :3, 3] - true_body[:, :3, 3]).max() < 1e-6


@pytest.mark.parametrize("kind", ["culvert", "vent", "field"])
def test_safe_area_exists_or_not(kind: str) -> None:
    safe = make_scene(kind, 2, (60, 60))
    t = traversability_truth(safe)
    xs, ys = safe.cell_centres()
    ex, ey = safe.entrance_xyz[:2]
    dist = np.hypot(xs[None, :] - ex, ys[:, None] - ey)
    near = t.traversable & (dist < 15.0)
    assert near.sum() * safe.res**2 > 40.0  # a disk of ~3.5 m radius or more
    # the safe area connects over traversable ground to within 3 m of the entrance (UGV reachability)
    from scipy import ndimage

    lab, _ = ndimage.label(t.traversable)
    sx, sy = safe.params["safe_area"]["centre_xy"]
    comp = lab[int((sy - safe.y0) / safe.res), int((sx - safe.x0) / safe.res)]
    assert comp > 0 and dist[lab == comp].min() < 3.0
    unsafe = make_scene(kind, 2, (60, 60), safe_area=False)
    tu = traversability_truth(unsafe)
    ux, uy = unsafe.entrance_xyz[:2]
    assert not np.any(tu.traversable & (np.hypot(xs[None, :] - ux, ys[:, None] - uy) < 22.0))
    assert tu.traversable.any()  # far away there is still open ground


def test_render_sees_nothing_outside_terrain() -> None:
    s = make_scene("field", 0, (40, 40))
    p = SynthParams(scene="field", width=80, height=60)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down
    T[:3, 3] = [s.extent[1] + 30.0, 0.0, 20.0]  # beyond the east edge
    rgb, depth, labels = render_view(s, T, camera_for(p))
    assert np.all(depth == 0) and np.all(labels == 0) and np.all(rgb == 0)


def test_bad_input_is_a_clear_error() -> None:
    with pytest.raises(InputError, match="scene kind 'cave'"):
        make_scene("cave", 0)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="altitude"):
        SynthParams(altitude=1.0)
    with pytest.raises(InputError, match="frames"):
        SynthParams(frames=1)
    with pytest.raises(InputError, match="T_wc"):
        render_view(make_scene("field", 0, (40, 40)), np.eye(3), camera_for(SynthParams(width=32, height=24)))


def test_cli_writes_a_bundle(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from mission.cli import main

    out = tmp_path / "cli"
    rc = main(
        [
            "synth",
            "--scene",
            "vent",
            "--seed",
            "4",
            "--altitude",
            "15",
            "--frames",
            "3",
            "--width",
            "64",
            "--height",
            "48",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    printed = capsys.readouterr().out
    assert str(out) in printed and "MB" in printed
    assert len(read_bundle(out).frames) == 3


def test_scene_rebuilt_from_bundle(bundle: Path) -> None:
    from mission.sim.synth import scene_from_bundle

    scene, _ = plan_scene(SynthParams(scene="culvert", seed=3, **SMALL))
    again = scene_from_bundle(bundle)
    assert np.array_equal(again.height, scene.height) and np.array_equal(again.radiance, scene.radiance)
    with pytest.raises(InputError, match="scene.json"):
        scene_from_bundle(bundle / "nowhere")


@pytest.mark.parametrize("pattern", ["line", "serpentine", "lawnmower"])
def test_flight_patterns(pattern: str) -> None:
    from mission.sim.synth import FlightSpec, fly_survey

    f = fly_survey(FlightSpec((0.0, 0.0), 0.7, 20.0, frames=40, path_m=40.0, pattern=pattern, wind_m=0.3, seed=1))
    centres = f.T_wc[:, :3, 3]
    assert 30.0 < f.path_length_m < 60.0
    assert np.all(np.abs(centres[:, 2] - 19.9) < 1.5)
    fwd = f.T_world_body[f.frame_sample, :3, 0]  # body x = heading follows the track
    vel = f.velocity_enu_m_s[f.frame_sample]
    cos = np.sum(fwd[:, :2] * vel[:, :2], 1) / np.linalg.norm(fwd[:, :2], axis=1) / np.linalg.norm(vel[:, :2], axis=1)
    assert np.median(cos) > 0.95
    # image top (-camera y) points along body forward
    assert np.allclose(-(f.T_world_body[0, :3, :3] @ T_BODY_CAMERA[:3, 1]), f.T_world_body[0, :3, 0])
    spread = np.linalg.svd(centres[:, :2] - centres[:, :2].mean(0), compute_uv=False)
    if pattern == "line":
        assert spread[1] < 0.2 * spread[0]
    else:
        assert spread[1] > 0.1 * spread[0]  # not collinear: rotation of the Sim(3) is observable
