"""Read-back by meaning: the storage tables against what a real ArduCopter SITL stored."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from mission.autopilot_storage import ARDUPILOT, EXACT, PX4, storage_for
from mission.mission_items import MissionItem, plan_to_items
from perception.types import MissionPlan, Waypoint

ROUNDTRIP = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "sitl" / "mission_roundtrip.json"
FIELDS = ("frame", "command", "param1", "param2", "param3", "param4", "x", "y", "z", "current", "autocontinue")


def _item(seq: int, d: dict) -> MissionItem:
    p = [math.nan if d[f"param{k}"] is None else float(d[f"param{k}"]) for k in range(1, 5)]
    return MissionItem(seq, int(d["frame"]), int(d["command"]), *p, int(d["x"]), int(d["y"]), float(d["z"]),
                       int(d["current"]), int(d["autocontinue"]))


def _rows():
    if not ROUNDTRIP.exists():
        pytest.skip(f"{ROUNDTRIP} not present")
    doc = json.loads(ROUNDTRIP.read_text())
    return [(r["seq"], r["note"], _item(r["seq"], r["sent"]), _item(r["seq"], r["read_back"])) for r in doc["items"]]


def test_every_recorded_row_is_what_the_ardupilot_table_predicts():
    rows = _rows()
    assert len(rows) == 11
    for _, note, sent, back in rows[1:]:  # seq 0 is ArduPilot's own home
        assert ARDUPILOT.difference(sent, back) == "", note
        want = ARDUPILOT.stored(sent)
        assert want.frame == back.frame, note
        for name in ("param1", "param2", "param3", "param4"):
            assert getattr(want, name) == pytest.approx(getattr(back, name), abs=1e-6), (note, name)
        assert abs(want.z - back.z) < 1e-4, note


def test_recorded_rows_differ_when_read_back_exactly():
    """The recorded differences are real: byte-for-byte comparison fails on most rows."""
    differing = [note for _, note, sent, back in _rows()[1:] if EXACT.difference(sent, back)]
    assert len(differing) >= 8


@pytest.mark.parametrize("field,value", [("x", 1), ("y", -1), ("command", 17), ("param1", 1.0), ("param3", 2.0),
                                         ("z", 0.02), ("autocontinue", 0)])
def test_a_change_in_meaning_still_fails(field, value):
    _, _, sent, back = _rows()[4]  # NAV_LOITER_TIME, 5 s at 4.96 m
    changed = back.__class__(**{**back.__dict__, field: getattr(back, field) + value if field != "autocontinue"
                                else value})
    assert ARDUPILOT.difference(sent, changed) != ""


def test_frames_fold_only_within_their_class():
    wp = MissionItem(1, 6, 16, z=10.0, x=1, y=2)
    assert ARDUPILOT.difference(wp, MissionItem(1, 3, 16, z=10.0, x=1, y=2)) == ""
    assert "frame" in ARDUPILOT.difference(wp, MissionItem(1, 0, 16, z=10.0, x=1, y=2))  # relative ≠ AMSL
    assert "frame" in ARDUPILOT.difference(wp, MissionItem(1, 10, 16, z=10.0, x=1, y=2))  # relative ≠ terrain
    assert PX4.difference(MissionItem(1, 3, 16, z=10.0), MissionItem(1, 6, 16, z=10.0)) == ""
    assert "frame" in EXACT.difference(wp, MissionItem(1, 3, 16, z=10.0, x=1, y=2))


def test_altitude_within_a_centimetre_not_more():
    wp = MissionItem(1, 6, 16, z=8.020927)
    assert ARDUPILOT.difference(wp, MissionItem(1, 3, 16, z=8.02)) == ""
    assert "z" in ARDUPILOT.difference(wp, MissionItem(1, 3, 16, z=8.04))
    assert "z" in ARDUPILOT.difference(wp, MissionItem(1, 3, 16, z=7.99))


def test_px4_keeps_floats_and_nan_yaw():
    wp = MissionItem(1, 6, 16, 2.5, 1.5, 0.0, math.nan, 1, 2, 12.3456)
    assert PX4.difference(wp, MissionItem(1, 6, 16, 2.5, 1.5, 0.0, math.nan, 1, 2, float(np.float32(12.3456)))) == ""
    assert "param1" in PX4.difference(wp, MissionItem(1, 6, 16, 2.0, 1.5, 0.0, math.nan, 1, 2, 12.3456))
    assert PX4.not_honoured(wp) == []


def test_parameters_ardupilot_drops_are_reported_not_trusted():
    wp = MissionItem(3, 6, 16, 2.5, 1.5, 0.0, math.nan, 1, 2, 12.0)
    dropped = ARDUPILOT.not_honoured(wp)
    assert any("hold time" in m for m in dropped) and any("acceptance radius" in m for m in dropped)
    assert not any("yaw" in m for m in dropped)  # NaN yaw: 'no change', as not storing it


def test_our_missions_send_nothing_an_autopilot_drops():
    wps = (Waypoint(np.array([0.0, 0.0, 20.0]), 5.0, hold_s=2.5), Waypoint(np.array([10.0, 5.0, 6.0]), 2.0))
    for action in ("winch", "land"):
        items = plan_to_items(MissionPlan(wps, action), (47.4, 8.5, 488.0), include_home=True)
        for table in (ARDUPILOT, PX4):
            assert [m for it in items[1:] for m in table.not_honoured(it)] == [], (action, table.name)
            assert all(table.difference(it, table.stored(it)) == "" for it in items)


def test_storage_for_flavour():
    assert storage_for("ardupilot") is ARDUPILOT and storage_for("px4") is PX4 and storage_for("generic") is EXACT
