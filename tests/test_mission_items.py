"""MissionPlan → MAVLink items: frames, ENU→WGS84 about the origin, hover, deployment, home."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mission import mission_items as mi
from perception.errors import InputError
from perception.geometry import geodetic_to_enu
from perception.types import MissionPlan, Waypoint, Zone

ORIGIN = (47.397742, 8.545594, 488.0)


def _plan(action="winch"):
    wps = (Waypoint(np.array([0.0, 0.0, 20.0]), 5.0), Waypoint(np.array([30.0, 40.0, 15.0]), 5.0),
           Waypoint(np.array([50.0, 60.0, 8.0]), 2.0, hold_s=3.0))
    zone = Zone(0, np.array([50.5, 60.5, 0.2]), 0.9, 0.8, True)
    return MissionPlan(wps, action, zone)


def test_winch_sequence_and_positions():
    items = mi.plan_to_items(_plan(), ORIGIN, winch_length_m=4.0, winch_rate_m_s=0.5)
    cmds = [i.command for i in items]
    assert cmds == [mi.MAV_CMD_DO_CHANGE_SPEED, mi.MAV_CMD_NAV_WAYPOINT, mi.MAV_CMD_NAV_WAYPOINT,
                    mi.MAV_CMD_DO_CHANGE_SPEED, mi.MAV_CMD_NAV_LOITER_TIME, mi.MAV_CMD_DO_WINCH,
                    mi.MAV_CMD_NAV_LOITER_TIME]
    assert [i.seq for i in items] == list(range(len(items)))
    wp = items[2]
    assert wp.frame == mi.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    back = geodetic_to_enu(wp.x / 1e7, wp.y / 1e7, ORIGIN[2] + wp.z, ORIGIN)
    np.testing.assert_allclose(back, [30.0, 40.0, 15.0], atol=0.02)  # 1e-7 deg ≈ 1 cm
    hover = items[4]
    assert hover.param1 == 5.0 and hover.param4 == 0.0  # hold max(3, settle 5); never NaN
    assert items[3].param2 == 2.0
    winch = items[5]
    assert (winch.param1, winch.param2, winch.param3, winch.param4) == (1.0, 1.0, 4.0, 0.5)
    assert items[6].param1 == pytest.approx(4.0 / 0.5 + 5.0) and (items[6].x, items[6].y) == (hover.x, hover.y)
    for it in items:
        assert not any(math.isnan(p) for p in (it.param1, it.param2, it.param3, it.param4))


def test_land_at_zone_and_home_item_for_ardupilot():
    home = (47.3978, 8.5456, 490.0)
    items = mi.plan_to_items(_plan("land"), ORIGIN, include_home=True, home=home, home_alt_m=490.0)
    assert items[0].frame == mi.MAV_FRAME_GLOBAL and items[0].x == round(home[0] * 1e7) and items[0].z == 490.0
    land = items[-1]
    assert land.command == mi.MAV_CMD_NAV_LAND and land.z == 0.0
    back = geodetic_to_enu(land.x / 1e7, land.y / 1e7, ORIGIN[2], ORIGIN)
    np.testing.assert_allclose(back[:2], [50.5, 60.5], atol=0.02)
    # relative altitudes refer to home (2 m above the origin): 20 m ENU up → 18 m above home
    assert items[2].z == pytest.approx(18.0, abs=0.01)


def test_config_action_overrides_plan_and_bad_input():
    items = mi.plan_to_items(_plan("winch"), ORIGIN, deploy_action="land")
    assert items[-1].command == mi.MAV_CMD_NAV_LAND
    with pytest.raises(InputError, match="deploy action"):
        mi.plan_to_items(_plan(), ORIGIN, deploy_action="drop")
    with pytest.raises(InputError, match="origin"):
        mi.plan_to_items(_plan(), (95.0, 0.0, 0.0))
    with pytest.raises(InputError, match="no waypoints"):
        mi.plan_to_items(MissionPlan((), "land"), ORIGIN)
    bad = MissionPlan((Waypoint(np.array([0.0, 0.0, 10.0]), 0.0),), "land")
    with pytest.raises(InputError, match="speed_m_s"):
        mi.plan_to_items(bad, ORIGIN)
