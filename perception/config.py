"""The one validated configuration: every paper parameter with its default and unit.

Defaults follow Lee et al. ("Seeing Where to Deploy") where the paper gives a value and are
otherwise chosen for a ~1 m UGV lowered from a small multirotor.  Files are YAML or TOML;
unknown keys and out-of-range values are a :class:`ConfigError` naming the key.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Literal, get_args

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from perception.errors import ConfigError
from perception.types import TERRAIN_CLASSES

__all__ = [
    "Config",
    "CaptureConfig",
    "ScaleConfig",
    "ReconstructionConfig",
    "SegmentationConfig",
    "TraversabilityConfig",
    "ZoneConfig",
    "PlannerConfig",
    "MissionConfig",
    "MqttConfig",
    "load_config",
    "Oracle",
    "ORACLES",
]

#: Perception stages ``dropzone survey --oracle`` can replace with a bundle's ground truth.
Oracle = Literal["geometry", "semantics", "all"]
ORACLES: tuple[str, ...] = get_args(Oracle)

Pos = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]
Unit = Annotated[float, Field(ge=0, le=1)]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


class CaptureConfig(_Section):
    """Frame/odometry capture during a survey."""

    max_odometry_gap_s: Pos = Field(0.5, description="refuse a frame whose nearest odometry sample is further (s)")
    max_jump_m: Pos = Field(5.0, description="flag odometry steps longer than this between samples (m)")
    odometry_buffer_s: Pos = Field(600.0, description="odometry history kept in memory (s)")
    min_good_frames: Annotated[int, Field(ge=3)] = Field(8, description="frames needed to process a survey")
    odometry_timeout_s: Pos = Field(2.0, description="odometry silence that stops a capture (s)")
    max_pending_frames: Annotated[int, Field(ge=1)] = Field(32, description="frames held waiting for odometry")
    min_frame_contrast: NonNeg = Field(3.0, description="frames with a lower pixel std (grey levels) are blank")


class ScaleConfig(_Section):
    """Metric grounding: Sim(3) from relative displacements (paper Sec. IV-A.2)."""

    strides: tuple[int, ...] = Field((1, 2, 4, 8), description="displacement strides η (frames)")
    robust: bool = Field(True, description="IRLS with a Cauchy weight instead of plain Umeyama")
    robust_scale_m: Pos | None = Field(
        None, description="Cauchy kernel width for displacement residuals (m); null: sized from the odometry noise")
    kernel_noise_factor: Pos = Field(
        2.0, description="automatic kernel width = this × the displacement residual the odometry noise explains")
    min_kernel_m: Pos = Field(0.25, description="floor of the automatic kernel width "
                                                "(reconstruction noise, frame-stamp jitter) (m)")
    min_inlier_ratio: Unit = Field(0.5, description="refuse the fit when fewer displacements are inliers")
    min_inliers: Annotated[int, Field(ge=3)] = Field(12, description="refuse the fit with fewer inlier displacements")
    max_residual_ratio: Pos = Field(
        0.25, description="refuse when the inlier residual RMS exceeds this share of the displacement RMS")
    max_gravity_check_deg: Pos = Field(
        10.0, description="refuse when the fitted rotation tilts the reconstruction's gravity further (deg)")
    min_displacement_m: Pos = Field(2.0, description="total platform path needed for observable scale (m)")
    min_noise_ratio: Pos = Field(10.0, description="path length must exceed odometry noise by this factor")
    estimate_time_offset: bool = Field(False, description="estimate a constant odometry clock offset")
    max_time_offset_s: NonNeg = Field(0.5, description="search range of the time offset (±s)")

    @field_validator("strides")
    @classmethod
    def _strides_positive(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if not v or any(s < 1 for s in v) or len(set(v)) != len(v):
            raise ValueError(f"strides must be distinct positive integers, got {v}")
        return tuple(sorted(v))


class ReconstructionConfig(_Section):
    """Multi-view reconstruction backend selection."""

    backend: str = Field("classical", description="registry name: classical | vggt")
    working_width: Annotated[int, Field(ge=64)] = Field(640, description="image width processed (px)")
    checkpoint: Path | None = Field(None, description="local neural checkpoint (.pt/.safetensors); never downloaded")
    device: str = Field("auto", description="torch device for neural backends: auto | cpu | cuda")


class SegmentationConfig(_Section):
    """Keyframe-driven instance discovery (paper Sec. IV-A.1)."""

    backend: str = Field("classical", description="registry name: classical | sam | sam2")
    keyframe_delta: Unit = Field(0.25, description="δ: new keyframe when the uncovered ratio rises by this")
    nms_iou: Unit = Field(0.5, description="Mask-NMS overlap above which the weaker proposal is dropped")
    covered_drop: Unit = Field(0.7, description="drop a proposal when this share of it is already explained")
    voxel_m: Pos = Field(0.1, description="semantic cloud voxel size (m)")
    min_depth_conf: Unit = Field(0.5, description="pixels with lower depth confidence are not lifted to 3D")
    medoid_max_points: Annotated[int, Field(ge=1)] = Field(5000, description="exact medoid up to this many points")
    checkpoint: Path | None = Field(None, description="local SAM/SAM 2 checkpoint")
    terrain_model: Path | None = Field(None, description="terrain classifier weights (default: shipped)")


def _default_tau() -> dict[int, float]:
    # τ = 0 for gravel, rock, water, vegetation, structure, vehicle, opening (DESIGN.md).
    return {0: 0.3, 1: 1.0, 2: 0.8, 3: 0.9, 4: 0.0, 5: 0.0, 6: 0.0, 7: 0.0, 8: 0.0, 9: 0.0, 10: 0.0}


class TraversabilityConfig(_Section):
    """Geometric–semantic BEV traversability (paper Sec. IV-B, eqs. 8–16)."""

    d_res: Pos = Field(0.25, description="BEV cell size d_res (m)")
    k: Annotated[int, Field(ge=3)] = Field(5, description="PCA slope neighbourhood k (cells, odd)")
    k_prime: Annotated[int, Field(ge=3)] = Field(9, description="roughness neighbourhood k' (cells, odd)")
    s_soft_deg: NonNeg = Field(10.0, description="slope where T_slope starts to fall (deg)")
    s_hard_deg: Pos = Field(25.0, description="slope where T_slope reaches 0 (deg)")
    sigma_soft_m: NonNeg = Field(0.03, description="roughness where T_rough starts to fall (m)")
    sigma_hard_m: Pos = Field(0.10, description="roughness where T_rough reaches 0 (m)")
    d_soft_m: Pos = Field(1.5, description="clearance above which T_clear = 1 (m)")
    d_hard_m: NonNeg = Field(0.5, description="clearance below which T_clear = 0 (m)")
    step_m: Pos = Field(0.25, description="height step between neighbours that makes a cell a hazard (m)")
    certify_slope_deg: Pos = Field(15.0, description="steepest slope geometry certifies for a landing footprint (deg)")
    max_bump_m: Pos = Field(
        0.08, description="wheel-scale roughness: largest |h - 3x3 mean| geometry certifies (m)")
    min_geo_conf: Unit = Field(0.5, description="depth confidence below which geometry certifies nothing")
    uncertified_max: Annotated[float, Field(ge=0, lt=0.5)] = Field(
        0.25, description="ceiling of the ranking score T_geo of a known cell geometry does not certify "
                          "(this × S × depth-confidence share; 0: the hard 0); below zones.ugv_min_T")
    w_s: Unit = Field(0.4, description="weight of T_slope in T_geo")
    w_r: Unit = Field(0.3, description="weight of T_rough in T_geo")
    w_c: Unit = Field(0.3, description="weight of T_clear in T_geo")
    alpha: Unit = Field(0.5, description="α: T = T_geo · T_sem^(1-α) · p_conf (1: geometry alone)")
    tau: dict[int, Unit] = Field(default_factory=_default_tau, description="τ: semantic compatibility per class id")
    obstacle_classes: tuple[int, ...] = Field(
        (5, 6, 7, 8, 9, 10), description="classes that occupy a cell for clearance"
    )

    @field_validator("k", "k_prime")
    @classmethod
    def _odd(cls, v: int) -> int:
        if v % 2 == 0:
            raise ValueError(f"neighbourhood size must be odd, got {v}")
        return v

    @field_validator("tau")
    @classmethod
    def _tau_classes(cls, v: dict[int, float]) -> dict[int, float]:
        unknown = set(v) - set(TERRAIN_CLASSES)
        if unknown:
            raise ValueError(f"tau has unknown class ids {sorted(unknown)}")
        return {**_default_tau(), **v}

    @model_validator(mode="after")
    def _consistent(self) -> TraversabilityConfig:
        if abs(self.w_s + self.w_r + self.w_c - 1.0) > 1e-6:
            raise ValueError(f"w_s + w_r + w_c must be 1, got {self.w_s + self.w_r + self.w_c:.6f}")
        if self.s_soft_deg >= self.s_hard_deg:
            raise ValueError("s_soft_deg must be below s_hard_deg")
        if self.sigma_soft_m >= self.sigma_hard_m:
            raise ValueError("sigma_soft_m must be below sigma_hard_m")
        if self.d_hard_m >= self.d_soft_m:
            raise ValueError("d_hard_m must be below d_soft_m")
        if self.k_prime < self.k:
            raise ValueError("k_prime must be at least k")
        return self


class ZoneConfig(_Section):
    """Deployment-zone selection and UGV reachability (paper Sec. IV-B.4)."""

    T_th: Unit = Field(0.6, description="T_th: minimum traversability of a candidate cell")
    r_max_m: Pos = Field(15.0, description="r_max: search radius around the target (m)")
    lam: Unit = Field(0.3, description="λ: proximity weight in J = (1-λ)T + λ(1 - d/r_max)")
    top_k: Annotated[int, Field(ge=1, le=10)] = Field(3, description="K: zones kept")
    separation_m: NonNeg = Field(2.0, description="minimum distance between kept zones (m)")
    footprint_radius_m: Pos = Field(0.6, description="landing footprint radius that must be safe (m)")
    landing_error_m: NonNeg = Field(0.6, description="the UAV's landing error: a zone's T is the mean over "
                                           "its footprint widened by this, so zones in the middle of good "
                                           "ground rank above those at its edge (m)")
    entrance_keepout_m: NonNeg = Field(4.0, description="no zone centre nearer the entrance point: the "
                                              "footprint (0.6 m), half a mouth (0.75 m), the hardware beside "
                                              "it (collar, lid, headwall: 1 m), its position error (1 m), the "
                                              "UAV's landing error (0.6 m) (m)")
    ugv_half_width_m: Pos = Field(0.3, description="UGV half-width used to inflate obstacles (m)")
    ugv_min_T: Unit = Field(0.5, description="cells below this T are impassable for the UGV (DESIGN.md: a cell is "
                             "traversable when T > 0.5)")
    ugv_max_slope_deg: Pos = Field(20.0, description="steepest slope the UGV may drive (deg)")
    ugv_max_path_m: Pos = Field(60.0, description="longest acceptable UGV path (m)")
    ugv_min_turn_radius_m: NonNeg = Field(0.3, description="minimum turning radius of the UGV path (m)")
    entrance_approach_m: NonNeg = Field(5.0, description="UGV goal: passable ground within this distance of "
                                                  "the entrance, the nearest preferred (m)")

    @model_validator(mode="after")
    def _ring(self) -> ZoneConfig:
        if self.entrance_keepout_m >= self.r_max_m:
            raise ValueError(f"entrance_keepout_m ({self.entrance_keepout_m} m) must be below r_max_m "
                             f"({self.r_max_m} m): no zone could be chosen")
        return self


class PlannerConfig(_Section):
    """HALO-like deferred-decision landing trajectory (CasADi)."""

    N: Annotated[int, Field(ge=5, le=200)] = Field(30, description="trajectory knots")
    dt_s: Pos = Field(1.0, description="knot spacing Δt (s)")
    max_speed_h_m_s: Pos = Field(6.0, description="horizontal speed limit (m/s)")
    max_ascent_m_s: Pos = Field(2.5, description="ascent speed limit (m/s)")
    max_descent_m_s: Pos = Field(1.5, description="descent speed limit (m/s)")
    max_tilt_deg: Annotated[float, Field(gt=0, lt=90)] = Field(30.0, description="thrust tilt cone half-angle (deg)")
    min_thrust_g: Annotated[float, Field(gt=0, lt=1)] = Field(0.4, description="lower thrust bound (multiples of g)")
    max_thrust_g: Annotated[float, Field(gt=1)] = Field(1.6, description="upper thrust bound (multiples of g)")
    hover_height_m: Pos = Field(5.0, description="hover height above the zone's terrain (m)")
    min_clearance_m: Pos = Field(3.0, description="altitude floor above the terrain under the path (m)")
    unknown_clearance_m: Pos = Field(10.0, description="altitude floor above the highest known terrain "
                                                       "where the path crosses unknown cells (m); a vehicle "
                                                       "starting below it climbs out at 0.8 of the ascent limit")
    time_weight: NonNeg = Field(0.2, description="w_time: cost of each metre still to go per second, against "
                                                 "(m/s²)²·s of effort; 0 = minimum effort, fixed arrival time")
    geofence_radius_m: Pos = Field(300.0, description="horizontal geofence about the origin (m)")
    ddto_epsilon: NonNeg = Field(0.2, description="ε_j: each branch may cost at most (1+ε) its own optimum")
    solver: Literal["ipopt", "osqp"] = Field("ipopt", description="NLP solver (CasADi plugin)")
    waypoint_tolerance_m: Pos = Field(0.5, description="max deviation of the decimated waypoint path (m)")


class MqttConfig(_Section):
    """MQTT bridge (aiomqtt)."""

    url: str | None = Field(None, description="mqtt://user:pass@host:port or mqtts://...; None disables")
    ca_file: Path | None = None
    cert_file: Path | None = None
    key_file: Path | None = None
    max_payload_bytes: Annotated[int, Field(ge=64)] = Field(4096, description="larger command payloads are refused")
    keepalive_s: Annotated[int, Field(ge=1, le=3600)] = Field(10, description="MQTT keepalive; the broker sends "
                                                               "the Last-Will after 1.5x this without traffic (s)")
    reconnect_initial_s: Pos = Field(0.5, description="first reconnect delay; doubles per failure, with jitter (s)")
    reconnect_max_s: Pos = Field(30.0, description="longest reconnect delay (s)")
    status_period_s: NonNeg = Field(0.2, description="least time between progress-only status messages (s); "
                                                     "state transitions are always sent")


class MissionConfig(_Section):
    """Companion daemon and autopilot link."""

    vehicle_id: str = Field("uav1", pattern=r"^[A-Za-z0-9_-]{1,32}$", description="MQTT topic id of this vehicle")
    component_id: Annotated[int, Field(ge=1, le=255)] = Field(191, description="our MAVLink component id")
    gcs_system_ids: tuple[int, ...] = Field((255,), description="ground stations allowed to command")
    heartbeat_hz: Pos = Field(1.0, description="own HEARTBEAT rate (Hz)")
    odometry_rate_hz: Pos = Field(20.0, description="requested odometry stream rate (Hz)")
    link_timeout_s: Pos = Field(3.0, description="heartbeat silence that counts as link loss (s)")
    upload_item_timeout_s: Pos = Field(1.0, description="wait per mission item request (s)")
    upload_retries: Annotated[int, Field(ge=0)] = Field(5, description="retries per upload step")
    deploy_action: Literal["winch", "land"] = Field("winch", description="action at the hover point")
    winch_length_m: Pos = Field(4.5, description="cable length for MAV_CMD_DO_WINCH (m)")
    on_upload_failure: Literal["keep", "clear"] = Field("keep", description="previous mission after a failed upload")
    stage_budget_s: Pos = Field(300.0, description="time budget per processing stage (s)")
    live_processing: bool = Field(True, description="extract and match features and register checkpoints "
                                                    "while capturing (live worker); false: all processing "
                                                    "after the capture")
    survey_dir: Path = Field(Path("surveys"), description="where captured bundles are written")
    signing_key_file: Path | None = Field(None, description="MAVLink 2 signing key; commands must be signed when set")
    mqtt: MqttConfig = Field(default_factory=MqttConfig)


class Config(_Section):
    """Everything dropzone reads from a config file."""

    capture: CaptureConfig = Field(default_factory=CaptureConfig)
    scale: ScaleConfig = Field(default_factory=ScaleConfig)
    reconstruction: ReconstructionConfig = Field(default_factory=ReconstructionConfig)
    segmentation: SegmentationConfig = Field(default_factory=SegmentationConfig)
    traversability: TraversabilityConfig = Field(default_factory=TraversabilityConfig)
    zones: ZoneConfig = Field(default_factory=ZoneConfig)
    planner: PlannerConfig = Field(default_factory=PlannerConfig)
    mission: MissionConfig = Field(default_factory=MissionConfig)

    @model_validator(mode="after")
    def _uncertified_impassable(self) -> Config:
        # Uncertified cells get a ranking score up to uncertified_max (so do their fused T): below
        # ugv_min_T the UGV planner still treats them as impassable, as it did when they were 0.
        if self.traversability.uncertified_max >= self.zones.ugv_min_T:
            raise ValueError(f"traversability.uncertified_max ({self.traversability.uncertified_max}) must be "
                             f"below zones.ugv_min_T ({self.zones.ugv_min_T}): the UGV must never drive on a "
                             "cell geometry did not certify")
        return self

    def dump(self) -> dict:
        """JSON/YAML-ready dict of the effective configuration."""
        return self.model_dump(mode="json")


def _format_validation(exc: ValidationError, source: str) -> str:
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "<root>"
        parts.append(f"{loc}: {err['msg']}")
    return f"{source}: invalid config: " + "; ".join(parts)


def load_config(path: str | Path | None = None, **overrides: object) -> Config:
    """Config from a YAML (``.yaml``/``.yml``) or TOML (``.toml``) file, or the defaults.

    ``overrides`` are top-level sections merged over the file (used by the CLI).
    """
    data: dict = {}
    source = "defaults"
    if path is not None:
        p = Path(path)
        source = str(p)
        try:
            text = p.read_text()
        except OSError as exc:
            raise ConfigError(f"{p}: cannot read config: {exc.strerror}") from exc
        try:
            if p.suffix == ".toml":
                data = tomllib.loads(text)
            elif p.suffix in (".yaml", ".yml"):
                data = yaml.safe_load(text) or {}
            else:
                raise ConfigError(f"{p}: config must be .yaml, .yml or .toml")
        except (yaml.YAMLError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"{p}: cannot parse config: {exc}") from exc
        if not isinstance(data, dict):
            raise ConfigError(f"{p}: config must be a mapping at the top level")
    for key, value in overrides.items():
        if not isinstance(value, dict):
            raise ConfigError(f"override {key!r} must be a mapping of fields, got {type(value).__name__}: {value!r}")
        current = data.get(key, {})
        if not isinstance(current, dict):
            raise ConfigError(f"{source}: section {key!r} must be a mapping, got {type(current).__name__}: {current!r}")
        data[key] = {**current, **value}
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_validation(exc, source)) from exc
