"""The simulated vehicle against plain pymavlink clients over real UDP sockets on 127.0.0.1."""

# ruff: noqa: F811  (the fixtures are imported from sitl_tests.sim_fixture and named as arguments)

from __future__ import annotations

import math
import re
import time

import numpy as np
import pytest
from pymavlink import mavutil

from mission.sim.mission import DO_CHANGE_SPEED, DO_WINCH, NAV_LAND, NAV_LOITER_TIME, NAV_WAYPOINT, SimItem
from mission.sim.mission_server import stored_as_ardupilot
from perception.bundle import load_image
from perception.geometry import enu_to_geodetic
from perception.groundtruth import read_poses_csv
from sitl_tests.sim_fixture import mav_client, recv_until, running_sim_process, sim_factory, sim_vehicle  # noqa: F401

pytestmark = pytest.mark.sitl
M = mavutil.mavlink
REL = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


def hello(c, timeout_s: float = 5.0):
    """Introduce ourselves to the listening sim and wait for its HEARTBEAT."""
    hb = recv_until(c, lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1, timeout_s,
                    on_idle=lambda: c.mav.heartbeat_send(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, 0))
    assert hb is not None, "no HEARTBEAT from the sim"
    return hb


def command(c, cmd: int, *params: float, retries: int = 8):
    """COMMAND_LONG to 1/1 and its COMMAND_ACK (resent on silence, for lossy links)."""
    p = list(params) + [0.0] * (7 - len(params))
    for attempt in range(retries):
        c.mav.command_long_send(1, 1, cmd, attempt, *p)
        ack = recv_until(c, lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, 0.6)
        if ack is not None:
            return ack
    raise AssertionError(f"no COMMAND_ACK for command {cmd}")


def set_interval(c, msg_id: int, hz: float) -> int:
    return command(c, M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz if hz > 0 else -1).result


def mission_items(origin, pts_enu, speed: float | None = None, tail=()):
    """[home, (speed), waypoints at ENU points (relative alt = z)] + ``tail`` as (command, params, enu)."""
    items = [(0, M.MAV_FRAME_GLOBAL_INT, NAV_WAYPOINT, (0, 0, 0, 0), origin[0], origin[1], origin[2])]
    if speed is not None:
        items.append((0, M.MAV_FRAME_MISSION, DO_CHANGE_SPEED, (1, speed, -1, 0), 0, 0, 0))
    for cmd, params, p in [(NAV_WAYPOINT, (0, 0, 0, math.nan), p) for p in pts_enu] + list(tail):
        if p is None:
            items.append((0, M.MAV_FRAME_MISSION, cmd, params, 0, 0, 0))
            continue
        lat, lon, _ = enu_to_geodetic(np.array([p[0], p[1], 0.0]), origin)
        items.append((0, REL, cmd, params, float(lat), float(lon), float(p[2])))
    return [(i, *it[1:]) for i, it in enumerate(items)]


def upload(c, items, timeout_s: float = 5.0) -> tuple[int, list[str]]:
    """MISSION_COUNT, answer each request with MISSION_ITEM_INT; returns (MISSION_ACK type, request kinds)."""
    c.mav.mission_count_send(1, 1, len(items), 0)
    kinds: list[str] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = c.recv_match(type=["MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK"], blocking=True, timeout=0.5)
        if m is None:
            continue
        if m.get_type() == "MISSION_ACK":
            return m.type, kinds
        kinds.append(m.get_type())
        seq, frame, cmd, params, lat, lon, alt = items[m.seq]
        c.mav.mission_item_int_send(1, 1, seq, frame, cmd, 0, 1, *params, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                    alt, 0)
    raise AssertionError("upload did not finish")


def read_back(c) -> list:
    c.mav.mission_request_list_send(1, 1, 0)
    cnt = recv_until(c, lambda m: m.get_type() == "MISSION_COUNT", 2.0)
    assert cnt is not None
    out = []
    for seq in range(cnt.count):
        c.mav.mission_request_int_send(1, 1, seq, 0)
        it = recv_until(c, lambda m, s=seq: m.get_type() == "MISSION_ITEM_INT" and m.seq == s, 2.0)
        assert it is not None, f"no item {seq}"
        out.append(it)
    c.mav.mission_ack_send(1, 1, 0, 0)
    return out


def test_stream_rates_follow_set_message_interval(sim_factory):
    links = sim_factory(deny_odometry=True)
    with mav_client(links.companion_uri) as c:
        hello(c)
        wanted = {M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 25.0, M.MAVLINK_MSG_ID_ATTITUDE: 10.0,
                  M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0, M.MAVLINK_MSG_ID_HOME_POSITION: 2.0}
        for msg_id, hz in wanted.items():
            assert set_interval(c, msg_id, hz) == M.MAV_RESULT_ACCEPTED
        assert set_interval(c, M.MAVLINK_MSG_ID_ODOMETRY, 25.0) == M.MAV_RESULT_DENIED  # ArduPilot's answer
        times: dict[str, list[float]] = {}
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end:
            m = c.recv_match(blocking=True, timeout=0.2)
            if m is not None:
                times.setdefault(m.get_type(), []).append(time.monotonic())
        names = {32: "LOCAL_POSITION_NED", 30: "ATTITUDE", 33: "GLOBAL_POSITION_INT", 242: "HOME_POSITION"}
        for msg_id, hz in wanted.items():
            t = np.array(times[names[msg_id]])
            measured = (len(t) - 1) / (t[-1] - t[0])
            assert measured == pytest.approx(hz, rel=0.1), (names[msg_id], measured)
        assert "ODOMETRY" not in times
        hb = np.array(times["HEARTBEAT"])
        assert len(hb) >= 3 and np.median(np.diff(hb)) == pytest.approx(1.0, abs=0.1)
        # -1 stops a stream
        assert set_interval(c, M.MAVLINK_MSG_ID_ATTITUDE, 0) == M.MAV_RESULT_ACCEPTED
        c.recv_match(type="ATTITUDE", blocking=True, timeout=0.3)  # one may already be in flight
        got = recv_until(c, lambda m: m.get_type() == "ATTITUDE", 0.8)
        assert got is None
        # a TIMESYNC request is answered with the sim's clock and our ts1
        c.mav.timesync_send(0, 123456789)
        ts = recv_until(c, lambda m: m.get_type() == "TIMESYNC" and m.ts1 == 123456789, 2.0)
        assert ts is not None and ts.tc1 > 0


def test_odometry_streams_when_allowed(sim_factory):
    links = sim_factory(start_airborne=True, pos_noise_m=0.05)
    with mav_client(links.companion_uri) as c:
        hello(c)
        assert set_interval(c, M.MAVLINK_MSG_ID_ODOMETRY, 20.0) == M.MAV_RESULT_ACCEPTED
        odo = []
        t_end = time.monotonic() + 1.5
        while time.monotonic() < t_end:
            m = c.recv_match(type="ODOMETRY", blocking=True, timeout=0.2)
            if m is not None:
                odo.append(m)
        assert len(odo) >= 20
        z = np.array([m.z for m in odo])
        assert np.mean(z) == pytest.approx(-20.0, abs=0.1)  # hovering at the survey altitude, NED
        assert 0.02 < np.std(z) < 0.1  # the configured 5 cm noise
        assert odo[0].frame_id == M.MAV_FRAME_LOCAL_NED and odo[0].child_frame_id == M.MAV_FRAME_BODY_FRD
        assert np.linalg.norm(odo[0].q) == pytest.approx(1.0, abs=1e-5)


def test_heartbeat_and_modes(sim_vehicle):
    with mav_client(sim_vehicle.companion_uri) as c:
        hb = hello(c)
        assert hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.type == M.MAV_TYPE_QUADROTOR
        assert hb.custom_mode == 0 and not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED  # STABILIZE, disarmed
        assert command(c, M.MAV_CMD_DO_SET_MODE, 1, 4).result == M.MAV_RESULT_ACCEPTED  # GUIDED
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
        hb = recv_until(c, lambda m: m.get_type() == "HEARTBEAT" and m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, 3)
        assert hb is not None and hb.custom_mode == 4
        assert command(c, M.MAV_CMD_DO_SET_MODE, 1, 3).result == M.MAV_RESULT_FAILED  # AUTO without a mission
        assert command(c, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3).result == M.MAV_RESULT_ACCEPTED
        assert command(c, 31010).result == M.MAV_RESULT_UNSUPPORTED  # USER_1 is the companion's, not ours


def test_mission_upload_and_read_back(sim_vehicle):
    origin = sim_vehicle.sim.vehicle.origin
    items = mission_items(origin, [(0, 15, 20), (0, 15, 5)], speed=2.0,
                          tail=[(NAV_LOITER_TIME, (5, 0, 0, 0), (0, 15, 5)), (NAV_LAND, (0, 0, 0, 0), (0, 15, 0))])
    with mav_client(sim_vehicle.companion_uri) as c:
        hello(c)
        result, kinds = upload(c, items)
        assert result == M.MAV_MISSION_ACCEPTED
        assert kinds == ["MISSION_REQUEST"] * len(items)  # ArduPilot asks with MISSION_REQUEST, not _INT
        back = read_back(c)
        assert len(back) == len(items)
        assert (back[0].x, back[0].y) == (round(origin[0] * 1e7), round(origin[1] * 1e7))  # seq 0 = home
        for want, got in zip(items[1:], back[1:], strict=True):
            seq, frame, cmd, params, lat, lon, alt = want
            stored = stored_as_ardupilot(SimItem(seq, frame, cmd, *params, round(lat * 1e7), round(lon * 1e7), alt))
            assert (got.seq, got.frame, got.command) == (seq, stored.frame, cmd)  # frames folded as ArduPilot does
            assert got.x == round(lat * 1e7) and got.y == round(lon * 1e7) and abs(got.z - alt) < 0.01
            np.testing.assert_allclose([got.param1, got.param2, got.param3, got.param4],
                                       [stored.param1, stored.param2, stored.param3, stored.param4], equal_nan=True)
        # an item with NaN where ArduPilot reads it (LOITER_TIME param4) is rejected; the old mission stays
        bad = mission_items(origin, [(5, 5, 10)], tail=[(NAV_LOITER_TIME, (5, 0, 0, math.nan), (5, 5, 10))])
        result, _ = upload(c, bad)
        assert result == M.MAV_MISSION_INVALID_PARAM4
        assert len(read_back(c)) == len(items)


def test_upload_survives_duplicate_and_out_of_order_items(sim_vehicle):
    origin = sim_vehicle.sim.vehicle.origin
    items = mission_items(origin, [(0, 5, 10), (5, 5, 10), (5, 0, 10)])
    with mav_client(sim_vehicle.companion_uri) as c:
        hello(c)
        c.mav.mission_count_send(1, 1, len(items), 0)
        requests = []
        ack = None
        deadline = time.monotonic() + 5
        while ack is None and time.monotonic() < deadline:
            m = c.recv_match(type=["MISSION_REQUEST", "MISSION_ACK"], blocking=True, timeout=0.5)
            if m is None:
                continue
            if m.get_type() == "MISSION_ACK":
                ack = m
                break
            requests.append(m.seq)
            send = [m.seq]
            if m.seq == 1 and requests.count(1) == 1:
                send = [0, 2, 1]  # a duplicate of seq 0 and one from the future, then the wanted one
            for s in send:
                _, frame, cmd, params, lat, lon, alt = items[s]
                c.mav.mission_item_int_send(1, 1, s, frame, cmd, 0, 1, *params, int(lat * 1e7), int(lon * 1e7), alt, 0)
        assert ack is not None and ack.type == M.MAV_MISSION_ACCEPTED
        assert requests[0] == 0 and requests[-1] == len(items) - 1
        assert len(read_back(c)) == len(items)


def _fly(c, timeout_s: float, done, settle_s: float = 0.8) -> tuple[list, list]:
    """MISSION_ITEM_REACHED seqs and LOCAL_POSITION_NED rows until ``done(reached)``, then ``settle_s`` more."""
    reached, lpn = [], []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if done(reached):
            deadline = min(deadline, time.monotonic() + settle_s)
        m = c.recv_match(blocking=True, timeout=0.3)
        if m is None:
            continue
        if m.get_type() == "MISSION_ITEM_REACHED":
            reached.append(m.seq)
        elif m.get_type() == "LOCAL_POSITION_NED":
            lpn.append((m.x, m.y, m.z, m.vx, m.vy, m.vz))
    return reached, lpn


def test_flies_a_four_waypoint_mission_in_order(sim_factory):
    speedup = 8.0
    links = sim_factory(start_airborne=True, speedup=speedup)
    origin = links.sim.vehicle.origin
    square = [(12, 0, 20), (12, 12, 20), (0, 12, 15), (0, 0, 15)]  # ENU
    items = mission_items(origin, square, speed=3.0)
    with mav_client(links.companion_uri) as c:
        hello(c)
        assert set_interval(c, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 25) == M.MAV_RESULT_ACCEPTED
        assert upload(c, items)[0] == M.MAV_MISSION_ACCEPTED
        c.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 3, 0, 0, 0, 0, 0)  # AUTO
        reached, lpn = _fly(c, 20.0, lambda r: 5 in r)
    assert reached == [1, 2, 3, 4, 5]  # DO_CHANGE_SPEED reports at once, then the four waypoints in order
    a = np.array(lpn)
    end = a[-1]
    assert np.hypot(end[0], end[1]) < 0.2 and end[2] == pytest.approx(-15, abs=0.2)  # settled on the last waypoint
    speed_h = np.hypot(a[:, 3], a[:, 4]) / speedup  # reported velocities are wall-clock derivatives
    assert speed_h.max() == pytest.approx(3.0, abs=0.2)  # DO_CHANGE_SPEED honoured, never exceeded
    assert np.max(np.abs(a[:, 5])) / speedup <= 2.5 + 1e-6  # climb/descent limits
    # positions really are integrated: no jump larger than the speed limit allows between samples
    step = np.linalg.norm(np.diff(a[:, :3], axis=0), axis=1)
    assert step.max() < 3.0 * speedup * 0.2


def test_hover_winch_and_land_then_disarm(sim_factory):
    links = sim_factory(start_airborne=True, speedup=10.0)
    origin = links.sim.vehicle.origin
    items = mission_items(origin, [(5, 5, 8)], tail=[
        (NAV_LOITER_TIME, (2, 0, 0, 0), (5, 5, 8)), (DO_WINCH, (1, 1, 4.5, 0.5), None),
        (NAV_LOITER_TIME, (1, 0, 0, 0), (5, 5, 8)), (NAV_LAND, (0, 0, 0, 0), (5, 5, 0))])
    texts: list[str] = []
    with mav_client(links.companion_uri) as c:
        hello(c)
        assert upload(c, items)[0] == M.MAV_MISSION_ACCEPTED
        assert command(c, M.MAV_CMD_MISSION_START, 0, 0).result == M.MAV_RESULT_ACCEPTED
        keep: list = []
        disarmed = recv_until(c, lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
                              and not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, 20.0, keep)
        assert disarmed is not None, "never landed and disarmed"
    texts = [m.text for m in keep if m.get_type() == "STATUSTEXT"]
    reached = [m.seq for m in keep if m.get_type() == "MISSION_ITEM_REACHED"]
    assert reached[:4] == [1, 2, 3, 4]  # WP, loiter (after its hover), winch, loiter; LAND reports none
    assert any(t.startswith("Winch: lowering 4.5 m") for t in texts)
    assert "Mission: 5 Land" in texts and any(t.startswith("SIM Hit ground") for t in texts)
    st = links.sim.state()
    assert not st.armed and st.pos_ned_m[:2] == pytest.approx([5, 5], abs=0.6)


def test_gcs_routing_and_survey_trigger(sim_factory):
    links = sim_factory(speedup=6.0, survey_area_enu_m=(-10.0, 10.0, -6.0, 6.0))
    with mav_client(links.companion_uri, 1, 191) as comp, mav_client(links.gcs_uri, 255, 190) as gcs:
        hello(comp)
        hello(gcs)
        # the GCS's survey trigger, addressed to the companion, arrives at the companion unchanged
        gcs.mav.command_long_send(1, 191, 31010, 0, 8, 100, 0, 0, 0, 0, 1)
        trig = recv_until(comp, lambda m: m.get_type() == "COMMAND_LONG" and m.command == 31010, 3.0)
        assert trig is not None and (trig.get_srcSystem(), trig.get_srcComponent()) == (255, 190)
        assert (trig.param1, trig.param7) == (8, 1)
        # the companion's answers reach the GCS, still from 1/191
        comp.mav.command_ack_send(31010, M.MAV_RESULT_IN_PROGRESS, 40, 0, 255, 190)
        comp.mav.statustext_send(6, b"dropzone: capturing")
        comp.mav.named_value_float_send(0, b"dz_prog", 0.4)
        got = {}
        deadline = time.monotonic() + 3
        while len(got) < 3 and time.monotonic() < deadline:
            m = gcs.recv_match(type=["COMMAND_ACK", "STATUSTEXT", "NAMED_VALUE_FLOAT"], blocking=True, timeout=0.3)
            if m is not None and m.get_srcComponent() == 191:
                got[m.get_type()] = m
        assert set(got) == {"COMMAND_ACK", "STATUSTEXT", "NAMED_VALUE_FLOAT"}
        assert got["COMMAND_ACK"].progress == 40 and got["STATUSTEXT"].text == "dropzone: capturing"
        # a command for the autopilot itself is answered and not forwarded
        assert command(gcs, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION).result == M.MAV_RESULT_ACCEPTED
        assert recv_until(comp, lambda m: m.get_type() == "COMMAND_LONG" and m.command == 512, 0.5) is None
        # the trigger started the built-in survey: the vehicle takes off and flies the pattern
        st = links.sim.state()
        assert st.surveying and st.armed and st.mode == "GUIDED"
        done = recv_until(gcs, lambda m: m.get_type() == "STATUSTEXT" and m.text == "Survey: complete", 12.0)
        assert done is not None, "survey did not complete within its duration"
        st = links.sim.state()
        assert st.pos_ned_m[2] == pytest.approx(-20.0, abs=0.5) and not st.surveying


def test_loss_and_duplication_injection(sim_factory):
    lossy = sim_factory(loss=0.3, seed=3)
    with mav_client(lossy.companion_uri) as c:
        hello(c)
        assert set_interval(c, M.MAVLINK_MSG_ID_ATTITUDE, 50) == M.MAV_RESULT_ACCEPTED
        c.recv_match(type="ATTITUDE", blocking=True, timeout=1)
        t0 = time.monotonic()
        n = 0
        while time.monotonic() - t0 < 2.0:
            if c.recv_match(type="ATTITUDE", blocking=True, timeout=0.2) is not None:
                n += 1
        stats = lossy.sim.vehicle.companion.stats
    assert 0.55 * 100 < n < 0.85 * 100, n  # 50 Hz for 2 s with 30 % dropped
    assert stats["dropped_tx"] > 0 and stats["dropped_rx"] > 0

    dup = sim_factory(dup=0.3, seed=4)
    with mav_client(dup.companion_uri) as c:
        hello(c)
        assert set_interval(c, M.MAVLINK_MSG_ID_ATTITUDE, 50) == M.MAV_RESULT_ACCEPTED
        seqs = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.5:
            m = c.recv_match(type="ATTITUDE", blocking=True, timeout=0.2)
            if m is not None:
                seqs.append(m.get_seq())
    repeats = sum(1 for a, b in zip(seqs, seqs[1:], strict=False) if a == b)
    p_dup = repeats / (len(seqs) - repeats)  # estimate of the duplication probability (0.3, ~±0.05 for 75 draws)
    assert 0.12 < p_dup < 0.5, (repeats, len(seqs))


def test_camera_frames_appear_atomically_at_the_vehicle_pose(sim_factory, tmp_path):
    poses = tmp_path / "poses.csv"
    links = sim_factory(scene="culvert", camera_width=160, start_airborne=True, camera_hz=4.0, poses_csv=poses)
    pattern = re.compile(r"^\d{6}\.png$")
    deadline = time.monotonic() + 8
    names: set[str] = set()
    while time.monotonic() < deadline and len([n for n in names if pattern.match(n)]) < 5:
        names |= {p.name for p in links.frames_dir.iterdir()}
        time.sleep(0.01)
    frames = sorted(n for n in names if pattern.match(n))
    assert len(frames) >= 5
    assert all(pattern.match(n) or n.startswith(".") for n in names)  # temp files are hidden, then renamed
    img = load_image(links.frames_dir / frames[0])
    assert img.shape == (120, 160, 3) and img.std() > 5  # a textured scene, not a blank frame
    _, T = read_poses_csv(poses)
    assert len(T) >= len(frames) - 1
    assert T[:, 2, 3] == pytest.approx(19.9, abs=0.3)  # the body hovers at 20 m, the camera 0.1 m below it
    assert np.allclose(T[:, :3, 2], [0, 0, -1], atol=0.05)  # looking down


def test_sim_cli_subprocess(tmp_path):
    with running_sim_process(tmp_path, ("--speedup", "2"), frames=False) as links, mav_client(links.companion_uri) as c:
        hb = hello(c)
        assert hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert set_interval(c, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10) == M.MAV_RESULT_ACCEPTED
        gp = recv_until(c, lambda m: m.get_type() == "GLOBAL_POSITION_INT", 2.0)
        assert gp is not None and gp.lat != 0  # the scene's (or CMAC's) origin
