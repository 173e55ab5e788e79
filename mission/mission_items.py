"""MissionPlan → MAVLink mission items (pure: numbers only, no pymavlink).

Waypoints are world ENU metres about the vehicle's EKF origin ``origin = (lat_deg, lon_deg,
alt_m)``; items use ``MAV_FRAME_GLOBAL_RELATIVE_ALT_INT`` (lat/lon in 1e-7 degrees, altitude
relative to home).  Sequence: [home (ArduPilot only, seq 0)] then per waypoint a
``DO_CHANGE_SPEED`` when the speed changes and a ``NAV_WAYPOINT``; the last waypoint (the hover
point above the zone) becomes ``NAV_LOITER_TIME``; then the deployment: ``DO_WINCH`` (lower the
UGV by ``winch_length_m``) followed by a ``NAV_LOITER_TIME`` that holds while the cable pays out,
or ``NAV_LAND`` at the zone.  Parameters ArduPilot reads are never NaN (it rejects such items);
hold and loiter times are whole seconds, rounded up (ArduPilot stores no fraction, and a vehicle
must never hold shorter than planned); no parameter an autopilot drops (a waypoint's acceptance
radius, see :mod:`mission.autopilot_storage`) is sent as if it took effect.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.errors import InputError
from perception.geometry import enu_to_geodetic
from perception.types import MissionPlan

__all__ = [
    "MissionItem",
    "plan_to_items",
    "MAV_CMD_NAV_WAYPOINT",
    "MAV_CMD_NAV_LOITER_TIME",
    "MAV_CMD_NAV_LAND",
    "MAV_CMD_DO_CHANGE_SPEED",
    "MAV_CMD_DO_WINCH",
    "MAV_FRAME_GLOBAL",
    "MAV_FRAME_GLOBAL_RELATIVE_ALT_INT",
]

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_LOITER_TIME = 19
MAV_CMD_NAV_LAND = 21
MAV_CMD_DO_CHANGE_SPEED = 178
MAV_CMD_DO_WINCH = 42600
MAV_FRAME_GLOBAL = 0
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
MAV_FRAME_GLOBAL_RELATIVE_ALT_INT = 6
MAV_FRAME_MISSION = 2
WINCH_RELATIVE_LENGTH_CONTROL = 1
SPEED_TYPE_GROUND = 1


@dataclass(frozen=True)
class MissionItem:
    """One ``MISSION_ITEM_INT``: ``x``/``y`` lat/lon × 1e7 (int) or local; ``z`` altitude (m)."""

    seq: int
    frame: int
    command: int
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    current: int = 0
    autocontinue: int = 1
    mission_type: int = 0


def _whole_seconds(t: float) -> float:
    return float(np.ceil(max(float(t), 0.0) - 1e-9))


def plan_to_items(
    plan: MissionPlan,
    origin: tuple[float, float, float],
    *,
    home_alt_m: float | None = None,
    include_home: bool = False,
    home: tuple[float, float, float] | None = None,
    deploy_action: str | None = None,
    winch_length_m: float = 4.5,
    winch_rate_m_s: float = 0.5,
    settle_s: float = 5.0,
) -> list[MissionItem]:
    """Mission items for ``plan`` about the EKF ``origin`` (WGS84 lat_deg, lon_deg, alt_m).

    ``home_alt_m`` is home's altitude (AMSL m) that relative altitudes refer to (default: the
    origin's); ``include_home`` puts ``home`` (default the origin) as seq 0 (ArduPilot).
    ``deploy_action`` overrides ``plan.action`` ("winch" | "land").
    """
    if not plan.waypoints:
        raise InputError("mission plan has no waypoints")
    lat0, lon0, alt0 = (float(v) for v in origin)
    if not (np.isfinite([lat0, lon0, alt0]).all() and abs(lat0) <= 90 and abs(lon0) <= 180):
        raise InputError(f"vehicle origin {origin} is not a valid WGS84 position")
    action = deploy_action or plan.action
    if action not in ("winch", "land"):
        raise InputError(f"deploy action must be 'winch' or 'land', got {action!r}")
    home_alt = alt0 if home_alt_m is None else float(home_alt_m)
    pos = np.stack([np.asarray(w.pos_enu_m, dtype=np.float64) for w in plan.waypoints])
    if pos.shape[1] != 3 or not np.all(np.isfinite(pos)):
        raise InputError(f"mission plan waypoints must be finite (N, 3) ENU, got shape {pos.shape}")
    geo = np.atleast_2d(enu_to_geodetic(pos, (lat0, lon0, alt0)))
    lat_e7 = np.round(geo[:, 0] * 1e7).astype(np.int64)
    lon_e7 = np.round(geo[:, 1] * 1e7).astype(np.int64)
    alt_rel = geo[:, 2] - home_alt

    items: list[MissionItem] = []

    def add(**kw) -> None:
        items.append(MissionItem(seq=len(items), **kw))

    if include_home:
        h = home or (lat0, lon0, alt0)
        add(frame=MAV_FRAME_GLOBAL, command=MAV_CMD_NAV_WAYPOINT, x=round(h[0] * 1e7), y=round(h[1] * 1e7),
            z=float(h[2]))
    speed = None
    last = len(plan.waypoints) - 1
    for i, wp in enumerate(plan.waypoints):
        if not (np.isfinite(wp.speed_m_s) and wp.speed_m_s > 0):
            raise InputError(f"waypoint {i}: speed_m_s must be positive, got {wp.speed_m_s}")
        if speed is None or abs(wp.speed_m_s - speed) > 1e-3:
            speed = float(wp.speed_m_s)
            add(frame=MAV_FRAME_MISSION, command=MAV_CMD_DO_CHANGE_SPEED, param1=SPEED_TYPE_GROUND, param2=speed,
                param3=-1.0, param4=0.0)
        common = dict(frame=MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, x=int(lat_e7[i]), y=int(lon_e7[i]), z=float(alt_rel[i]))
        hold = _whole_seconds(wp.hold_s)
        if i == last:
            # The hover point: loiter there (param4 = 0: ArduPilot rejects NaN x-track).
            add(command=MAV_CMD_NAV_LOITER_TIME, param1=max(hold, _whole_seconds(settle_s)), param2=0.0, param3=0.0,
                param4=0.0, **common)
        else:
            add(command=MAV_CMD_NAV_WAYPOINT, param1=hold, param2=0.0, param3=0.0, param4=0.0, **common)
    hover = dict(frame=MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, x=int(lat_e7[-1]), y=int(lon_e7[-1]))
    if action == "winch":
        add(frame=MAV_FRAME_MISSION, command=MAV_CMD_DO_WINCH, param1=1.0, param2=WINCH_RELATIVE_LENGTH_CONTROL,
            param3=float(winch_length_m), param4=float(winch_rate_m_s))
        add(command=MAV_CMD_NAV_LOITER_TIME, param1=_whole_seconds(winch_length_m / winch_rate_m_s + settle_s),
            param4=0.0, z=float(alt_rel[-1]), **hover)
    else:
        zone_xy = pos[-1, :2] if plan.zone is None else np.asarray(plan.zone.xyz, dtype=np.float64)[:2]
        g = enu_to_geodetic(np.array([zone_xy[0], zone_xy[1], 0.0]), (lat0, lon0, alt0))
        add(frame=MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command=MAV_CMD_NAV_LAND, param4=0.0,
            x=round(float(g[0]) * 1e7), y=round(float(g[1]) * 1e7), z=0.0)
    return items
