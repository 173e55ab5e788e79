"""Autopilot-side mission protocol and the AUTO executor of the simulated vehicle (no sockets)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from mission.sim.mission import (
    DO_CHANGE_SPEED,
    DO_WINCH,
    NAV_LAND,
    NAV_LOITER_TIME,
    NAV_WAYPOINT,
    MissionRunner,
    SimItem,
    validate_item,
)
from mission.sim.mission_server import MissionServer, home_item, stored_as_ardupilot

REL = 6
PEER = (1, 191)


def test_result_codes_match_mavlink():
    assert validate_item(SimItem(1, REL, NAV_LOITER_TIME, 5, 0, 0, math.nan, 1, 1, 5)) == mavlink.MAV_MISSION_INVALID_PARAM4
    assert validate_item(SimItem(1, REL, NAV_WAYPOINT, 0, 0, 0, math.nan, 1, 1, 5)) == mavlink.MAV_MISSION_ACCEPTED
    assert validate_item(SimItem(1, REL, NAV_WAYPOINT, math.nan, 0, 0, 0, 1, 1, 5)) == mavlink.MAV_MISSION_INVALID_PARAM1
    assert validate_item(SimItem(1, REL, NAV_WAYPOINT, 0, 0, 0, 0, 1, 1, math.nan)) == mavlink.MAV_MISSION_INVALID_PARAM7
    assert validate_item(SimItem(1, 1, NAV_WAYPOINT, 0, 0, 0, 0, 1, 1, 5)) == mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    assert validate_item(SimItem(1, REL, 31000)) == mavlink.MAV_MISSION_UNSUPPORTED
    assert validate_item(SimItem(1, 2, DO_WINCH, 1, 1, 4.5, math.nan)) == mavlink.MAV_MISSION_INVALID_PARAM4


def server(**kw) -> tuple[MissionServer, list]:
    stored: list = []
    s = MissionServer(lambda: home_item(47.0, 8.0, 400.0), stored.append, **kw)
    return s, stored


def items(n: int) -> list[SimItem]:
    return [SimItem(0, 0, NAV_WAYPOINT)] + [SimItem(i, REL, NAV_WAYPOINT, 0, 0, 0, 0, 10 * i, 20 * i, 10.0)
                                             for i in range(1, n)]


def test_upload_requests_each_item_then_acks_and_replaces_home():
    s, stored = server()
    out = s.on_count(PEER, 3, 0, 0.0)
    assert out == [("MISSION_REQUEST", {"target": PEER, "seq": 0, "mission_type": 0})]
    its = items(3)
    kinds = []
    for k, it in enumerate(its):
        out = s.on_item(PEER, it, 0, 0.1 * k)
        kinds.append(out[0][0])
    assert kinds == ["MISSION_REQUEST", "MISSION_REQUEST", "MISSION_ACK"] and out[0][1]["type"] == 0
    assert len(stored) == 1 and stored[0][0] == home_item(47.0, 8.0, 400.0)
    assert stored[0][1:] == [stored_as_ardupilot(it) for it in its[1:]] and stored[0][1].frame == 3  # as ArduPilot
    assert s.on_request(PEER, 0, 0, True)[0][1]["item"].x == 470000000


def _recorded_rows():
    path = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "sitl" / "mission_roundtrip.json"
    if not path.exists():
        pytest.skip(f"{path} not present")
    keys = ("frame", "command", "param1", "param2", "param3", "param4", "x", "y", "z", "autocontinue")

    def item(seq, d):
        return SimItem(seq, *[math.nan if d[k] is None else d[k] for k in keys])
    return [(r["note"], item(r["seq"], r["sent"]), item(r["seq"], r["read_back"]))
            for r in json.loads(path.read_text())["items"][1:]]


def test_the_sim_stores_every_recorded_row_as_a_real_arducopter_did():
    for note, sent, back in _recorded_rows():
        got = stored_as_ardupilot(sent)
        assert (got.frame, got.command, got.x, got.y, got.autocontinue) == (
            back.frame, back.command, back.x, back.y, back.autocontinue), note
        for k in ("param1", "param2", "param3", "param4", "z"):
            assert float(np.float32(getattr(got, k))) == pytest.approx(getattr(back, k), abs=1e-6), (note, k)


def _stored_mission(s: MissionServer, n: int) -> None:
    s.on_count(PEER, n, 0, 0.0)
    for it in items(n):
        s.on_item(PEER, it, 0, 0.0)


def test_strict_readback_serves_only_in_sequence():
    s, _ = server(strict_readback=True)
    _stored_mission(s, 4)
    s.on_request_list(PEER, 0)
    assert s.on_request(PEER, 0, 0, True)[0][0] == "MISSION_ITEM_INT"
    assert s.on_request(PEER, 0, 0, True)[0][0] == "MISSION_ITEM_INT"  # the item just sent, again
    assert s.on_request(PEER, 1, 0, True)[0][0] == "MISSION_ITEM_INT"
    out = s.on_request(PEER, 3, 0, True)  # skips 2: refused, and the transfer is over
    assert out[0][0] == "MISSION_ACK" and out[0][1]["type"] == 13 and s.readback_refused == 1
    assert s.on_request(PEER, 2, 0, True)[0][0] == "MISSION_ACK"
    s.on_request_list(PEER, 0)  # a new transaction from 0 works again
    assert [s.on_request(PEER, k, 0, True)[0][0] for k in range(4)] == ["MISSION_ITEM_INT"] * 4


def test_arducopter_answers_requests_in_any_order():
    s, _ = server()
    _stored_mission(s, 4)
    s.on_request_list(PEER, 0)
    assert [s.on_request(PEER, k, 0, True)[0][0] for k in (3, 1, 2)] == ["MISSION_ITEM_INT"] * 3


def test_duplicates_timeouts_and_rejection_keep_the_old_mission():
    s, stored = server(request_int=True, item_timeout_s=1.0, upload_timeout_s=3.0)
    s.on_count(PEER, 3, 0, 0.0)
    its = items(3)
    s.on_item(PEER, its[0], 0, 0.1)
    assert s.on_item(PEER, its[0], 0, 0.2) == [("MISSION_REQUEST_INT", {"target": PEER, "seq": 1, "mission_type": 0})]
    assert s.tick(0.5) == []
    assert s.tick(1.3)[0][1]["seq"] == 1  # re-requested after a second of silence
    assert s.tick(4.0)[0][1]["type"] == mavlink.MAV_MISSION_OPERATION_CANCELLED
    assert stored == [] and s.items == []
    # a good mission, then a bad upload: the good one stays
    s.on_count(PEER, 2, 0, 10.0)
    for it in items(2):
        s.on_item(PEER, it, 0, 10.1)
    assert len(s.items) == 2
    s.on_count(PEER, 2, 0, 11.0)
    s.on_item(PEER, items(2)[0], 0, 11.1)
    out = s.on_item(PEER, SimItem(1, REL, NAV_LOITER_TIME, 5, 0, 0, math.nan, 1, 1, 5), 0, 11.2)
    assert out[0][1]["type"] == mavlink.MAV_MISSION_INVALID_PARAM4 and len(s.items) == 2
    # another peer may not interrupt an upload in progress
    s.on_count(PEER, 2, 0, 12.0)
    assert s.on_count((255, 190), 2, 0, 12.1)[0][1]["type"] == mavlink.MAV_MISSION_DENIED


def _to_ned(it: SimItem, pos: np.ndarray) -> np.ndarray:
    return np.array([it.x, it.y, -it.z], float)


def test_runner_reports_like_arducopter():
    its = [SimItem(0, 0, NAV_WAYPOINT), SimItem(1, 2, DO_CHANGE_SPEED, 1, 3.0, -1, 0),
           SimItem(2, REL, NAV_WAYPOINT, 0, 0, 0, 0, 10, 0, 20), SimItem(3, REL, NAV_LOITER_TIME, 2, 0, 0, 0, 10, 0, 20),
           SimItem(4, 2, DO_WINCH, 1, 1, 4.5, 0.5), SimItem(5, REL, NAV_LAND, 0, 0, 0, 0, 10, 0, 0)]
    r = MissionRunner(its, _to_ned, 0.5)
    ev = r.start(0.0, np.array([0.0, 0.0, -20.0]))
    assert [e.kind for e in ev if e.kind in ("reached", "speed")] == ["speed", "reached"]
    assert r.seq == 2 and np.allclose(r.target_ned_m, [10, 0, -20])
    g, ev = r.update(1.0, np.array([5.0, 0.0, -20.0]), False)
    assert g.mode == "goto" and not [e for e in ev if e.kind == "reached"]
    g, ev = r.update(2.0, np.array([10.0, 0.0, -20.0]), False)
    assert [e.seq for e in ev if e.kind == "reached"] == [2]
    g, ev = r.update(2.5, np.array([10.0, 0.0, -20.0]), False)  # now loitering at item 3 (2 s)
    g, ev = r.update(3.0, np.array([10.0, 0.0, -20.0]), False)
    assert not [e for e in ev if e.kind == "reached"]
    g, ev = r.update(5.1, np.array([10.0, 0.0, -20.0]), False)
    assert [e.seq for e in ev if e.kind == "reached"] == [3, 4] and any(e.kind == "winch" and e.value == 4.5 for e in ev)
    g, ev = r.update(5.2, np.array([10.0, 0.0, -20.0]), False)
    assert g.mode == "land" and r.seq == 5
    g, ev = r.update(9.0, np.array([10.0, 0.0, 0.0]), True)
    assert r.done and [e.kind for e in ev] == ["landed"]
