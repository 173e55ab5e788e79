"""Settings of the simulated vehicle (frozen, validated with exceptions, never ``assert``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from perception.errors import InputError

__all__ = ["SimConfig", "CMAC_ORIGIN"]

#: ArduPilot SITL's default home (CMAC, Canberra): lat, lon (deg), alt (m AMSL).
CMAC_ORIGIN: tuple[float, float, float] = (-35.3632621, 149.1652374, 584.09)


@dataclass(frozen=True)
class SimConfig:
    """Everything :class:`mission.sim.vehicle.SimVehicle` needs.

    Links are pymavlink URIs as the sim sees them (``udpin:127.0.0.1:14550`` listens and answers
    whoever spoke last; ``udpout:`` sends to a listener). ``speedup`` multiplies the vehicle's
    motion while every clock (``time_boot_ms``, TIMESYNC, frame times) stays on the wall clock,
    so a companion's time mapping still holds. Speeds in m/s, accelerations in m/s², angles in
    degrees, rates in Hz, probabilities in [0, 1].
    """

    connect: str = "udpin:127.0.0.1:14555"
    gcs: str | None = None
    scene: Path | None = None
    frames_dir: Path | None = None
    system_id: int = 1
    component_id: int = 1
    companion_component_id: int = 191
    origin: tuple[float, float, float] | None = None  # default: the scene's survey.json, else CMAC
    heading_deg: float = 0.0
    speedup: float = 1.0
    loss: float = 0.0
    dup: float = 0.0
    seed: int = 0
    # flight envelope (ArduCopter-like defaults: WPNAV_SPEED 10 m/s is above what a survey needs)
    max_speed_h_m_s: float = 5.0
    max_speed_up_m_s: float = 2.5
    max_speed_down_m_s: float = 1.5
    max_accel_m_s2: float = 2.5
    wp_radius_m: float = 0.5
    land_speed_m_s: float = 0.5
    tilt_from_accel: bool = True
    physics_hz: float = 50.0
    # telemetry
    deny_odometry: bool = False  # ArduPilot denies SET_MESSAGE_INTERVAL for ODOMETRY (result DENIED)
    mission_request_int: bool = False  # ArduPilot answers MISSION_COUNT with MISSION_REQUEST
    strict_readback: bool = False  # PX4/MAVSDK: read-back items served only in sequence
    ekf_ready_after_s: float = 0.0  # ArduPilot SITL: ~40 s before LOCAL_POSITION_NED starts
    pos_noise_m: float = 0.0
    vel_noise_m_s: float = 0.0
    att_noise_deg: float = 0.0
    timesync_period_s: float = 10.0  # autopilot-initiated TIMESYNC requests (ArduPilot sends them); 0 = off
    mission_item_timeout_s: float = 1.0  # re-request an item not received within this
    mission_upload_timeout_s: float = 8.0  # abandon an upload silent this long
    disarm_resets_mission: bool = True  # ArduPilot: spurious MISSION_ITEM_REACHED after disarm
    land_disarm_delay_s: float = 2.0
    # start state and the scripted survey
    start_airborne: bool = False  # armed, GUIDED, hovering at the survey altitude above the origin
    survey_on_trigger: bool = True  # a routed MAV_CMD_USER_1 starts the built-in survey flight
    survey_altitude_m: float | None = None  # default: the scene's camera height, else 20 m
    survey_speed_m_s: float | None = None  # default: fitted to the trigger's survey seconds
    survey_area_enu_m: tuple[float, float, float, float] | None = None  # xmin, xmax, ymin, ymax
    survey_sidelap: float = 0.6
    # camera
    camera_hz: float = 2.0
    camera_only_airborne: bool = True
    image_format: str = "png"
    poses_csv: Path | None = None  # optional ground-truth log: index, t (wall s), T_wc row-major
    truth_dir: Path | None = None  # optional per-frame sidecar truth (mission.sim.truth); never frames_dir
    extra_streams: dict[int, float] = field(default_factory=dict)  # msg id -> Hz, on every link at start

    def __post_init__(self) -> None:
        def bad(name: str, value: object, why: str) -> InputError:
            return InputError(f"sim config {name}={value!r}: {why}")

        for name in ("speedup", "max_speed_h_m_s", "max_speed_up_m_s", "max_speed_down_m_s", "max_accel_m_s2",
                     "wp_radius_m", "land_speed_m_s", "physics_hz", "camera_hz", "mission_item_timeout_s",
                     "mission_upload_timeout_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise bad(name, v, "must be a positive finite number")
        for name in ("loss", "dup", "survey_sidelap"):
            v = getattr(self, name)
            if not (0.0 <= v < 1.0):
                raise bad(name, v, "must be in [0, 1)")
        for name in ("pos_noise_m", "vel_noise_m_s", "att_noise_deg", "ekf_ready_after_s", "timesync_period_s",
                     "land_disarm_delay_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise bad(name, v, "must be >= 0")
        for name in ("system_id", "component_id", "companion_component_id"):
            v = getattr(self, name)
            if not (1 <= int(v) <= 255):
                raise bad(name, v, "must be a MAVLink id 1..255")
        if self.survey_altitude_m is not None and not self.survey_altitude_m > 0:
            raise bad("survey_altitude_m", self.survey_altitude_m, "must be positive")
        if (self.truth_dir is not None and self.frames_dir is not None
                and Path(self.truth_dir).resolve() == Path(self.frames_dir).resolve()):
            raise bad("truth_dir", self.truth_dir, "must not be the watched frames folder")
        if self.image_format not in ("png", "jpg"):
            raise bad("image_format", self.image_format, "must be png or jpg")
        if self.origin is not None and len(self.origin) != 3:
            raise bad("origin", self.origin, "must be (lat_deg, lon_deg, alt_m)")
        if self.survey_area_enu_m is not None:
            x0, x1, y0, y1 = self.survey_area_enu_m
            if not (x1 > x0 and y1 > y0):
                raise bad("survey_area_enu_m", self.survey_area_enu_m, "must be xmin < xmax, ymin < ymax")
