"""The simulated vehicle's camera: the scene it flies over and frames rendered at its pose.

A scene is a synth bundle (``dropzone synth`` output: ``groundtruth/scene.json`` regenerates the
exact terrain with :func:`mission.sim.synth.scene.make_scene`; ``camera.json`` and ``survey.json``
give the camera and the geodetic origin) or a scene kind (``culvert``, ``vent``, ``field``,
optionally ``kind:seed``) generated on the spot. Frames come from
:func:`mission.sim.synth.render.render_view` at ``T_wc = T_world_body @ T_body_camera`` (world
ENU, OpenCV camera) and are written atomically (temp file + rename) as ``NNNNNN.png`` into the
frames folder that the daemon's ``dir:`` camera source watches; optionally each with a sidecar
ground truth (true pose, depth, labels) in a separate folder (:mod:`mission.sim.truth`).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mission.sim.synth.generate import SynthParams, camera_for
from mission.sim.synth.render import RenderOptions, render_view
from mission.sim.synth.scene import SCENE_KINDS, SynthScene, make_scene
from mission.sim.truth import TruthWriter, encode_frame
from perception import atomic
from perception.bundle import read_camera
from perception.errors import InputError
from perception.groundtruth import read_poses_csv, read_scene, write_poses_csv
from perception.types import CameraModel

__all__ = ["SceneView", "load_scene_view", "FrameWriter"]

log = logging.getLogger("dropzone.sim.camera")


@dataclass(frozen=True)
class SceneView:
    """What the sim knows of its world: terrain, camera, geodetic origin and survey defaults.

    ``origin`` (lat_deg, lon_deg, alt_m) is the world ENU origin (the vehicle's EKF origin and
    home); ``altitude_m`` the survey height above the scene's ground level ``ground_z`` (ENU m);
    ``area_enu_m`` (xmin, xmax, ymin, ymax) the rectangle the built-in survey covers.
    """

    scene: SynthScene
    camera: CameraModel
    origin: tuple[float, float, float] | None
    altitude_m: float
    area_enu_m: tuple[float, float, float, float]
    sensor_noise: float = 1.5
    name: str = ""

    def ground_z_enu(self, x_m: float, y_m: float) -> float:
        """Terrain height (ENU z, m) under ``(x, y)``; the scene's ground level off the grid."""
        h = float(self.scene.height_at(np.array([x_m, y_m]))) if self.scene is not None else 0.0
        return h if np.isfinite(h) else float(self.scene.ground_z)

    def render(self, T_wc: np.ndarray, seed: int = 0) -> np.ndarray:
        """RGB (H, W, 3) uint8 seen from camera-to-world pose ``T_wc`` (4, 4), world ENU."""
        opt = RenderOptions(noise_std=self.sensor_noise, vignetting=0.15, seed=seed)
        rgb, _depth, _labels = render_view(self.scene, T_wc, self.camera, opt)
        return rgb

    def render_truth(self, T_wc: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`render` with its truth: RGB (H, W, 3) uint8, z-depth (H, W) float32 m, class ids (H, W) uint8."""
        opt = RenderOptions(noise_std=self.sensor_noise, vignetting=0.15, seed=seed)
        return render_view(self.scene, T_wc, self.camera, opt)


def _survey_area(centre_xy: np.ndarray, scene: SynthScene, camera: CameraModel, altitude_m: float) -> tuple:
    """A rectangle about ``centre_xy`` whose frame footprints stay on the scene grid."""
    xmin, xmax, ymin, ymax = scene.extent
    half_fp = 0.5 * altitude_m * max(camera.width / camera.fx, camera.height / camera.fy)
    half = np.clip(0.2 * min(xmax - xmin, ymax - ymin), 6.0, 20.0)
    cx = float(np.clip(centre_xy[0], xmin + half_fp + 2, xmax - half_fp - 2))
    cy = float(np.clip(centre_xy[1], ymin + half_fp + 2, ymax - half_fp - 2))
    hx = float(max(min(half, xmax - half_fp - 1 - cx, cx - xmin - half_fp - 1), 2.0))
    hy = float(max(min(half, ymax - half_fp - 1 - cy, cy - ymin - half_fp - 1), 2.0))
    return (cx - hx, cx + hx, cy - hy, cy + hy)


def load_scene_view(scene: str | Path | None, camera_width: int | None = None) -> SceneView:
    """The world of ``scene``: a synth bundle folder, a kind (``culvert[:seed]``) or None (culvert, seed 0)."""
    spec = "culvert" if scene is None else str(scene)
    path = Path(spec)
    if path.is_dir():
        doc_path = path / "groundtruth" / "scene.json"
        if not doc_path.is_file():
            raise InputError(f"sim scene {path}: not a synth bundle (no groundtruth/scene.json)")
        doc = read_scene(doc_path)
        try:
            sc = doc["scene"]
            synth = make_scene(doc["kind"], int(doc["seed"]), tuple(sc["size_m"]), float(sc["res_m"]),
                               bool(doc["params"]["safe_area"]))
            altitude = float(doc.get("altitude_m", 20.0))
            noise = float(doc["params"].get("sensor_noise", 1.5))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"sim scene {doc_path}: missing or malformed field: {exc}") from exc
        camera = read_camera(path / "camera.json")
        survey_json = path / "survey.json"
        origin = None
        if survey_json.is_file():
            o = read_scene(survey_json).get("origin")
            if isinstance(o, dict):
                origin = (float(o["lat"]), float(o["lon"]), float(o["alt"]))
            elif isinstance(o, list | tuple) and len(o) == 3:
                origin = (float(o[0]), float(o[1]), float(o[2]))
        centre = synth.entrance_xyz[:2]
        poses = path / "groundtruth" / "poses.csv"
        if poses.is_file():
            _, T = read_poses_csv(poses)
            centre = T[:, :2, 3].mean(axis=0)
        name = path.name
    else:
        kind, _, seed_s = spec.partition(":")
        if kind not in SCENE_KINDS:
            raise InputError(f"sim scene {spec!r}: neither a synth bundle folder nor a kind ({', '.join(SCENE_KINDS)})")
        try:
            seed = int(seed_s or 0)
        except ValueError as exc:
            raise InputError(f"sim scene {spec!r}: seed {seed_s!r} is not an integer") from exc
        synth = make_scene(kind, seed, (80.0, 80.0), 0.1, True)  # type: ignore[arg-type]
        camera = camera_for(SynthParams())
        origin, altitude, noise, centre, name = None, 20.0, 1.5, synth.entrance_xyz[:2], spec
    if camera_width is not None and camera_width != camera.width:
        camera = camera.scaled(int(camera_width), max(int(round(camera.height * camera_width / camera.width)), 8))
    area = _survey_area(np.asarray(centre), synth, camera, altitude + synth.ground_z)
    return SceneView(synth, camera, origin, altitude, area, noise, name)


class FrameWriter:
    """Writes rendered frames as ``NNNNNN.<fmt>`` into ``frames_dir`` (atomic rename, mtime = pose time).

    ``poses_csv``, when given, receives the true ``T_wc`` of every frame written so far, in the
    ``groundtruth/poses.csv`` format.  ``truth_dir`` with ``camera``, when given, receives each
    frame's sidecar ground truth (:class:`mission.sim.truth.TruthWriter`), written before the frame
    appears; it must not be ``frames_dir``.
    """

    def __init__(self, frames_dir: str | Path, image_format: str = "png", poses_csv: str | Path | None = None,
                 truth_dir: str | Path | None = None, camera: CameraModel | None = None) -> None:
        self.frames_dir = Path(frames_dir)
        self.frames_dir.mkdir(parents=True, exist_ok=True)
        self.image_format = image_format
        self.index = 0
        self.poses_csv = Path(poses_csv) if poses_csv is not None else None
        self._poses: list[np.ndarray] = []
        self.truth: TruthWriter | None = None
        if truth_dir is not None:
            if camera is None:
                raise InputError(f"sim truth_dir {truth_dir}: needs the camera model the frames are rendered with")
            if Path(truth_dir).resolve() == self.frames_dir.resolve():
                raise InputError(f"sim truth_dir {truth_dir}: must not be the watched frames folder")
            self.truth = TruthWriter(truth_dir, camera)

    def write(self, rgb: np.ndarray, T_wc: np.ndarray, t_wall_s: float, depth_m: np.ndarray | None = None,
              labels: np.ndarray | None = None) -> Path:
        """Write one frame seen at wall time ``t_wall_s`` (Unix s) from pose ``T_wc`` (4, 4).

        With a truth folder, ``depth_m`` (H, W) and ``labels`` (H, W) are required: they go into the
        frame's sidecar, keyed by the pixels the written file decodes to.
        """
        name = f"{self.index:06d}.{self.image_format}"
        path = self.frames_dir / name
        data, pixels = encode_frame(rgb, self.image_format)
        if self.truth is not None:
            if depth_m is None or labels is None:
                raise InputError(f"sim frame {self.index}: truth folder set but no depth/labels rendered")
            self.truth.write(self.index, name, pixels, T_wc, depth_m, labels, t_wall_s)
        atomic.write_bytes(path, data)
        os.utime(path, (t_wall_s, t_wall_s))
        if self.poses_csv is not None:  # the groundtruth/poses.csv format, rewritten atomically
            self._poses.append(np.asarray(T_wc, dtype=np.float64))
            write_poses_csv(self.poses_csv, np.arange(len(self._poses)), np.stack(self._poses))
        self.index += 1
        return path
