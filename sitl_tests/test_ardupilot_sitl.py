"""The closed loop against a real ArduPilot SITL, when ``DROPZONE_ARDUPILOT_SITL`` names its binary.

``DROPZONE_ARDUPILOT_SITL=/path/to/arducopter [DROPZONE_ARDUPILOT_PARAMS=/path/to/copter.parm]
python -m pytest sitl_tests/test_ardupilot_sitl.py -s``.  SITL starts as ``<bin> --model + --speedup 1
-I0 [--defaults PARAMS]``; the ground station is on SERIAL0 (tcp:127.0.0.1:5760), the daemon on
SERIAL1 (tcp:127.0.0.1:5762).  The ground station arms, takes off in GUIDED and, once it has
triggered the survey (ArduPilot routes the command to the companion), flies a lawnmower over the
scene's entrance while our renderer writes camera frames of the synthetic scene at the pose
ArduPilot reports into the daemon's ``dir:`` folder.  The daemon captures, runs perception from
the captured frames' truth, plans, uploads and starts the mission; ArduPilot flies it in AUTO.
Without the variable that case is skipped, with the reason; the same test always runs against
``sitl_tests/fake_arducopter.py`` (our simulator behind SITL's ports, storing missions as
ArduCopter does), which proves the harness, never ArduPilot compatibility.  Nothing is downloaded.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import time
from pathlib import Path

import numpy as np
import pytest

from mission.capture import DirectorySource
from mission.daemon import SurveyDaemon
from mission.mavlink_env import mavlink2 as mavlink
from mission.sim.camera import FrameWriter, load_scene_view
from mission.sim.survey import path_length_m
from mission.sim.truth import default_truth_dir
from mission.sim_truth import oracle_pipeline
from sitl_tests.ardupilot_rig import (
    PARAMS_ENV,
    PoseTracker,
    ardupilot_sitl,
    fly_survey,
    open_link,
    prepare_flight,
    render_camera,
    sitl_binary,
    survey_points,
)
from sitl_tests.closed_loop import LoopResult, check_outcome, loop_config, make_scene, survey_area, trigger_and_follow
from sitl_tests.conftest import wait_until

BINARY, WHY = sitl_binary()
FAKE = Path(__file__).resolve().parent / "fake_arducopter.py"
pytestmark = [pytest.mark.sitl, pytest.mark.slow, pytest.mark.timeout(420)]

ALT_M = 20.0
SPEED_M_S = 4.0  # the planner refuses to start from above its 6 m/s horizontal limit


@pytest.mark.parametrize("which", ["ardupilot", "fake"])
async def test_closed_loop_against_ardupilot_sitl(tmp_path, which):
    if which == "ardupilot" and BINARY is None:
        pytest.skip(WHY)
    binary = BINARY if which == "ardupilot" else FAKE
    params = Path(os.environ[PARAMS_ENV]) if os.environ.get(PARAMS_ENV) and which == "ardupilot" else None
    t0 = time.monotonic()
    scene = make_scene(tmp_path, "culvert")
    res = LoopResult(scene)
    view = load_scene_view(scene)
    frames = tmp_path / "frames"
    truth = default_truth_dir(frames)
    writer = FrameWriter(frames, "png", truth_dir=truth, camera=view.camera)
    cfg = loop_config(tmp_path)
    with ardupilot_sitl(tmp_path / "sitl", binary, params):
        async with contextlib.AsyncExitStack() as stack:
            # SITL waits for SERIAL0 before it runs: the ground station first
            gcs = await open_link(stack, "tcp:127.0.0.1:5760", system_id=255, component_id=190,
                                  mav_type=mavlink.MAV_TYPE_GCS, stream_rate_hz=10.0, adopt_system_id=False,
                                  link_timeout_s=5.0)
            link = await open_link(stack, "tcp:127.0.0.1:5762", link_timeout_s=cfg.mission.link_timeout_s)
            pose = PoseTracker(gcs)
            stack.callback(pose.close)
            source = await stack.enter_async_context(DirectorySource(frames))
            daemon = SurveyDaemon(link, source, cfg, pipeline=oracle_pipeline(truth, scene), camera_model=view.camera)
            async with asyncio.TaskGroup() as tg:
                run = tg.create_task(daemon.run(), name="daemon")
                camera = tg.create_task(render_camera(pose, view, writer), name="camera")
                flyer = None
                try:
                    assert await wait_until(lambda: pose.ready and link.origin is not None
                                            and len(daemon.odometry) >= 5, 120.0), \
                        f"no position from SITL (EKF/GPS) within 120 s: {pose.texts[-5:]}"
                    await prepare_flight(gcs, pose, ALT_M, SPEED_M_S)
                    res.times["boot_to_airborne"] = time.monotonic() - t0
                    pts = survey_points(survey_area(scene), ALT_M, view, tuple(pose.enu_m[:2]))
                    survey_s = path_length_m(pts, pose.enu_m) / SPEED_M_S + 3.0 * len(pts) + 4.0
                    t1 = time.monotonic()
                    trigger = tg.create_task(trigger_and_follow(gcs, daemon, survey_s, 0, 120.0 + survey_s, res))
                    assert await wait_until(lambda: daemon.machine.status.state.name == "CAPTURING", 10.0)
                    flyer = tg.create_task(fly_survey(gcs, pose, pts), name="survey")
                    # the daemon takes the vehicle over (AUTO) after upload: stop steering it by then
                    await wait_until(lambda: flyer.done() or daemon.machine.status.state.name != "CAPTURING",
                                     survey_s + 30.0, 0.2)
                    flyer.cancel()
                    await trigger
                    res.times["trigger_to_upload"] = time.monotonic() - t1
                    status = daemon.machine.status
                    res.summary = status.result if isinstance(status.result, dict) else {}
                    res.upload = daemon.last_upload
                    assert res.upload is not None and res.upload.ok, (status, res.summary)
                    t2 = time.monotonic()
                    last = res.upload.count - 1
                    res.summary["flown"] = await wait_until(lambda: last in pose.reached, 180.0, 0.2)
                    await asyncio.sleep(1.0)  # settle in the final hold
                    res.times["flight"] = time.monotonic() - t2
                    res.final_enu_m = pose.enu_m.copy()
                    res.summary["reached"] = list(pose.reached)
                finally:
                    for task in (run, camera, flyer):
                        if task is not None:
                            task.cancel()
    res.times["total"] = time.monotonic() - t0
    metrics = check_outcome(res, scene, hover_tol_m=1.5, hover_height_m=5.0, max_stamp_err_m=2.0)
    assert res.final_enu_m is not None and np.isfinite(res.final_enu_m).all()
    print(f"\nArduPilot SITL ({binary.name}): {res.summary['capture']['frames']} frames, "
          f"zone error {metrics['horizontal_error_m']} m, height {metrics['height_above_zone_m']} m; wall "
          + ", ".join(f"{k} {v:.1f} s" for k, v in res.times.items())
          + ("; final ACK lost" if res.final_ack_lost else ""))


#: Items whose storage the recorded round trip does not show (nonzero parameters ArduCopter may
#: drop, round or keep): the table in mission/autopilot_storage.py predicts each read-back.
PROBE_ITEMS = [
    (16, 6, (3.7, 2.0, 1.5, 45.0), 12.3456),  # waypoint: hold, acceptance, pass radius, yaw
    (17, 6, (0.0, 0.0, -12.6, 0.0), 8.0),  # loiter unlimited, radius 12.6 m counter-clockwise
    (19, 6, (7.9, 0.0, -1.0, 1.0), 6.5),  # loiter time, counter-clockwise, x-track from exit
    (21, 6, (3.0, 0.0, 0.0, 0.0), 0.0),  # land, abort altitude 3 m
    (178, 2, (0.0, 4.25, 55.0, 0.0), 0.0),  # change speed: airspeed type, 4.25 m/s, throttle 55 %
    (42600, 2, (1.0, 2.0, 3.25, 0.75), 0.0),  # winch: number, rate-control action, length, rate
]


@pytest.mark.parametrize("which", ["ardupilot", "fake"])
async def test_storage_table_predicts_every_read_back(tmp_path, which):
    """Upload items with distinctive parameters and require the read-back to be exactly what the
    ArduPilot storage table predicts (and verified by meaning)."""
    from mission.autopilot_storage import ARDUPILOT
    from mission.mission_items import MissionItem
    from mission.upload import MissionClient
    from perception.errors import UploadFailed

    if which == "ardupilot" and BINARY is None:
        pytest.skip(WHY)
    binary = BINARY if which == "ardupilot" else FAKE
    probes = PROBE_ITEMS if which == "ardupilot" else [p for p in PROBE_ITEMS if p[0] != 17]  # the sim flies no LOITER_UNLIM
    lat, lon = -353632621, 1491652374
    items = [MissionItem(0, 0, 16, x=lat, y=lon, z=584.0)]
    for k, (cmd, frame, p, z) in enumerate(probes, start=1):
        pos = (lat + 100 * k, lon + 100 * k) if frame != 2 else (0, 0)
        items.append(MissionItem(k, frame, cmd, *p, *pos, z))
    with ardupilot_sitl(tmp_path / "sitl", binary, None):
        async with contextlib.AsyncExitStack() as stack:
            gcs = await open_link(stack, "tcp:127.0.0.1:5760", system_id=255, component_id=190,
                                  mav_type=mavlink.MAV_TYPE_GCS, stream_rate_hz=None, adopt_system_id=False,
                                  link_timeout_s=5.0)
            client = MissionClient(gcs, item_timeout_s=1.0, retries=5)
            deadline = time.monotonic() + 60.0
            while True:  # SITL refuses missions (NO_SPACE) until its storage is up, a few seconds after boot
                try:
                    await client.upload(items)
                    break
                except UploadFailed:
                    if time.monotonic() > deadline:
                        raise
                    await asyncio.sleep(2.0)
            back = await client.download(expected_count=len(items))
    rows = []
    for sent, got in zip(items[1:], back[1:], strict=True):
        want = ARDUPILOT.stored(sent)
        rows.append(f"{sent.command}: sent {[sent.param1, sent.param2, sent.param3, sent.param4]} frame {sent.frame}"
                    f" -> {[got.param1, got.param2, got.param3, got.param4]} frame {got.frame} z {got.z:.4f}")
        assert ARDUPILOT.difference(sent, got) == "", rows[-1]
        assert got.frame == want.frame, rows[-1]
        assert [got.param1, got.param2, got.param3, got.param4] == pytest.approx(
            [want.param1, want.param2, want.param3, want.param4], abs=1e-5), rows[-1]
    print("\n" + "\n".join(rows))
