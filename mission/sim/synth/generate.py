"""Write a complete synthetic survey bundle with ground truth (DESIGN.md "Survey bundle").

``synthesize(params, out_dir)`` makes the scene, flies the survey over it, renders every frame
with the pinhole renderer and writes, through :class:`perception.bundle.BundleWriter`:
``survey.json`` (origin, target hint = entrance), ``camera.json``, ``frames/``, ``frames.csv``,
``odometry.csv`` (noisy, biased, time-offset body poses at 20 Hz) and ``groundtruth/``
(``poses.csv`` true T_wc, ``depth/*.npy``, ``labels/*.png``, ``terrain.npz`` with height, class,
traversable, slope, roughness, clearance and ortho layers, ``scene.json``).  Every file's bytes
are a function of the parameters alone.
"""

from __future__ import annotations

import hashlib
import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any, Literal

import numpy as np

from mission.sim.synth.flight import T_BODY_CAMERA, FlightPattern, FlightSpec, SurveyFlight, fly_survey, noisy_odometry
from mission.sim.synth.render import Renderer, RenderOptions
from mission.sim.synth.scene import SCENE_KINDS, SynthScene, make_scene
from mission.sim.synth.truth import (
    TraversabilityCriteria,
    downsample_truth,
    traversability_truth,
    write_npz_deterministic,
)
from perception import atomic
from perception.bundle import BundleWriter, SurveyMeta
from perception.errors import InputError
from perception.geometry import enu_to_geodetic
from perception.groundtruth import read_scene, write_poses_csv
from perception.types import CameraModel

__all__ = [
    "SynthParams",
    "SynthResult",
    "synthesize",
    "synthesize_with_stats",
    "plan_scene",
    "camera_for",
    "scene_from_bundle",
]

log = logging.getLogger("dropzone.synth")

#: Plausible survey sites (lat, lon, ground alt) for the geodetic origin, picked by seed.
_SITES = (
    (47.397742, 8.545594, 488.0),
    (50.8197, -0.1366, 20.0),
    (35.3606, 138.7274, 700.0),
    (-33.8688, 151.2093, 30.0),
)


@dataclass(frozen=True)
class SynthParams:
    """Everything that determines a synthetic bundle.

    ``altitude`` metres above the ground level around the entrance; ``frames`` at
    ``frame_rate_hz``; images ``width`` x ``height`` with horizontal field of view ``fov_deg``
    (or focal length ``fx`` pixels when given); ``wind`` position-jitter std (m);
    ``odom_noise`` odometry white position noise std (m), ``odom_bias`` bias random-walk
    (m/sqrt(s)), ``time_offset`` odometry clock offset (s, odometry stamp = true time + offset);
    ``path_m`` flown track length (default ~1 m per frame, 12-50 m); ``scene_res`` height-grid
    cell (m); ``gt_res`` cell of ``terrain.npz`` (m); ``sensor_noise`` image noise std (grey levels).
    """

    scene: str = "culvert"
    seed: int = 0
    altitude: float = 20.0
    frames: int = 40
    width: int = 640
    height: int = 480
    wind: float = 0.3
    odom_noise: float = 0.02
    odom_bias: float = 0.005
    odom_att_noise_deg: float = 0.1
    fov_deg: float = 70.0
    fx: float | None = None
    safe_area: bool = True
    time_offset: float = 0.0
    image_format: Literal["png", "jpg"] = "png"
    frame_rate_hz: float = 2.0
    pattern: FlightPattern = "serpentine"
    path_m: float | None = None
    scene_res: float = 0.1
    gt_res: float = 0.25
    sensor_noise: float = 1.5
    criteria: TraversabilityCriteria = field(default_factory=TraversabilityCriteria)

    def __post_init__(self) -> None:
        checks = (
            (self.scene in SCENE_KINDS, f"scene {self.scene!r} unknown; choose one of {', '.join(SCENE_KINDS)}"),
            (isinstance(self.seed, int) and self.seed >= 0, f"seed must be a non-negative integer, got {self.seed!r}"),
            (5.0 <= self.altitude <= 120.0, f"altitude {self.altitude} m outside [5, 120] m"),
            (2 <= self.frames <= 2000, f"frames {self.frames} outside [2, 2000]"),
            (
                16 <= self.width <= 4096 and 16 <= self.height <= 4096,
                f"image size {self.width}x{self.height} outside [16, 4096]",
            ),
            (0 <= self.wind <= 5, f"wind {self.wind} m outside [0, 5] m"),
            (0 <= self.odom_noise <= 5, f"odom_noise {self.odom_noise} m outside [0, 5] m"),
            (0 <= self.odom_bias <= 1, f"odom_bias {self.odom_bias} m/sqrt(s) outside [0, 1]"),
            (0 <= self.odom_att_noise_deg <= 10, f"odom_att_noise_deg {self.odom_att_noise_deg} outside [0, 10]"),
            (10 <= self.fov_deg <= 120, f"fov_deg {self.fov_deg} outside [10, 120] deg"),
            (self.fx is None or self.fx > 0, f"fx {self.fx} must be positive"),
            (abs(self.time_offset) <= 2.0, f"time_offset {self.time_offset} s outside [-2, 2] s"),
            (self.image_format in ("png", "jpg"), f"image_format {self.image_format!r} must be png or jpg"),
            (0.2 <= self.frame_rate_hz <= 20, f"frame_rate_hz {self.frame_rate_hz} outside [0.2, 20]"),
            (self.path_m is None or 1 <= self.path_m <= 1000, f"path_m {self.path_m} outside [1, 1000] m"),
            (0.02 <= self.scene_res <= 0.5, f"scene_res {self.scene_res} m outside [0.02, 0.5]"),
            (self.scene_res <= self.gt_res <= 5, f"gt_res {self.gt_res} m must be within [scene_res, 5]"),
            (0 <= self.sensor_noise <= 50, f"sensor_noise {self.sensor_noise} outside [0, 50]"),
        )
        for ok, msg in checks:
            if not ok:
                raise InputError(f"synth: {msg}")
        ratio = 20.0 / self.frame_rate_hz
        if abs(ratio - round(ratio)) > 1e-9:
            raise InputError(f"synth: frame_rate_hz {self.frame_rate_hz} must divide the 20 Hz odometry rate")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["criteria"] = self.criteria.to_dict()
        return d


@dataclass(frozen=True)
class SynthResult:
    """What :func:`synthesize` made: the bundle folder, timing and size figures."""

    root: Path
    scene_s: float
    render_s: float
    total_s: float
    bytes: int
    frames: int


def camera_for(p: SynthParams) -> CameraModel:
    """Pinhole camera of the bundle (no distortion; principal point at the image centre)."""
    fx = p.fx if p.fx is not None else (p.width / 2) / np.tan(np.radians(p.fov_deg) / 2)
    return CameraModel(
        p.width, p.height, float(fx), float(fx), (p.width - 1) / 2, (p.height - 1) / 2, (), T_BODY_CAMERA
    )


def plan_scene(p: SynthParams) -> tuple[SynthScene, SurveyFlight]:
    """The scene (sized to hold every frame's footprint) and the true flight over it."""
    cam = camera_for(p)
    rng = np.random.default_rng([p.seed, 3, SCENE_KINDS.index(p.scene)])
    path = p.path_m if p.path_m is not None else float(np.clip(p.frames * 1.0, 12.0, 50.0))
    amp = min(3.0, path / 8)
    half_diag = 0.5 * p.altitude * np.hypot(p.width / cam.fx, p.height / cam.fy)
    tilt = np.radians(max(1.0, 4.0 * p.wind) * 3)
    radius = path / 2 + amp + half_diag + p.altitude * np.tan(tilt) + 3 * p.wind + 10.0
    side = float(np.ceil(max(2 * radius, 60.0) / 10) * 10)
    scene = make_scene(p.scene, p.seed, (side, side), p.scene_res, p.safe_area)  # type: ignore[arg-type]
    heading = float(rng.uniform(0, 2 * np.pi))
    centre = scene.entrance_xyz[:2] + rng.uniform(-3, 3, 2)
    spec = FlightSpec(
        centre_xy=(float(centre[0]), float(centre[1])),
        heading_rad=heading,
        altitude_m=p.altitude,
        ground_z=scene.ground_z,
        frames=p.frames,
        frame_rate_hz=p.frame_rate_hz,
        path_m=path,
        pattern=p.pattern,
        amplitude_m=amp,
        wind_m=p.wind,
        seed=p.seed,
    )
    return scene, fly_survey(spec)


def scene_from_bundle(root: str | Path) -> SynthScene:
    """Rebuild the exact :class:`SynthScene` of a synthetic bundle from its ``groundtruth/scene.json``
    (scenes are deterministic), e.g. for the simulated vehicle to render frames at its pose."""
    path = Path(root) / "groundtruth" / "scene.json"
    doc = read_scene(path)
    try:
        sc = doc["scene"]
        return make_scene(doc["kind"], int(doc["seed"]), tuple(sc["size_m"]), float(sc["res_m"]),
                          bool(doc["params"]["safe_area"]))  # fmt: skip
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{path}: not a synthetic scene description: {exc!r}") from exc


def _created(seed: int) -> str:
    return (datetime(2024, 6, 1, 9, 0, 0, tzinfo=UTC) + timedelta(minutes=int(seed) % 500000)).isoformat(
        timespec="seconds"
    )


def synthesize(params: SynthParams, out_dir: str | Path, progress: Callable[[int, int], None] | None = None) -> Path:
    """Write the bundle for ``params`` into ``out_dir`` (created; existing bundle files replaced)
    and return its folder.  ``progress(done, total)`` is called after each rendered frame."""
    return synthesize_with_stats(params, out_dir, progress).root


def synthesize_with_stats(
    params: SynthParams,
    out_dir: str | Path,
    progress: Callable[[int, int], None] | None = None,
    scene_hook: Callable[[SynthScene], SynthScene] | None = None,
    frame_hook: Callable[[np.ndarray, int], np.ndarray] | None = None,
) -> SynthResult:
    """:func:`synthesize`, returning timings and the bundle size as well.

    ``scene_hook`` may repaint the scene (same geometry and classes) before anything is rendered,
    ``frame_hook(rgb, i)`` may alter each rendered frame (e.g. another camera's colours and JPEG)."""
    p = params
    root = Path(out_dir)
    if root.exists() and not root.is_dir():
        raise InputError(f"synth: output {root} exists and is not a folder")
    stale = root / "frames"
    if stale.is_dir() and any(stale.iterdir()):
        for f in stale.iterdir():  # a previous bundle's frames would not be listed in frames.csv
            if f.is_file():
                f.unlink()
    t0 = time.perf_counter()
    scene, flight = plan_scene(p)
    if scene_hook is not None:
        scene = scene_hook(scene)
    cam = camera_for(p)
    truth_full = traversability_truth(scene, p.criteria)
    truth = downsample_truth(truth_full, p.gt_res, p.criteria.classes)
    t_scene = time.perf_counter() - t0

    rng = np.random.default_rng([p.seed, 5])
    site = _SITES[p.seed % len(_SITES)]
    origin = (site[0] + float(rng.uniform(-0.01, 0.01)), site[1] + float(rng.uniform(-0.01, 0.01)), site[2])
    exyz = [float(v) for v in scene.entrance_xyz]
    meta = SurveyMeta(
        vehicle_id="synth-uav",
        created=_created(p.seed),
        origin=origin,
        # no target hint: the entrance is the scene's truth, and a survey must find it (or be told
        # with --target), never read it from the bundle
        notes=f"synthetic {p.scene} scene, seed {p.seed}, altitude {p.altitude:g} m",
        extra={"synthetic": True},
    )
    odom = noisy_odometry(
        flight,
        p.odom_noise,
        p.odom_bias,
        p.odom_att_noise_deg,
        0.05 if p.odom_noise > 0 else 0.0,
        p.time_offset,
        seed=p.seed,
    )
    gt = root / "groundtruth"
    renderer = Renderer(scene)
    t_render = 0.0
    with BundleWriter(root, cam, meta, image_format=p.image_format) as writer:
        writer.add_odometry_batch(odom)
        for i, T in enumerate(flight.T_wc):
            t1 = time.perf_counter()
            rgb, depth, labels = renderer.render(
                T, cam, RenderOptions(noise_std=p.sensor_noise, vignetting=0.15, seed=p.seed * 100003 + i)
            )
            t_render += time.perf_counter() - t1
            if frame_hook is not None:
                rgb = frame_hook(rgb, i)
            writer.add_frame(rgb, float(flight.frame_times[i]), index=i)
            atomic.write_npy(gt / "depth" / f"{i:06d}.npy", depth)
            atomic.write_image(gt / "labels" / f"{i:06d}.png", labels)
            if progress is not None:
                progress(i + 1, len(flight.T_wc))
    write_poses_csv(gt / "poses.csv", np.arange(len(flight.T_wc)), flight.T_wc)
    write_npz_deterministic(
        gt / "terrain.npz",
        x0=np.float64(truth.x0),
        y0=np.float64(truth.y0),
        res=np.float64(truth.res),
        height=truth.height,
        **{"class": truth.class_id},
        traversable=truth.traversable,
        ortho=truth.ortho,
        slope_deg=truth.slope_deg,
        roughness_m=truth.roughness_m,
        clearance_m=truth.clearance_m,
    )
    ent_geo = enu_to_geodetic(np.asarray(exyz), origin)
    scene_doc = {
        "kind": p.scene,
        "seed": p.seed,
        "params": p.to_dict(),
        "entrance": {
            "xyz": exyz,
            "normal": [float(v) for v in scene.entrance_normal],
            "size_m": list(scene.entrance_size_m),
            "lat_lon_alt": [float(v) for v in np.ravel(ent_geo)],
        },
        "altitude_m": p.altitude,
        "ground_z": scene.ground_z,
        "flight": {
            "pattern": p.pattern,
            "path_m": flight.path_length_m,
            "frame_rate_hz": p.frame_rate_hz,
            "odometry_rate_hz": 20.0,
            "frames": p.frames,
        },
        "odometry": {
            "noise_m": p.odom_noise,
            "bias_m_per_sqrt_s": p.odom_bias,
            "att_noise_deg": p.odom_att_noise_deg,
            "time_offset_s": p.time_offset,
            "convention": "odometry stamp = true time + time_offset_s",
        },
        "time_offset_s": p.time_offset,
        "traversability_criteria": p.criteria.to_dict(),
        "scene": {**scene.params, "x0": scene.x0, "y0": scene.y0, "res": scene.res, "shape": list(scene.shape)},
        "terrain_grid": {
            "x0": truth.x0,
            "y0": truth.y0,
            "res": truth.res,
            "shape": list(truth.height.shape),
            "traversable_fraction": float(truth.traversable.mean()),
        },
        "camera": {"fov_deg": p.fov_deg, "fx": cam.fx},
        "seed_digest": hashlib.sha256(repr(p.to_dict()).encode()).hexdigest()[:16],
    }
    atomic.write_json(gt / "scene.json", scene_doc)
    total = time.perf_counter() - t0
    size = sum(f.stat().st_size for f in root.rglob("*") if f.is_file())
    log.info(
        "synth %s seed %d: %d frames in %.1f s (render %.1f s), %.1f MB",
        p.scene,
        p.seed,
        p.frames,
        total,
        t_render,
        size / 1e6,
    )
    return SynthResult(root, t_scene, t_render, total, size, p.frames)
