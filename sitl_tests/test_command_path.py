"""The survey command path as MAVLink routes it: broadcast addressing, an ACK to the first send,
and the failure reason reaching the ground station whole (non-ASCII, several chunks)."""

from __future__ import annotations

import asyncio
import contextlib
import time

import pytest
from pymavlink import mavutil

from mission.capture import DirectorySource
from mission.daemon import MAV_CMD_SURVEY, SurveyDaemon
from mission.ground import trigger_survey
from mission.link import MavlinkLink
from sitl_tests import fake_pipeline
from sitl_tests.conftest import gcs, make_config, wait_until
from sitl_tests.sim_fixture import running_sim

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(240)]


@contextlib.asynccontextmanager
async def sim_and_daemon(tmp_path, pipeline=fake_pipeline.plan_from_bundle, scene=None, ready=False, **sim):
    """A fresh simulated vehicle and companion daemon; yields (links, daemon), with ``ready`` once
    the daemon has the autopilot and its odometry (else at once: the command race is the test)."""
    cfg = make_config(tmp_path)
    with running_sim(tmp_path, scene, 160 if scene else None, start_airborne=True, **sim) as links:
        async with MavlinkLink(links.companion_uri, link_timeout_s=cfg.mission.link_timeout_s) as link, \
                DirectorySource(links.frames_dir) as source:
            daemon = SurveyDaemon(link, source, cfg, pipeline=pipeline)
            async with asyncio.TaskGroup() as tg:
                run = tg.create_task(daemon.run())
                try:
                    if ready:
                        await link.wait_autopilot(10.0)
                        assert await wait_until(lambda: len(daemon.odometry) >= 5, 10.0)
                    yield links, daemon
                finally:
                    run.cancel()


def _pymavlink_gcs_first_ack(gcs_uri: str, target: tuple[int, int], wait_s: float) -> tuple[float, object]:
    """A plain pymavlink ground station: heartbeat until the companion's is seen, then ONE survey
    command to ``target``; returns (seconds to the ACK, the ACK or None)."""
    port = int(gcs_uri.rsplit(":", 1)[1])
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
    try:
        end = time.monotonic() + 15.0
        seen = None
        while seen is None and time.monotonic() < end:
            conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            seen = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5,
                                   condition="HEARTBEAT.get_srcComponent() == 191")
        assert seen is not None, "the companion's heartbeat never reached the ground station"
        t0 = time.monotonic()
        conn.mav.command_long_send(target[0], target[1], MAV_CMD_SURVEY, 0, 1.0, 0, 0, 0, 0, 0, 0)
        ack = None
        while ack is None and (left := t0 + wait_s - time.monotonic()) > 0:
            m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=left)
            if m is not None and m.command == MAV_CMD_SURVEY and m.get_srcComponent() == 191:
                ack = m
        return time.monotonic() - t0, ack
    finally:
        conn.close()


@pytest.mark.parametrize("target", [(0, 191), (0, 0), (1, 0)])
async def test_broadcast_addressed_survey_command_is_answered(tmp_path, target):
    async with sim_and_daemon(tmp_path) as (links, daemon):
        dt, ack = await asyncio.to_thread(_pymavlink_gcs_first_ack, links.gcs_uri, target, 5.0)
        assert ack is not None, f"no COMMAND_ACK for a survey command addressed to {target}"
        assert ack.result == mavutil.mavlink.MAV_RESULT_ACCEPTED and ack.result_param2 >= 1
        assert ack.target_system == 255 and ack.target_component == 190


async def test_a_broadcast_command_that_is_not_ours_is_left_to_the_autopilot(tmp_path):
    async with sim_and_daemon(tmp_path) as (links, daemon), gcs(int(links.gcs_uri.rsplit(":", 1)[1])) as g:
        acks = []
        with g.subscribe({"COMMAND_ACK"}, lambda m: m.get_srcComponent() == 191) as sub:
            await wait_until(lambda: g.autopilot is not None, 10.0)
            g.send(g.mav.command_long_encode(0, 0, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0))
            g.send(g.mav.command_long_encode(1, 191, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0))
            while (m := await sub.get(2.0)) is not None:
                acks.append(m)
        # only the one addressed to component 191 is answered by the daemon, as UNSUPPORTED
        assert [a.result for a in acks] == [mavutil.mavlink.MAV_RESULT_UNSUPPORTED]


async def test_ten_fresh_sim_and_daemon_pairs_ack_the_first_send(tmp_path):
    times = []
    for k in range(10):
        sub = tmp_path / f"pair{k}"
        sub.mkdir()
        async with sim_and_daemon(sub) as (links, daemon):
            dt, ack = await asyncio.to_thread(_pymavlink_gcs_first_ack, links.gcs_uri, (0, 191), 2.0)
            assert ack is not None, f"pair {k}: no ACK to the first send within 2 s"
            assert ack.result == mavutil.mavlink.MAV_RESULT_ACCEPTED
            times.append(dt)
    print(f"\nfirst-send ACK over 10 fresh pairs: max {max(times) * 1000:.0f} ms, "
          f"median {sorted(times)[5] * 1000:.0f} ms")


LONG_REASON = ("scale unobservable: inlier ratio 0.0035 < 0.5 (1 of 285 displacements), residual RMS 16.6 m ≥ 3 × "
               "the odometry noise; gravity check off by 12.5° — need motion on ≥ 2 axes")


def fails_with_a_long_reason(bundle_dir, out_dir, config, oracle=None, progress=None):
    from perception.errors import ScaleUnobservable

    progress("scale", 0.0)
    raise ScaleUnobservable(LONG_REASON)


async def test_the_failure_reason_reaches_the_ground_station_whole(tmp_path):
    async with sim_and_daemon(tmp_path, pipeline=fails_with_a_long_reason, scene="culvert", camera_hz=4.0,
                              speedup=4.0, ready=True) as (links, daemon), \
            gcs(int(links.gcs_uri.rsplit(":", 1)[1])) as g:
        res = await trigger_survey(g, 3.0, 0, 0, wait=True, timeout_s=60)
    assert res.final == mavutil.mavlink.MAV_RESULT_FAILED
    ascii_reason = (LONG_REASON.replace("≥", ">=").replace("×", "x").replace("°", " deg").replace("—", "-"))
    assert ascii_reason in res.reason, res.log
    assert res.reason.isascii()


def _scripted_companion(port: int, answers: list[tuple[int, int, int]], stop) -> None:
    """A companion on UDP ``port`` answering the first survey command with ``answers`` (result,
    progress, survey id) in order, as fast as it can."""
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=191)
    try:
        while not stop.is_set():
            m = conn.recv_match(type="COMMAND_LONG", blocking=True, timeout=0.1)
            if m is not None and m.command == MAV_CMD_SURVEY:
                for result, progress, survey in answers:
                    conn.mav.command_ack_send(MAV_CMD_SURVEY, result, progress, survey, m.get_srcSystem(),
                                              m.get_srcComponent())
                return
    finally:
        conn.close()


async def test_the_last_surveys_repeated_final_ack_is_not_taken_for_the_answer():
    """The daemon repeats a survey's final ACK (0.3 s and 1 s after it); one arriving just after a
    new survey command was sent is not that command's answer: the ground station waits for its own."""
    import threading

    from sitl_tests.netutil import free_udp_port

    ml = mavutil.mavlink
    port, stop = free_udp_port(), threading.Event()
    stale = [(ml.MAV_RESULT_FAILED, 40, 1), (ml.MAV_RESULT_ACCEPTED, 100, 1)]
    peer = threading.Thread(target=_scripted_companion, args=(port, stale + [(ml.MAV_RESULT_ACCEPTED, 0, 2)], stop))
    peer.start()
    try:
        async with gcs(port) as g:
            res = await trigger_survey(g, 2.0, 0, 0, wait=False, target=(1, 191), retries=10, ack_timeout_s=0.5)
    finally:
        stop.set()
        peer.join()
    assert res.first == ml.MAV_RESULT_ACCEPTED and res.survey_id == 2, res.log
