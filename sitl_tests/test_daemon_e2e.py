"""Trigger → ACKs → capture → worker → upload → read-back, over real UDP on 127.0.0.1."""

from __future__ import annotations

import asyncio
import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mission.ground import trigger_survey
from mission.mavlink_env import mavlink2 as mavlink
from mission.state_machine import SurveyState
from perception.bundle import read_bundle
from sitl_tests import fake_pipeline
from sitl_tests.conftest import gcs, wait_until

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(90)]

REPO = Path(__file__).resolve().parents[1]


async def test_dropzone_trigger_cli_end_to_end(rig_factory):
    """`dropzone trigger --auto --wait` as a separate process; mission uploaded and verified."""
    async with rig_factory(fake_pipeline.plan_from_bundle) as rig:
        states: list[str] = []
        rig.daemon.machine.add_listener(type("L", (), {"on_status": lambda self, s, p: states.append(str(s.state))})())
        t0 = time.monotonic()
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "mission.cli", "trigger", "--connect", f"udpout:127.0.0.1:{rig.gcs_port}",
            "--duration", "2", "--auto", "--wait", "--timeout", "60", cwd=REPO,
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
            env={**os.environ, "PYTHONPATH": str(REPO)})
        out, err = await asyncio.wait_for(proc.communicate(), 80)
        elapsed = time.monotonic() - t0
        text = out.decode()
        assert proc.returncode == 0, text + err.decode()
        assert "ack: MAV_RESULT_ACCEPTED" in text and "result: MAV_RESULT_ACCEPTED" in text
        assert "progress:" in text and "uploaded and verified" in text
        # state sequence, in order, without repeats of the same transition
        seq = [s for i, s in enumerate(states) if i == 0 or states[i - 1] != s]
        assert seq == ["CAPTURING", "PROCESSING", "PLANNING", "UPLOADING", "DONE"]
        up = rig.daemon.last_upload
        assert up.ok and up.verified and up.previous_mission == "replaced"
        # The peer (ArduPilot-like) holds home + the items the daemon sent
        assert len(rig.peer.mission) == up.count
        assert rig.peer.mission[0].frame == 0  # home
        status = rig.daemon.machine.status
        bundle = read_bundle(status.result["bundle"])
        assert len(bundle.frames) >= 5 and len(bundle.odometry) > 20
        assert bundle.meta.origin is not None and abs(bundle.meta.origin[0] - 47.397742) < 1e-6
        assert rig.peer.denied, "daemon should have asked for ODOMETRY (and been denied)"
        print(f"\nend-to-end (trigger process start → verified upload): {elapsed:.2f} s; "
              f"upload {up.upload_s * 1000:.0f} ms + verify {up.verify_s * 1000:.0f} ms for {up.count} items")


async def test_odometry_enu_and_time_mapping(rig_factory):
    """Samples are ENU of the peer's NED track, stamped on our clock (same process: same clock)."""
    async with rig_factory(fake_pipeline.plan_from_bundle) as rig:
        await asyncio.sleep(2.5)
        s = rig.daemon.odometry.latest
        peer = rig.peer
        (x, y, z), _, _ = peer.pose_ned(s.t - peer.t_boot)
        # our stamp mapped back onto the peer's clock gives the peer's position at that time
        np.testing.assert_allclose(s.pos_enu_m, [y, x, -z], atol=0.05)
        assert rig.link.clock.synced and rig.link.clock.rtt_s < 0.05
        assert abs(rig.link.clock.offset_s + peer.t_boot) < 0.01  # offset = t_ap - t_companion
        # yaw 30 deg clockwise from north (NED) = heading 60 deg anticlockwise from east (ENU)
        from perception.geometry import quat_wxyz_to_matrix
        fwd = quat_wxyz_to_matrix(s.quat_wxyz) @ [1, 0, 0]
        np.testing.assert_allclose(fwd, [np.sin(np.radians(30)), np.cos(np.radians(30)), 0], atol=1e-6)


async def test_busy_rejection_and_bad_parameters(rig_factory):
    async with rig_factory(fake_pipeline.plan_from_bundle) as rig, gcs(rig.gcs_port) as g:
        first = await trigger_survey(g, 3.0, 0, 0, wait=False)
        assert first.first == mavlink.MAV_RESULT_ACCEPTED and first.survey_id == 1
        second = await trigger_survey(g, 3.0, 0, 0, wait=False, target=first.target)
        assert second.first == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        assert rig.daemon.machine.status.survey_id == 1
        bad = await trigger_survey(g, -1.0, 0, 0, wait=False, target=first.target)
        assert bad.first == mavlink.MAV_RESULT_DENIED
        # plan-only survey (param7 = 0) finishes without touching the autopilot's mission
        await wait_until(lambda: not rig.daemon.machine.busy, 20)
        assert rig.daemon.machine.state is SurveyState.DONE
        assert rig.peer.mission_uploads == 0


async def test_heartbeat_rate_while_worker_computes(rig_factory):
    async with rig_factory(fake_pipeline.burn_cpu) as rig, gcs(rig.gcs_port) as g:
        res = await trigger_survey(g, 1.0, 0, 1, wait=False)
        assert res.first == mavlink.MAV_RESULT_ACCEPTED
        assert await wait_until(lambda: rig.daemon.machine.state is SurveyState.PROCESSING, 10)
        t_start = time.monotonic()
        await wait_until(lambda: not rig.daemon.machine.busy, 40)
        t_end = time.monotonic()
        assert rig.daemon.machine.state is SurveyState.DONE, rig.daemon.machine.status.error
        assert t_end - t_start > 4.0
        hb = np.array([t for t in rig.peer.companion_heartbeats if t_start <= t <= t_end])
        gaps = np.diff(hb)
        assert len(hb) >= 4
        assert np.all((gaps > 0.8) & (gaps < 1.2)), gaps


async def test_link_loss_during_capture(rig_factory):
    async with rig_factory(fake_pipeline.plan_from_bundle) as rig, gcs(rig.gcs_port) as g:
        res = await trigger_survey(g, 6.0, 0, 1, wait=False)
        assert res.first == mavlink.MAV_RESULT_ACCEPTED
        await asyncio.sleep(0.3)
        rig.peer.silent.set()
        await wait_until(lambda: not rig.daemon.machine.busy, 5)
        st = rig.daemon.machine.status
        assert st.state is SurveyState.FAILED
        assert "link lost" in st.error and "LinkError" in st.error
        assert st.result["capture"]["stopped"] == "link lost"
        assert [e.kind for e in rig.link.events][-1] == "lost"
        rig.peer.silent.clear()
        await wait_until(lambda: rig.link.connected, 3)
        assert rig.link.connected and rig.link.events[-1].kind == "regained"
        # and the daemon takes a new survey afterwards
        again = await trigger_survey(g, 1.0, 0, 0, wait=True, timeout_s=30, target=res.target)
        assert again.ok, again.log


async def test_stage_budget_cancels_worker(rig_factory):
    # the budget also bounds the worker's start (spawn + imports: seconds on a loaded machine); too_slow sleeps 30 s
    async with rig_factory(fake_pipeline.too_slow, stage_budget_s=10.0) as rig, gcs(rig.gcs_port) as g:
        res = await trigger_survey(g, 1.0, 0, 1, wait=True, timeout_s=40)
        assert res.final == mavlink.MAV_RESULT_FAILED
        err = rig.daemon.machine.status.error
        assert "StageBudgetExceeded" in err and "reconstruct" in err
        assert any("exceeded" in t for t in res.statustext)


async def test_pipeline_stopping_early_is_reported(rig_factory):
    async with rig_factory(fake_pipeline.stops_early) as rig, gcs(rig.gcs_port) as g:
        res = await trigger_survey(g, 1.0, 0, 1, wait=True, timeout_s=40)
        assert res.final == mavlink.MAV_RESULT_FAILED
        assert "stopped after 'reconstruct'" in rig.daemon.machine.status.error
        assert rig.peer.mission_uploads == 0


async def test_a_retransmission_is_told_from_a_new_survey_by_its_parameters(rig_factory):
    """confirmation > 0 with the same parameters repeats the answer; a new survey whose first send was
    lost (so it arrives with confirmation 1) is a new survey, not a replay of the last result."""
    async with rig_factory(fake_pipeline.plan_from_bundle) as rig, gcs(rig.gcs_port) as g:
        first = await trigger_survey(g, 1.0, 0, 0, wait=True, timeout_s=30)
        assert first.ok and first.survey_id == 1
        tgt = first.target

        async def send(conf: int, duration: float) -> tuple[int, int]:
            with g.subscribe({"COMMAND_ACK"}, lambda m: m.command == mavlink.MAV_CMD_USER_1) as sub:
                g.send(g.mav.command_long_encode(tgt[0], tgt[1], mavlink.MAV_CMD_USER_1, conf, duration, 0, 0, 0, 0,
                                                 0, 0))
                ack = await sub.get(5.0)
            assert ack is not None
            return int(ack.result), int(ack.result_param2)

        assert await send(2, 1.0) == (mavlink.MAV_RESULT_ACCEPTED, 1)  # the same command again: survey 1's result
        result, survey = await send(1, 2.0)  # different parameters: a new survey
        assert (result, survey) == (mavlink.MAV_RESULT_ACCEPTED, 2)
        assert await wait_until(lambda: not rig.daemon.machine.busy, 30)
