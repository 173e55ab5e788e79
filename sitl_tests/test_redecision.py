"""In-flight re-decision on the simulated vehicle: reject zone #1 in flight, end hovering over zone #2.

The closed loop of :mod:`sitl_tests.closed_loop` (sim + daemon + oracle perception, in-process)
uploads and starts the DDTO mission to the best zone.  While the vehicle is still on the trunk the
ground station rejects the zone being approached (``MAV_CMD_USER_2`` param1 = 1, param2 = 0, as
``dropzone trigger --reject`` sends it); the daemon switches to the precomputed branch to the next
zone from the vehicle's latest odometry, uploads and verifies it and restarts AUTO; the vehicle ends
hovering over zone #2, whose ground is safe in the scene's truth.  Rejected past the branch point
instead, the daemon solves afresh from the vehicle's state (in the worker) — same outcome.  Printed: the time from the
rejection to the verified new mission (daemon side) and to the final ACK (ground-station side).
"""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import numpy as np
import pytest

from mission.ground import reject_zone
from mission.mavlink_env import mavlink2 as mavlink
from perception.groundtruth import read_terrain
from planner.replan import branch_from_here, remaining_zones
from planner.zone_metrics import footprint_safe_in_truth
from sitl_tests.closed_loop import fly_closed_loop
from sitl_tests.conftest import wait_until

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(240)]

HOVER_HEIGHT_M = 5.0  # PlannerConfig.hover_height_m default
REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("when,source", [("mid-trunk", "branch"), ("past the branch point", "solve")])
async def test_rejecting_zone_1_in_flight_flies_to_zone_2(tmp_path, when, source):
    seen: dict = {}

    async def reject_in_flight(sim, daemon, g, res):
        kept = daemon.kept
        assert kept is not None, "the daemon kept no plan after the upload"
        left = remaining_zones(kept.ddto, {kept.zone.rank})
        assert left, f"a single-zone plan ({[z.rank for z in kept.ddto.zones]}): nothing to switch to"
        nxt = left[0][0]
        seen.update(first=kept.zone.rank, second=kept.ddto.zones[nxt].rank, trunk=kept.ddto.trunk_knots)

        def mid_trunk() -> bool:  # moved off the trunk's first knot, still before the branch point
            s = daemon.odometry.latest
            sw = None if s is None else branch_from_here(kept.ddto, kept.flown, nxt, s.pos_enu_m)
            return sw is not None and sw.knot >= 1

        def past_branch_point() -> bool:  # on its way to zone 1, off the part shared with zone 2's branch
            s = daemon.odometry.latest
            return (s is not None and branch_from_here(kept.ddto, kept.flown, nxt, s.pos_enu_m) is None
                    and float(np.hypot(*(s.pos_enu_m[:2] - kept.zone.xyz[:2]))) > 2.0)
        ready = mid_trunk if source == "branch" else past_branch_point
        assert await wait_until(ready, 30.0, 0.05), f"the vehicle was never {when}"
        r = await reject_zone(g, 0, timeout_s=120.0)
        seen.update(gcs_s=r.final_s, result=r, event=daemon.last_redecision)
        # once the vehicle is over zone #2 and the winch item runs, zone #2 is not left any more
        st = sim.state()
        n, mark = st.mission_count, len(st.reached)
        assert await wait_until(lambda: (n - 1) in sim.state().reached[mark:], 90.0, 0.1), "new mission not flown"
        assert await wait_until(lambda: (daemon.mission_current or (0,))[0] == n - 1, 5.0, 0.05)
        seen["late"] = await reject_zone(g, 0, timeout_s=30.0)
        return mark

    res = await fly_closed_loop(tmp_path, "culvert", speedup=2.0, in_flight=reject_in_flight, flight_timeout_s=90.0)
    r, ev = seen["result"], seen["event"]
    assert r.first == mavlink.MAV_RESULT_IN_PROGRESS and r.ok, r
    assert r.zone_rank == seen["second"], (r, seen)
    assert ev.kind == "switched" and ev.source == source, ev  # mid-trunk: the precomputed branch, else a solve
    assert ev.rejected_rank == seen["first"] and ev.zone_rank == seen["second"]
    assert any("rejected" in t for t in r.statustext), r.statustext  # narrated to the ground station
    late = seen["late"]
    assert late.final == mavlink.MAV_RESULT_DENIED and "deployment under way" in late.reason, late
    assert res.upload is not None and res.upload.ok and res.upload.verified, res.upload
    assert res.summary.get("flown") is True, res.summary
    # the vehicle hovers over zone #2, on ground that is safe in the truth
    report = json.loads((res.out / "report.json").read_text())
    zone = next(z for z in report["zones"] if z["rank"] == seen["second"])
    pos, zxyz = res.final_enu_m, np.asarray(zone["xyz"], dtype=np.float64)
    horiz = float(np.hypot(pos[0] - zxyz[0], pos[1] - zxyz[1]))
    assert horiz <= 1.0, (pos, zxyz, horiz)
    height = float(pos[2] - zxyz[2])
    assert abs(height - HOVER_HEIGHT_M) <= 1.0 or height < 0.3, (pos, zxyz, height)
    first = next(z for z in report["zones"] if z["rank"] == seen["first"])
    assert np.hypot(*(pos[:2] - np.asarray(first["xyz"][:2]))) > 1.0  # not where zone #1 was
    truth = read_terrain(res.scene / "groundtruth" / "terrain.npz")
    radius = float(report.get("zone_settings", {}).get("footprint_radius_m", 1.0))
    assert footprint_safe_in_truth(truth, pos[:2], radius), (pos, radius)
    print(f"\nrejected zone {seen['first']} {when} (trunk {seen['trunk']} knots, {source}) -> zone {seen['second']}: "
          f"rejection -> verified new mission {ev.elapsed_s:.2f} s (daemon), -> final ACK {seen['gcs_s']:.2f} s "
          f"(ground station); hover error {horiz:.2f} m, height {height:.1f} m")


# ------------------------------------------------------------------ the daemon's reject path, on the autopilot peer
# (sitl_tests.autopilot_peer: flies north-east at 2 m/s, stores missions as ArduPilot does)


def _flat_map(center_xy, half_m: float = 60.0, res: float = 1.0):
    """A flat, known, traversable map about ``center_xy`` (the fresh solve's terrain)."""
    from perception.traversability import clearance_m
    from perception.types import TraversabilityMap

    n = int(2 * half_m / res)
    z, one = np.zeros((n, n)), np.ones((n, n))
    known = np.ones((n, n), dtype=bool)
    return TraversabilityMap(x0=center_xy[0] - half_m, y0=center_xy[1] - half_m, res=res, height=z, slope=z.copy(),
                             roughness=z.copy(), clearance=clearance_m(~known, res), T_geo=one, T_sem=one.copy(),
                             conf=one.copy(), T=one.copy(), class_id=np.full((n, n), 2, np.uint8),
                             count=known.astype(np.int64), known=known)


#: A coarse horizon for the kept plans (a quick solve); the daemon's own fresh solves use its config.
KEPT_PLANNER = {"N": 12, "dt_s": 2.5}


async def _keep_plan(daemon, tmp_path, start_offset_m=(0.0, 0.0)):
    """Plan a 3-zone DDTO from just ahead of the vehicle (or ``start_offset_m`` off it) and keep it as a
    survey would have; OUT/maps.npz is a flat map for a fresh solve.  Solved off the event loop (the
    odometry keeps flowing), and returns once the daemon's odometry is fresh again."""
    from mission.daemon import KeptPlan
    from perception.maps_io import save_maps_npz
    from perception.types import Zone
    from planner.ddto import DDTOPlanner

    s = daemon.odometry.latest
    start = s.pos_enu_m + 0.5 * s.vel_enu_m_s + np.array([*start_offset_m, 0.0])  # just ahead: it flies onto it
    zones = [Zone(rank=r, xyz=np.array([start[0] + dx, start[1] + dy, 0.0]), T=0.9, J=0.9, reachable=True)
             for r, (dx, dy) in ((1, (14.0, 22.0)), (2, (24.0, 12.0)), (3, (2.0, 26.0)))]
    out = tmp_path / "out"
    out.mkdir(exist_ok=True)
    save_maps_npz(_flat_map(start[:2]), out / "maps.npz")
    cfg = daemon.config.planner.model_copy(update=KEPT_PLANNER)
    plan = await asyncio.to_thread(DDTOPlanner(cfg, k_max=3).plan, start, s.vel_enu_m_s, zones, 0.0)
    daemon.kept = KeptPlan(7, plan, 0, out, daemon.link.origin, start=True)
    assert await wait_until(lambda: time.monotonic() - daemon.odometry.latest.t < 0.5, 10.0), "odometry stale"
    return plan


def _mission_end_enu(peer, origin):
    """ENU position (m) of the last positional item the peer stores (the hover point)."""
    from perception.geometry import geodetic_to_enu

    nav = [it for it in peer.mission[1:] if it.x != 0 or it.y != 0]
    it = nav[-1]
    return np.asarray(geodetic_to_enu(it.x * 1e-7, it.y * 1e-7, origin[2] + it.z, origin), dtype=np.float64)


async def _reject(rig, rank=0):
    from sitl_tests.conftest import gcs

    async with gcs(rig.gcs_port) as g:
        return await reject_zone(g, rank, timeout_s=120.0)


async def _cli_reject(rig, *args: str) -> tuple[int, str]:
    """``dropzone trigger --reject ARGS`` as a separate process: (exit code, stdout + stderr)."""
    import os
    import sys

    repo = REPO
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "mission.cli", "trigger", "--connect", f"udpout:127.0.0.1:{rig.gcs_port}",
        "--timeout", "60", "--reject", *args, cwd=repo, stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.STDOUT, env={**os.environ, "PYTHONPATH": str(repo)})
    out, _ = await asyncio.wait_for(proc.communicate(), 90)
    return int(proc.returncode or 0), out.decode()


async def test_reject_without_a_kept_plan_is_denied_with_the_reason(rig_factory):
    from sitl_tests import fake_pipeline

    async with rig_factory(fake_pipeline.fails) as rig:
        r = await _reject(rig)
        assert r.final == mavlink.MAV_RESULT_DENIED and not r.ok, r
        assert "no plan kept" in r.reason, r.statustext
        rc, text = await _cli_reject(rig)  # `dropzone trigger --reject`: a failing exit code and the reason
        assert rc != 0 and "MAV_RESULT_DENIED" in text and "no plan kept" in text, text
        assert rig.peer.mission_uploads == 0


async def test_reject_switches_to_the_precomputed_branch_then_strikes_and_runs_out(rig_factory, tmp_path):
    from sitl_tests import fake_pipeline

    async with rig_factory(fake_pipeline.fails) as rig:
        d = rig.daemon
        plan = await _keep_plan(d, tmp_path)
        assert plan.trunk_knots >= 1, plan.deferral_knots
        r = await _reject(rig)          # zone 1 is being approached: switch to the branch to zone 2
        assert r.first == mavlink.MAV_RESULT_IN_PROGRESS and r.ok and r.zone_rank == 2, r
        ev = d.last_redecision
        assert ev.kind == "switched" and ev.source == "branch" and ev.rejected_rank == 1, ev
        assert d.kept.flown == 1 and d.kept.rejected == {1}
        assert d.last_upload.ok and d.last_upload.verified and rig.peer.mission_uploads == 1
        assert rig.peer.started  # the survey asked for AUTO: started again
        end = _mission_end_enu(rig.peer, d.link.origin)
        np.testing.assert_allclose(end[:2], plan.zones[1].xyz[:2], atol=0.6)
        assert abs(end[2] - (plan.zones[1].xyz[2] + d.config.planner.hover_height_m)) < 0.6
        rc, text = await _cli_reject(rig, "3")  # not the zone approached: struck, the mission stays
        assert rc == 0 and "now flying to zone 2" in text and "zone 3 rejected" in text, text
        assert d.kept.rejected == {1, 3} and rig.peer.mission_uploads == 1
        r = await _reject(rig, 1)       # already rejected
        assert r.final == mavlink.MAV_RESULT_DENIED and "already rejected" in r.reason, r
        r = await _reject(rig)          # zone 2 was the last one left
        assert r.final == mavlink.MAV_RESULT_DENIED and "no branch left" in r.reason, r
        assert rig.peer.mission_uploads == 1


async def test_reject_off_the_planned_path_solves_afresh_from_the_vehicle(rig_factory, tmp_path):
    from sitl_tests import fake_pipeline

    async with rig_factory(fake_pipeline.fails) as rig:
        d = rig.daemon
        plan = await _keep_plan(d, tmp_path, start_offset_m=(-8.0, 6.0))  # the vehicle is 10 m off the trunk
        done = []
        verdict = d.reject(0, "re-check: water on zone 1", by="onboard", on_done=done.append)  # the onboard API
        assert verdict.accepted and not verdict.done and verdict.rank == 1, verdict
        assert await wait_until(lambda: bool(done), 120.0, 0.1), "the re-decision never ended"
        ev = done[0]
        assert ev.kind == "switched" and ev.source == "solve" and ev.zone_rank == 2 and ev.by == "onboard", ev
        # the new plan starts where the vehicle was and keeps the zones left as its branches
        assert [z.rank for z in d.kept.ddto.zones] == [2, 3] and d.kept.flown == 0
        end = _mission_end_enu(rig.peer, d.link.origin)
        np.testing.assert_allclose(end[:2], plan.zones[1].xyz[:2], atol=0.6)
        print(f"\nfresh solve: rejection -> verified new mission {ev.elapsed_s:.2f} s")


async def test_failed_upload_keeps_the_old_mission_and_a_retry_works(rig_factory, tmp_path):
    from sitl_tests import fake_pipeline

    async with rig_factory(fake_pipeline.fails, upload_item_timeout_s=0.3, upload_retries=2) as rig:
        d = rig.daemon
        await _keep_plan(d, tmp_path)
        done = []
        rig.peer.silent.set()  # the autopilot stops answering: the upload cannot complete
        assert d.reject(0, by="onboard", on_done=done.append).accepted
        assert await wait_until(lambda: bool(done), 60.0, 0.1)
        ev = done[0]
        assert ev.kind == "failed" and "old mission stays" in ev.text, ev
        assert rig.peer.mission_uploads == 0 and d.kept.rejected == set() and d.kept.flown == 0
        rig.peer.silent.clear()
        assert await wait_until(lambda: d.link.connected and time.monotonic() - d.odometry.latest.t < 0.5, 10.0)
        await _keep_plan(d, tmp_path)  # from where the vehicle is now
        done.clear()
        assert d.reject(0, by="onboard", on_done=done.append).accepted
        assert await wait_until(lambda: bool(done), 60.0, 0.1)
        assert done[0].kind == "switched" and rig.peer.mission_uploads == 1, done[0]


async def test_cancel_param_other_than_0_or_1_is_denied(rig_factory):
    from sitl_tests import fake_pipeline
    from sitl_tests.conftest import gcs

    async with rig_factory(fake_pipeline.fails) as rig, gcs(rig.gcs_port) as g:
        with g.subscribe({"COMMAND_ACK"}, lambda m: m.command == mavlink.MAV_CMD_USER_2) as sub:
            for p1, want in ((5.0, mavlink.MAV_RESULT_DENIED), (0.0, mavlink.MAV_RESULT_FAILED)):  # 0: cancel, none runs
                g.send(g.mav.command_long_encode(1, 191, mavlink.MAV_CMD_USER_2, 0, p1, 0, 0, 0, 0, 0, 0))
                ack = await sub.get(5.0)
                assert ack is not None and ack.result == want, (p1, ack)


# ------------------------------------------------------------------ MQTT cmd/reject against a real mosquitto


def _mosquitto():
    from sitl_tests.mosquitto import mosquitto_binary

    return mosquitto_binary()


@pytest.mark.mqtt
@pytest.mark.skipif(_mosquitto() is None, reason="mosquitto broker not installed (apt-get install mosquitto)")
async def test_mqtt_reject_replies_twice_and_narrates_on_status(tmp_path):
    from sitl_tests import fake_pipeline
    from sitl_tests.mosquitto import Mosquitto
    from sitl_tests.mqtt_rig import BASE, mqtt_rig, watching

    with Mosquitto(tmp_path / "broker") as broker:
        url = f"mqtt://127.0.0.1:{broker.port}"
        async with watching(broker.port) as w, mqtt_rig(tmp_path, url, fake_pipeline.fails) as rig:
            await w.wait(f"{BASE}/status", lambda d: d["state"] == "IDLE" and d["online"])
            t0 = await w.publish(f"{BASE}/cmd/reject", "")               # nothing flown yet: refused
            no = (await w.wait(f"{BASE}/cmd/reply", lambda d: d["command"] == "reject", t0)).json
            assert no["accepted"] is False and "no plan kept" in no["error"], no
            plan = await _keep_plan(rig.daemon, tmp_path)
            t1 = await w.publish(f"{BASE}/cmd/reject", json.dumps({"rank": 1, "reason": "crowd", "request_id": "rj-1"}))
            first = (await w.wait(f"{BASE}/cmd/reply", lambda d: d["request_id"] == "rj-1", t1)).json
            assert first["accepted"] is True and first["done"] is False and first["rejected_rank"] == 1, first
            done = (await w.wait(f"{BASE}/cmd/reply", lambda d: d["request_id"] == "rj-1" and d.get("done"), t1,
                                 timeout_s=60)).json
            assert done["accepted"] is True and done["zone_rank"] == 2 and done["error"] is None, done
            steps = [s["redecision"] for s in w.statuses(t1) if "redecision" in s]
            assert [s["kind"] for s in steps] == ["rejected", "switched"], steps
            assert "crowd" in steps[0]["text"] and steps[1]["source"] == "branch" and steps[1]["by"] == "mqtt:rj-1"
            assert rig.daemon.last_upload.ok and rig.peer.mission_uploads == 1
            end = _mission_end_enu(rig.peer, rig.daemon.link.origin)
            np.testing.assert_allclose(end[:2], plan.zones[1].xyz[:2], atol=0.6)
            t2 = await w.publish(f"{BASE}/cmd/reject", b'{"rank": -3}')    # invalid payload: an error reply
            bad = (await w.wait(f"{BASE}/cmd/reply", lambda d: d["command"] == "reject", t2)).json
            assert bad["accepted"] is False and "rank" in bad["error"], bad
