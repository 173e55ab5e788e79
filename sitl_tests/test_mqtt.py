"""The MQTT bridge against a real mosquitto broker on 127.0.0.1, with the daemon, an autopilot peer
over real UDP MAVLink, and a fake pipeline in the spawned worker.

The broker is started per test by :class:`sitl_tests.mosquitto.Mosquitto` on a free port; the
tests skip (not fail) where the Debian ``mosquitto`` package is not installed.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import sys
import time
from pathlib import Path

import aiomqtt
import pytest

from mission.ground import find_companion, trigger_survey
from mission.mavlink_env import mavlink2 as mavlink
from mission.state_machine import SurveyState
from perception.config import MqttConfig
from sitl_tests import fake_pipeline, mqtt_pipeline
from sitl_tests.autopilot_peer import AutopilotPeer
from sitl_tests.conftest import gcs, wait_until
from sitl_tests.mosquitto import Mosquitto, make_tls_files, mosquitto_binary
from sitl_tests.mqtt_rig import BASE, FAST, V, mqtt_rig, watching
from sitl_tests.netutil import free_udp_port

pytestmark = [
    pytest.mark.sitl, pytest.mark.mqtt, pytest.mark.timeout(150),  # a loaded CI machine: surveys of 5 s take 50
    pytest.mark.skipif(mosquitto_binary() is None,
                       reason="mosquitto broker not installed (apt-get install mosquitto; scripts/setup --test)"),
]

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def broker(tmp_path):
    with Mosquitto(tmp_path / "broker") as b:
        yield b


# ---------------------------------------------------------------------------------------------- tests


async def test_command_survey_status_sequence_result(tmp_path, broker):
    """cmd/survey → reply, status on every transition (in order), zones + result, STATUSTEXT on MAVLink."""
    url = f"mqtt://127.0.0.1:{broker.port}"
    async with watching(broker.port) as w:
        async with mqtt_rig(tmp_path, url, mqtt_pipeline.plan_with_zones) as rig, gcs(rig.gcs_port) as g:
            await w.wait(f"{BASE}/status", lambda d: d["state"] == "IDLE" and d["online"])
            await find_companion(g)  # the peer routes companion → GCS once it has heard the GCS
            with g.subscribe({"STATUSTEXT"}, maxsize=1024) as texts:
                cmd = {"duration_s": 1.5, "max_frames": 0, "upload": True, "request_id": "gs-1"}
                t0 = await w.publish(f"{BASE}/cmd/survey", json.dumps(cmd))
                first = await w.wait(f"{BASE}/status", lambda d: d["state"] == "CAPTURING", t0, 5)
                reply = (await w.wait(f"{BASE}/cmd/reply", since=t0)).json
                assert reply["accepted"] and reply["survey_id"] == 1 and reply["request_id"] == "gs-1"
                res = await w.wait(f"{BASE}/result", since=t0, timeout_s=100)
                await w.wait(f"{BASE}/status", lambda d: d["state"] == "DONE", t0, 5)
                narrated = []
                while (m := await texts.get(0.2)) is not None:
                    narrated.append(m.text)
            latency_ms = (first.t - t0) * 1000

            assert w.states(t0) == ["CAPTURING", "PROCESSING", "PLANNING", "UPLOADING", "DONE"]
            sts = w.statuses(t0)
            assert all(s["survey_id"] == 1 and s["origin"] == "mqtt" and s["requester"] == "mqtt:gs-1" for s in sts)
            prog = [s["progress"] for s in sts]
            assert prog == sorted(prog) and prog[-1] == 1.0 and len(prog) > 5  # progress updates, not just states
            # zones and result are out before the DONE status that announces them
            done = next(m for m in w.on(f"{BASE}/status", t0) if m.json["state"] == "DONE")
            zones = w.on(f"{BASE}/zones", t0)[-1]
            assert zones.t <= res.t <= done.t

            r = res.json
            up = rig.daemon.last_upload
            assert r["ok"] and r["survey_id"] == 1 and r["state"] == "DONE" and r["error"] is None
            assert r["scale"]["s"] == 1.02 and r["selected_zone"] == 0
            assert [z["rank"] for z in r["zones"]] == [0, 1] and all("ugv_path_xy" not in z for z in r["zones"])
            assert abs(r["zones"][0]["lat"] - 47.397742) < 1e-2
            assert r["trajectory"]["duration_s"] == 12.0 and r["trajectory"]["length_m"] > 0
            assert r["trajectory"]["waypoints"] == fake_pipeline.N_WAYPOINTS
            assert r["upload"]["ok"] and r["upload"]["verified"] and r["upload"]["count"] == up.count
            assert r["mission"]["items"] >= fake_pipeline.N_WAYPOINTS and r["capture"]["frames"] >= 5
            assert len(rig.peer.mission) == up.count  # it really reached the autopilot
            z = zones.json
            assert z["type"] == "FeatureCollection" and len(z["features"]) == 2
            assert z["features"][0]["properties"]["selected"] is True
            # The MQTT-started survey is narrated to the MAVLink ground station by the same machine
            assert any(t.startswith("dropzone 1: CAPTURING") for t in narrated), narrated
            assert any(t.startswith("dropzone 1: DONE") for t in narrated), narrated

            # result and status are retained: a dashboard connecting now gets both
            async with watching(broker.port) as late:
                await late.wait(f"{BASE}/result", lambda d: d["survey_id"] == 1 and d["ok"], timeout_s=3)
                st = await late.wait(f"{BASE}/status", timeout_s=3)
                assert st.retain and st.json["state"] == "DONE"
        # a clean stop says OFFLINE itself (no Last-Will on a clean DISCONNECT)
        off = await w.wait(f"{BASE}/status", lambda d: d["state"] == "OFFLINE", timeout_s=5)
        assert off.json["online"] is False
    print(f"\nMQTT command → first status (CAPTURING): {latency_ms:.1f} ms")


async def test_invalid_payloads_get_error_replies(tmp_path, broker):
    url = f"mqtt://127.0.0.1:{broker.port}"
    bad = [
            (b"not json", "not valid JSON"),
            (b'{"duration_s": 5, "rm -rf /": 1}', "Extra inputs are not permitted"),
            (b'{"duration_s": -1}', "greater than 0"),
            (b'{"duration_s": 1e9}', "less than or equal to 3600"),
            (b'{"duration_s": NaN}', "not a JSON number"),
            (b'{"duration_s": 1e999}', "finite number"),
            (b'{"duration_s": "5"}', "valid number"),
            (b'{"duration_s": 5, "max_frames": 1.5}', "valid integer"),
            (b'{"duration_s": 5, "max_frames": 1000000}', "less than or equal to 100000"),
            (b'{"duration_s": 5, "upload": "yes"}', "valid boolean"),
            (b'{"duration_s": 5, "duration_s": 6}', "duplicate key"),
            (b'{"duration_s": 5, "request_id": "x; drop"}', "request_id"),
            (b'{"__import__": "os"}', "Extra inputs"),
            (json.dumps({"k" * 2000: 1}).encode(), "Extra inputs"),
            (b"[1, 2]", "must be a JSON object, got an array"),
            (b"null", "must be a JSON object, got null"),
            (b"", "not valid JSON"),
            (b"\xff\xfe{}", "not UTF-8"),
            (b"[" * 2000 + b"]" * 2000, "nested too deeply"),
            (json.dumps({"duration_s": 5, "pad": "x" * 5000}).encode(), "exceeds the limit of 4096 bytes"),
    ]
    async with watching(broker.port) as w:
        # a retained command (left on the broker before the daemon connects) is refused when delivered
        # on subscription: it would otherwise start a survey on every reconnect
        t_ret = await w.publish(f"{BASE}/cmd/survey", b'{"duration_s": 2}', retain=True)
        async with mqtt_rig(tmp_path, url) as rig:
            rep = (await w.wait(f"{BASE}/cmd/reply", since=t_ret, timeout_s=5)).json
            assert not rep["accepted"] and "retained" in rep["error"]
            await w.wait(f"{BASE}/status", lambda d: d["state"] == "IDLE")
            t0 = time.monotonic()
            for payload, _ in bad:
                await w.publish(f"{BASE}/cmd/survey", payload)
            await w.publish(f"{BASE}/cmd/cancel", b'{"everything": true}')
            await w.publish(f"{BASE}/cmd/cancel", b"")  # valid, but nothing runs
            assert await wait_until(lambda: len(w.on(f"{BASE}/cmd/reply", t0)) >= len(bad) + 2, 10)
            replies = [m.json for m in w.on(f"{BASE}/cmd/reply", t0)]
            assert len(replies) == len(bad) + 2
            for (payload, why), rep in zip(bad, replies[:len(bad)], strict=True):
                assert rep["command"] == "survey" and rep["accepted"] is False, rep
                assert why in rep["error"], (payload[:60], rep["error"])
                assert len(rep["error"]) < 300  # a short reason: at most 40 characters of a field name echoed
            assert replies[-2]["command"] == "cancel" and "Extra inputs" in replies[-2]["error"]
            assert replies[-1] == {**replies[-1], "command": "cancel", "accepted": False, "error": "no survey running"}
            assert rig.daemon.machine.state is SurveyState.IDLE and rig.daemon.machine.status.survey_id == 0
            assert rig.bridge.counters["invalid"] == len(bad) + 1

            # valid, repeated (same request_id: idempotent), then cancelled
            t2 = await w.publish(f"{BASE}/cmd/survey", b'{"duration_s": 20, "request_id": "r-7"}')
            await w.publish(f"{BASE}/cmd/survey", b'{"duration_s": 20, "request_id": "r-7"}')
            await w.publish(f"{BASE}/cmd/survey", b'{"duration_s": 20, "request_id": "r-8"}')
            assert await wait_until(lambda: len(w.on(f"{BASE}/cmd/reply", t2)) >= 3, 5)
            a, dup, busy = (m.json for m in w.on(f"{BASE}/cmd/reply", t2)[:3])
            assert a["accepted"] and a["survey_id"] == 1
            assert dup["accepted"] and dup["survey_id"] == 1 and dup["duplicate"] is True
            assert not busy["accepted"] and busy["error"] == "busy with survey 1"
            t3 = await w.publish(f"{BASE}/cmd/cancel", b'{"request_id": "c-1", "reason": "operator abort"}')
            rep = (await w.wait(f"{BASE}/cmd/reply", lambda d: d["command"] == "cancel", t3, 5)).json
            assert rep["accepted"] and rep["request_id"] == "c-1"
            st = (await w.wait(f"{BASE}/status", lambda d: d["state"] == "FAILED", t3, 5)).json
            assert st["error"] == "operator abort"
            res = (await w.wait(f"{BASE}/result", since=t3, timeout_s=5)).json
            assert res["ok"] is False and res["error"] == "operator abort" and res["zones"] == []


async def test_command_for_another_vehicle_is_ignored(tmp_path, broker):
    url = f"mqtt://127.0.0.1:{broker.port}"
    good = json.dumps({"duration_s": 20})
    async with watching(broker.port) as w, mqtt_rig(tmp_path, url) as rig:
        await w.wait(f"{BASE}/status", lambda d: d["state"] == "IDLE")
        t0 = time.monotonic()
        for topic in ("dropzone/uav2/cmd/survey", "dropzone/UAV1/cmd/survey", f"{BASE}/cmd/survey/x",
                      f"{BASE}/cmd", f"{BASE}/survey", f"dropzone/{V}x/cmd/survey", f"{BASE}/cmd/reply"):
            await w.publish(topic, good)
        await asyncio.sleep(0.8)
        assert rig.daemon.machine.state is SurveyState.IDLE and rig.daemon.machine.status.survey_id == 0
        assert [m.json for m in w.on(f"{BASE}/cmd/reply", t0)] == [json.loads(good)]  # only our own publish
        assert w.statuses(t0) == []
        # control: the same payload on our topic is obeyed
        t1 = await w.publish(f"{BASE}/cmd/survey", good)
        await w.wait(f"{BASE}/status", lambda d: d["state"] == "CAPTURING", t1, 5)
        assert rig.daemon.cancel()


async def test_broker_restart_mid_survey(tmp_path, broker):
    """The broker goes away during the survey; the daemon's MAVLink side carries on, the bridge
    reconnects with backoff, and the result still arrives."""
    url = f"mqtt://127.0.0.1:{broker.port}"
    async with watching(broker.port) as w, mqtt_rig(tmp_path, url, mqtt_pipeline.plan_with_zones) as rig:
        await w.wait(f"{BASE}/status", lambda d: d["state"] == "IDLE")
        t0 = await w.publish(f"{BASE}/cmd/survey", json.dumps({"duration_s": 1.0, "upload": True}))
        await w.wait(f"{BASE}/status", lambda d: d["state"] == "CAPTURING", t0, 5)
        t_down = time.monotonic()
        await asyncio.to_thread(broker.stop)
        assert await wait_until(lambda: not rig.bridge.connected, 5)
        await asyncio.sleep(2.0)
        states_while_down = {rig.daemon.machine.state}
        await asyncio.to_thread(broker.start)
        t_up = time.monotonic()
        assert await wait_until(lambda: rig.bridge.connected, 10), list(rig.bridge.events)
        t_reconnected = time.monotonic()
        res = (await w.wait(f"{BASE}/result", since=t0, timeout_s=100)).json
        assert res["ok"] and res["survey_id"] == 1 and res["upload"]["verified"], res
        st = await w.wait(f"{BASE}/status", lambda d: d["state"] == "DONE", t0, 5)
        assert st.json["survey_id"] == 1
        kinds = [e.kind for e in rig.bridge.events]
        assert kinds[0] == "connected" and "disconnected" in kinds and kinds[-1] == "connected"
        assert kinds.count("connect_failed") >= 1  # it retried while the broker was down
        assert states_while_down & {SurveyState.CAPTURING, SurveyState.PROCESSING, SurveyState.PLANNING,
                                    SurveyState.UPLOADING, SurveyState.DONE}
        # the MAVLink side never stalled: companion heartbeats kept their 1 Hz through the outage
        hb = [t for t in rig.peer.companion_heartbeats if t_down - 1 <= t <= t_reconnected + 1]
        gaps = [b - a for a, b in zip(hb[:-1], hb[1:], strict=True)]
        assert len(hb) >= 3 and max(gaps) < 1.5, gaps
    print(f"\nMQTT reconnect after broker restart: {(t_reconnected - t_up) * 1000:.0f} ms")


async def test_authentication_required_and_wrong_credentials_refused(tmp_path):
    with Mosquitto(tmp_path / "broker", users={"dz": "s3cret", "gs": "ground"}) as b:
        for user, pw in ((None, None), ("dz", "wrong"), ("nobody", "s3cret")):
            with pytest.raises(aiomqtt.MqttError):
                async with aiomqtt.Client("127.0.0.1", b.port, username=user, password=pw):
                    pass
        good = f"mqtt://dz:s3cret@127.0.0.1:{b.port}"
        bad = MqttConfig(url=f"mqtt://dz:wrong@127.0.0.1:{b.port}", **FAST)
        async with watching(b.port, username="gs", password="ground") as w, \
                mqtt_rig(tmp_path, good, extra_bridges=[(bad, "uav9")]) as (rig, (intruder,)):
            await w.wait(f"{BASE}/status", lambda d: d["state"] == "IDLE" and d["online"], timeout_s=5)
            assert rig.bridge.connected
            assert await wait_until(lambda: sum(e.kind == "connect_failed" for e in intruder.events) >= 2, 5)
            assert not intruder.connected and all(e.kind == "connect_failed" for e in intruder.events)
            assert not w.on("dropzone/uav9/status")
            # and the authenticated bridge takes commands
            t0 = await w.publish(f"{BASE}/cmd/survey", b'{"duration_s": 20}')
            await w.wait(f"{BASE}/status", lambda d: d["state"] == "CAPTURING", t0, 5)
            assert rig.daemon.cancel()
    assert "not authorised" in b.log().lower() or "not authorized" in b.log().lower()


async def test_tls_broker(tmp_path):
    import ssl

    try:
        ca, cert, key = await asyncio.to_thread(make_tls_files, tmp_path / "tls")
    except (FileNotFoundError, OSError) as exc:
        pytest.skip(f"no openssl to make test certificates: {exc}")
    with Mosquitto(tmp_path / "broker", tls=(ca, cert, key)) as b:
        plain = MqttConfig(url=f"mqtt://127.0.0.1:{b.port}", **FAST)
        no_ca = MqttConfig(url=f"mqtts://127.0.0.1:{b.port}", **FAST)  # system store: does not know our CA
        async with watching(b.port, tls_context=ssl.create_default_context(cafile=str(ca))) as w, \
                mqtt_rig(tmp_path, f"mqtts://127.0.0.1:{b.port}", ca_file=str(ca),
                         extra_bridges=[(plain, "uav8"), (no_ca, "uav7")]) as (rig, (p, n)):
            await w.wait(f"{BASE}/status", lambda d: d["state"] == "IDLE" and d["online"], timeout_s=5)
            assert rig.bridge.connected
            # (a plaintext client on the TLS port only fails at aiomqtt's 10 s CONNACK timeout)
            assert await wait_until(lambda: any(e.kind == "connect_failed" for e in n.events), 5)
            assert any("CERTIFICATE_VERIFY_FAILED" in e.detail for e in n.events), list(n.events)
            assert not p.connected and not n.connected
            assert not w.on("dropzone/uav8/status") and not w.on("dropzone/uav7/status")


async def test_mavlink_triggered_survey_visible_on_mqtt(tmp_path, broker):
    url = f"mqtt://127.0.0.1:{broker.port}"
    async with watching(broker.port) as w, mqtt_rig(tmp_path, url, mqtt_pipeline.plan_with_zones) as rig, \
            gcs(rig.gcs_port) as g:
        await w.wait(f"{BASE}/status", lambda d: d["state"] == "IDLE")
        t0 = time.monotonic()
        first = await trigger_survey(g, 1.0, 0, 0, wait=False)
        assert first.first == mavlink.MAV_RESULT_ACCEPTED and first.survey_id == 1
        st = (await w.wait(f"{BASE}/status", lambda d: d["state"] == "CAPTURING", t0, 5)).json
        assert st["survey_id"] == 1 and st["origin"] == "mavlink" and st["requester"] == "255/190"
        # one state machine: an MQTT command meanwhile is refused as busy
        t1 = await w.publish(f"{BASE}/cmd/survey", b'{"duration_s": 3}')
        rep = (await w.wait(f"{BASE}/cmd/reply", since=t1, timeout_s=5)).json
        assert not rep["accepted"] and rep["error"] == "busy with survey 1"
        res = (await w.wait(f"{BASE}/result", since=t0, timeout_s=100)).json
        assert res["ok"] and res["origin"] == "mavlink" and res["upload"] is None  # param7 = 0: plan only
        assert res["mission"]["items"] > 0 and res["selected_zone"] == 0
        # status and result are separate topics: DONE may arrive just after the result
        await w.wait(f"{BASE}/status", lambda d: d["state"] == "DONE", t0, 5)
        assert w.states(t0) == ["CAPTURING", "PROCESSING", "PLANNING", "DONE"]
        assert rig.peer.mission_uploads == 0


async def test_last_will_marks_vehicle_offline_when_daemon_is_killed(tmp_path, broker):
    """`dropzone run --mqtt URL` as a process: online status, then SIGKILL → the broker's Last-Will."""
    ap_port, gcs_port = free_udp_port(), free_udp_port()
    frames = tmp_path / "frames"
    frames.mkdir()
    with AutopilotPeer(ap_port, gcs_port):
        async with watching(broker.port) as w:
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "mission.cli", "run", "--connect", f"udpout:127.0.0.1:{ap_port}",
                "--camera", f"dir:{frames}", "--mqtt", f"mqtt://127.0.0.1:{broker.port}",
                "--survey-dir", str(tmp_path / "surveys"), cwd=REPO,
                stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE,
                env={**os.environ, "PYTHONPATH": str(REPO)})
            try:
                await w.wait(f"{BASE}/status", lambda d: d["state"] == "IDLE" and d["online"], timeout_s=25)
                t_kill = time.monotonic()
                proc.send_signal(signal.SIGKILL)
                await proc.wait()
                off = await w.wait(f"{BASE}/status", lambda d: d["state"] == "OFFLINE", t_kill, 10)
                assert off.json == {"vehicle": V, "online": False, "state": "OFFLINE"}
            finally:
                if proc.returncode is None:
                    proc.kill()
                    await proc.wait()
            # retained: a dashboard connecting after the crash sees the vehicle offline
            async with watching(broker.port) as late:
                st = await late.wait(f"{BASE}/status", timeout_s=3)
                assert st.retain and st.json["state"] == "OFFLINE"
