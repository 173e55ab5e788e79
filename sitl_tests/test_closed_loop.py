"""Perception in the loop, end to end, on the simulated vehicle over loopback UDP.

sim + daemon → ``trigger_survey`` from a ground station on the sim's GCS port (routed to the
companion, as ArduPilot routes) → capture of the frames the sim renders while it flies the survey
→ perception from the captured frames' own ground truth (``oracle="all"`` on the bundle the daemon
wrote, truth matched by pixels) → zones → DDTO trajectory → mission upload, verified → AUTO: the
sim flies it → the vehicle ends hovering over the selected zone, which is safe in the scene's
ground truth and has a UGV path to the entrance.  On a culvert and a vent scene, the culvert again
with the read-back served strictly in sequence (as PX4 and MAVSDK serve it), and with 20 % packet
loss on the companion link.  240x180 frames, ~16 per survey.  The sim stores the mission as
ArduCopter does (folded frames, centimetre altitudes, rewritten parameters).  One more loop runs
the real CPU perception backends (classical reconstruction and segmentation) on the captured
frames instead of the oracle, over a longer capture.
"""

from __future__ import annotations

import pytest

from sitl_tests.closed_loop import check_outcome, fly_closed_loop

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(120)]

HOVER_HEIGHT_M = 5.0  # PlannerConfig.hover_height_m default


def _report(name, res, metrics):
    t = res.times
    cap = res.summary.get("capture", {})
    print(f"\n{name}: {cap.get('frames')} frames, zone error {metrics['horizontal_error_m']} m, "
          f"height {metrics['height_above_zone_m']} m, frame stamps ≤ {metrics['frame_stamp_err_max_m']} m, entrance {metrics['zone_entrance_dist_m']:.1f} m; wall "
          f"{t['total']:.1f} s (scene {t['scene']:.1f}, connect {t['connect']:.1f}, trigger→upload "
          f"{t['trigger_to_upload']:.1f}, flight {t['flight']:.1f})"
          + (f"; link {res.sim_stats}" if res.sim_stats.get("dropped_tx") or res.sim_stats.get("dropped_rx") else "")
          + ("; final ACK lost" if res.final_ack_lost else "")
          + ("; ACCEPTED ACK lost (trigger_survey took IN_PROGRESS as its result)" if res.accepted_ack_lost else ""))


@pytest.mark.parametrize("kind,strict_readback", [("culvert", False), ("vent", False), ("culvert", True)])
async def test_closed_loop_lands_the_ugv_next_to_the_entrance(tmp_path, kind, strict_readback):
    res = await fly_closed_loop(tmp_path, kind, strict_readback=strict_readback)
    assert res.trigger is not None and res.trigger.ok, res.trigger
    assert res.trigger.progress, "no IN_PROGRESS ACKs reached the ground station"
    metrics = check_outcome(res, res.scene, hover_height_m=HOVER_HEIGHT_M)
    _report(kind, res, metrics)  # prints the stage times (a figure, not a check: CI machines are shared)


async def test_closed_loop_with_20_percent_packet_loss(tmp_path):
    res = await fly_closed_loop(tmp_path, "culvert", loss=0.2, seed=3)
    stats = res.sim_stats
    assert stats["dropped_tx"] > 0 and stats["dropped_rx"] > 0, stats  # the loss really was injected
    assert 0.1 < stats["dropped_tx"] / (stats["sent"] + stats["dropped_tx"]) < 0.3, stats
    if not (res.final_ack_lost or res.accepted_ack_lost):  # ACKs sent once may be lost on this link
        assert res.trigger is not None and res.trigger.ok, res.trigger
    assert res.summary.get("started") is True, res.summary
    assert res.summary.get("upload", {}).get("ok"), res.summary
    metrics = check_outcome(res, res.scene, hover_height_m=HOVER_HEIGHT_M)
    _report("culvert, 20% loss", res, metrics)


@pytest.mark.slow
@pytest.mark.timeout(420)
async def test_closed_loop_with_cpu_perception_selects_a_safe_reachable_zone(tmp_path):
    res = await fly_closed_loop(tmp_path, "culvert", oracle=None, survey_s=14.0, pipeline_timeout_s=300.0,
                                flight_timeout_s=60.0)
    assert res.trigger is not None and res.trigger.ok, (res.trigger, res.summary)
    # frame stamps: the capture is the oracle loops' subject (1.5 m there); this loop checks perception
    metrics = check_outcome(res, res.scene, hover_height_m=HOVER_HEIGHT_M, max_stamp_err_m=2.5,
                            backend={"reconstruction": "classical", "segmentation": "classical"})
    _report("culvert, CPU perception", res, metrics)
