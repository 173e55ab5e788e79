"""The perception-in-the-loop rig: sim (or any autopilot) + daemon + ground station, and its checks.

:func:`fly_closed_loop` runs one loop on the simulated vehicle over loopback UDP: a synthetic scene
bundle, the sim rendering frames of it at its pose (with sidecar truth), the daemon capturing them
over its ``dir:`` source while the sim flies the survey the ground station's trigger started, the
worker running perception from the captured frames' truth (:func:`mission.sim_truth.oracle_pipeline`)
or, with ``oracle=None``, the CPU backends on the captured frames (the truth is attached to the
captured bundle only after the run, for the checks), zones, the DDTO plan, upload and the sim
flying it.  :func:`check_outcome` is shared with the
ArduPilot SITL test: the vehicle ends over (or in) the selected zone, which is safe in the scene's
ground truth and has a UGV path to the entrance there.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mission.capture import DirectorySource
from mission.daemon import SurveyDaemon, default_pipeline
from mission.ground import TriggerResult, trigger_survey
from mission.link import MavlinkLink
from mission.mavlink_env import mavlink2 as mavlink
from mission.sim.background import SimThread
from mission.sim.camera import load_scene_view
from mission.sim.config import SimConfig
from mission.sim.synth.generate import SynthParams, synthesize
from mission.sim.truth import default_truth_dir
from mission.sim_truth import attach_sim_truth, oracle_pipeline
from perception.bundle import read_bundle
from perception.config import Config
from perception.groundtruth import read_poses_csv, read_terrain
from planner.zone_metrics import footprint_safe_in_truth, zone_metrics_from_report
from sitl_tests.conftest import gcs, wait_until
from sitl_tests.netutil import free_udp_port

__all__ = ["LoopResult", "InFlight", "make_scene", "survey_area", "loop_config", "fly_closed_loop", "trigger_and_follow", "check_outcome"]

FRAME_SIZE = (240, 180)


@dataclass
class LoopResult:
    """What one loop did: wall times per phase (s), the daemon's summary and the paths it wrote."""

    scene: Path
    times: dict[str, float] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)
    trigger: TriggerResult | None = None
    final_ack_lost: bool = False
    accepted_ack_lost: bool = False
    final_enu_m: np.ndarray | None = None
    upload: Any = None
    sim_stats: dict[str, int] = field(default_factory=dict)

    @property
    def bundle(self) -> Path:
        return Path(self.summary["bundle"])

    @property
    def out(self) -> Path:
        return Path(self.summary["out"])


#: ``in_flight(sim, daemon, gcs_link, result)``: what a test does once the mission is uploaded and
#: started (the ground-station link still open).  It returns the number of entries of the sim's
#: ``reached`` list from before the last mission it had uploaded (None: all, when it returns); the
#: loop then waits for that mission's last item among the later entries.
InFlight = Callable[[Any, SurveyDaemon, MavlinkLink, LoopResult], Awaitable[int | None]]


def make_scene(root: Path, kind: str, seed: int = 0, size: tuple[int, int] = FRAME_SIZE) -> Path:
    """A small synth bundle (the sim's world and the ground truth): 240x180 camera, 20 m altitude."""
    return Path(synthesize(SynthParams(scene=kind, seed=seed, altitude=20.0, frames=2, width=size[0],
                                       height=size[1]), root / f"scene-{kind}"))


def survey_area(scene: Path, half_x_m: float = 8.0, half_y_m: float = 6.0) -> tuple[float, float, float, float]:
    """A small survey rectangle (xmin, xmax, ymin, ymax; ENU m) about the scene's entrance.

    Two lawnmower lines at 20 m: the sim finishes them and hovers before an 8 s capture ends (the
    planner refuses to start from a vehicle faster than its speed limit), while the frames' 28x21 m
    footprints still cover the entrance, the zones around it and the UGV paths between.
    """
    ex, ey = json.loads((scene / "groundtruth" / "scene.json").read_text())["entrance"]["xyz"][:2]
    return (ex - half_x_m, ex + half_x_m, ey - half_y_m, ey + half_y_m)


def loop_config(tmp_path: Path, **mission: Any) -> Config:
    """Daemon settings for a loop on loopback (a lossy link needs the longer link timeout and retries)."""
    m = {"survey_dir": str(tmp_path / "surveys"), "link_timeout_s": 3.0, "upload_item_timeout_s": 0.4,
         "upload_retries": 10, **mission}
    return Config.model_validate({"mission": m, "capture": {"min_good_frames": 8}})


async def trigger_and_follow(gcs_link: MavlinkLink, daemon: SurveyDaemon, survey_s: float, max_frames: int,
                             timeout_s: float, result: LoopResult) -> None:
    """``trigger_survey`` (upload and start) followed to its final ACK.

    Two ACKs can be lost on a lossy link and ``trigger_survey`` does not recover from either: the
    daemon sends its final COMMAND_ACK once (when the daemon is done and the ground station has not
    heard it within 5 s, the wait ends with ``result.final_ack_lost``), and when the ACCEPTED ACK is
    lost the first one heard is IN_PROGRESS, which ``trigger_survey`` returns as the first and final
    result (``result.accepted_ack_lost``; the wait goes on for the daemon).  Either way the test then
    judges the daemon's own result.
    """
    task = asyncio.create_task(trigger_survey(gcs_link, survey_s, max_frames, 2, wait=True, timeout_s=timeout_s))

    def daemon_done() -> bool:
        return daemon.machine.status.state.name in ("DONE", "FAILED")

    try:
        await wait_until(lambda: task.done() or daemon_done(), timeout_s, 0.1)
        if not task.done():
            await wait_until(task.done, 5.0, 0.1)
        if task.done():
            result.trigger = task.result()
            if result.trigger.first == mavlink.MAV_RESULT_IN_PROGRESS:
                result.accepted_ack_lost = True
                await wait_until(daemon_done, timeout_s, 0.1)
        else:
            result.final_ack_lost = True
    finally:
        if not task.done():
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)


async def fly_closed_loop(tmp_path: Path, kind: str, *, loss: float = 0.0, seed: int = 0, speedup: float = 4.0,
                          strict_readback: bool = False,
                          survey_s: float = 8.0, max_frames: int = 0, flight_timeout_s: float = 40.0,
                          log: Callable[[str], None] = print, oracle: str | None = "all",
                          frame_size: tuple[int, int] = FRAME_SIZE, pipeline_timeout_s: float = 90.0,
                          in_flight: InFlight | None = None) -> LoopResult:
    """One closed loop on the sim (see the module docstring); returns when the mission is flown or timed out.

    ``oracle`` None runs the configured CPU perception backends on the captured frames.
    ``in_flight`` runs once the mission is uploaded (see :data:`InFlight`); the mission then counts
    as flown when the last item of the mission on the vehicle is reached after the mark it returns.
    """
    t0 = time.monotonic()
    scene = make_scene(tmp_path, kind, seed, frame_size)
    res = LoopResult(scene)
    res.times["scene"] = time.monotonic() - t0
    view = load_scene_view(scene)
    frames = tmp_path / "frames"
    area = survey_area(scene)
    truth = default_truth_dir(frames)
    sim_cfg = SimConfig(connect=f"udpin:127.0.0.1:{free_udp_port()}", gcs=f"udpin:127.0.0.1:{free_udp_port()}",
                        frames_dir=frames, truth_dir=truth, speedup=speedup, start_airborne=True, camera_hz=2.0,
                        deny_odometry=True, loss=loss, seed=seed, timesync_period_s=0.0,
                        survey_area_enu_m=area, strict_readback=strict_readback)
    cfg = loop_config(tmp_path)
    pipeline = oracle_pipeline(truth, scene, oracle) if oracle else default_pipeline
    with SimThread(sim_cfg, view) as sim:
        companion = "udpout:" + sim_cfg.connect.split(":", 1)[1]
        gcs_port = int(sim_cfg.gcs.rsplit(":", 1)[1])  # type: ignore[union-attr]
        async with MavlinkLink(companion, link_timeout_s=cfg.mission.link_timeout_s) as link, \
                DirectorySource(frames) as source:
            daemon = SurveyDaemon(link, source, cfg, pipeline=pipeline, camera_model=view.camera)
            async with asyncio.TaskGroup() as tg:
                run = tg.create_task(daemon.run(), name="daemon")
                try:
                    assert await link.wait_autopilot(10.0) is not None, "no autopilot heartbeat"
                    assert await wait_until(lambda: len(daemon.odometry) >= 5, 10.0), "no odometry"
                    res.times["connect"] = time.monotonic() - t0 - res.times["scene"]
                    t1 = time.monotonic()
                    async with gcs(gcs_port) as g:
                        await trigger_and_follow(g, daemon, survey_s, max_frames, pipeline_timeout_s, res)
                        res.times["trigger_to_upload"] = time.monotonic() - t1
                        status = daemon.machine.status
                        res.summary = status.result if isinstance(status.result, dict) else {}
                        res.upload = daemon.last_upload
                        log(f"{kind}: daemon {status.state.name}: {status.message} {status.error or ''}")
                        t2 = time.monotonic()
                        reached_before = 0
                        if in_flight is not None and res.upload is not None and res.upload.ok:
                            mark = await in_flight(sim, daemon, g, res)
                            res.upload = daemon.last_upload
                            reached_before = len(sim.state().reached) if mark is None else mark

                        def flown() -> bool:
                            st = sim.state()
                            return st.mission_count > 1 and (st.mission_count - 1) in st.reached[reached_before:]

                        if res.upload is not None and res.upload.ok:
                            await wait_until(flown, flight_timeout_s, 0.1)
                    res.times["flight"] = time.monotonic() - t2
                    st = sim.state()
                    res.final_enu_m = np.array([st.pos_ned_m[1], st.pos_ned_m[0], -st.pos_ned_m[2]])
                    res.summary["flown"] = flown()
                    res.summary["sim_reached"] = list(st.reached)
                    if sim.vehicle is not None and sim.vehicle.companion is not None:
                        res.sim_stats = dict(sim.vehicle.companion.stats)
                finally:
                    run.cancel()
    res.times["total"] = time.monotonic() - t0
    if not oracle and res.summary.get("bundle"):
        attach_sim_truth(res.bundle, truth, scene)  # for check_outcome; perception never saw it
    return res


def check_outcome(res: LoopResult, scene: Path, hover_tol_m: float = 1.0,
                  hover_height_m: float | None = None, max_stamp_err_m: float = 1.5,
                  backend: dict[str, str] | None = None) -> dict[str, Any]:
    """Assert the loop's outcome against the scene's ground truth; returns the zone metrics.

    The report is the one the daemon's worker wrote for the captured bundle (its groundtruth/ holds
    the captured frames' truth); the vehicle's last position ``res.final_enu_m`` (world ENU m) must be
    within ``hover_tol_m`` horizontally of the selected zone, at the plan's hover height above it or
    on the ground there.  Each captured frame's odometry position (interpolated at its capture time)
    must lie within ``max_stamp_err_m`` of its true camera position.  ``backend`` is the report's
    expected ``backend`` section (default: both stages from the oracle).
    """
    report = json.loads((res.out / "report.json").read_text())
    assert report["inputs"]["bundle"] == str(res.bundle.resolve()), report["inputs"]
    assert report["backend"] == (backend or {"reconstruction": "oracle", "segmentation": "oracle"}), report["backend"]
    frames = res.summary["capture"]["frames"]
    assert report["inputs"]["frames"] == frames >= 8
    idx, T_wc = read_poses_csv(res.bundle / "groundtruth" / "poses.csv")
    assert len(idx) == frames  # every captured frame got its own truth
    # ... and the capture stamped each frame where the MAVLink odometry puts the vehicle when it was taken
    bundle = read_bundle(res.bundle, check_images=False)
    odom = bundle.odometry
    p_odom = np.stack([np.interp(bundle.frame_times, odom.t, odom.position_enu_m[:, k]) for k in range(3)], axis=1)
    stamp_err = np.linalg.norm(p_odom - T_wc[:, :3, 3], axis=1)
    assert stamp_err.max() < max_stamp_err_m, stamp_err
    assert report["stopped_after"] == "trajectory", report.get("error")
    rank = report["selected_zone"]
    zone = next(z for z in report["zones"] if z["rank"] == rank)
    truth = read_terrain(scene / "groundtruth" / "terrain.npz")
    entrance = np.asarray(json.loads((scene / "groundtruth" / "scene.json").read_text())["entrance"]["xyz"])
    metrics = zone_metrics_from_report(report, truth, entrance)
    assert metrics["zone_safe"] is True, (zone, metrics)
    assert metrics["zone_reachable"] is True, (zone, metrics)
    assert zone["reachable"] and zone["ugv_path_m"] is not None and zone["ugv_path_m"] > 0, zone
    assert res.upload is not None and res.upload.ok and res.upload.verified, res.upload
    assert res.summary.get("started") is True, res.summary
    assert res.summary.get("flown") is True, res.summary
    pos = res.final_enu_m
    assert pos is not None
    zxyz = np.asarray(zone["xyz"], dtype=np.float64)
    horiz = float(np.hypot(pos[0] - zxyz[0], pos[1] - zxyz[1]))
    assert horiz <= hover_tol_m, (pos, zxyz, horiz)
    height = float(pos[2] - zxyz[2])
    if hover_height_m is not None:
        assert height < 0.3 or abs(height - hover_height_m) <= 1.0, (pos, zxyz, height)
    # where the vehicle actually is, the ground under its footprint is safe in truth
    radius = float(report.get("zone_settings", {}).get("footprint_radius_m", 1.0))
    assert footprint_safe_in_truth(truth, pos[:2], radius), (pos, radius)
    return {**metrics, "horizontal_error_m": round(horiz, 3), "height_above_zone_m": round(height, 2),
            "frame_stamp_err_max_m": round(float(stamp_err.max()), 3)}
