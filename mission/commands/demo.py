"""``dropzone demo``: the whole job on the embedded default, in one command.

1. ``synth``: a synthetic culvert scene with ground truth (``OUT/scene``);
2. the simulated vehicle (:mod:`mission.sim`) on two loopback UDP ports, rendering camera frames
   at its pose into ``OUT/frames``;
3. the companion daemon (:class:`mission.daemon.SurveyDaemon`) on the sim's companion port, its
   camera ``dir:OUT/frames``;
4. a ground station on the sim's GCS port triggers a survey (``MAV_CMD_USER_1``, upload + start);
   the daemon captures frames and odometry over MAVLink, runs the pipeline in its worker process,
   uploads and verifies the mission and starts it; the sim flies it;
5. a summary with the report path.

Perception runs on the frames the daemon captured, with the configured CPU backends (classical
reconstruction and segmentation) by default.  ``--oracle all`` (or ``geometry``/``semantics``) is
the fast option: those stages read the captured frames' ground truth instead (the sim writes a
sidecar per rendered frame into ``OUT/frames_truth`` and :func:`mission.sim_truth.oracle_pipeline`
attaches it to the captured bundle by pixel digest).  Everything else (MAVLink, capture, scale,
zones, trajectory, upload, flight) is the real thing.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import shutil
import socket
import time
from pathlib import Path
from typing import Any

from perception.config import Config, load_config
from perception.errors import DropzoneError, LinkError

__all__ = ["register", "run", "survey_area_about_entrance"]

log = logging.getLogger("dropzone.demo")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="synthetic culvert scene + simulated vehicle + daemon over MAVLink, end to end")
    p.add_argument("--out", default="dropzone-out", help="output folder (default: dropzone-out)")
    p.add_argument("--seed", type=int, default=0, help="scene seed")
    p.add_argument("--frames", type=int, default=30, help="frames of the synthetic scene bundle")
    p.add_argument("--survey-s", type=float, default=12.0, help="survey seconds the ground station asks for")
    p.add_argument("--speedup", type=float, default=3.0, help="sim motion speed-up (clocks stay real)")
    p.add_argument("--oracle", choices=("all", "geometry", "semantics", "none"), default="none",
                   help="stages that read the scene's ground truth instead of running perception "
                        "(none = the CPU backends; all = the fast option)")
    p.add_argument("--no-fly", action="store_true", help="upload the mission but do not start it")
    p.add_argument("--config", help="YAML or TOML config file")
    p.add_argument("--timeout", type=float, default=170.0, help="give up after this many seconds")
    p.set_defaults(func=run)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _synth(out: Path, seed: int, frames: int) -> Path:
    from mission.sim.synth.generate import SynthParams, synthesize

    scene = out / "scene"
    if scene.exists():
        shutil.rmtree(scene)
    return Path(synthesize(SynthParams(scene="culvert", seed=seed, altitude=20.0, frames=frames, width=480,
                                       height=360), scene))


def survey_area_about_entrance(scene: Path, half_x_m: float = 10.0, half_y_m: float = 8.0) -> tuple[float, ...]:
    """The sim's survey rectangle (xmin, xmax, ymin, ymax; ENU m) about the scene's entrance.

    Small enough that the sim flies it and hovers before the ground station's survey time is up:
    the planner starts from the captured odometry's last state and refuses one above its speed limit.
    """
    doc = json.loads((scene / "groundtruth" / "scene.json").read_text())
    ex, ey = (float(v) for v in doc["entrance"]["xyz"][:2])
    return (ex - half_x_m, ex + half_x_m, ey - half_y_m, ey + half_y_m)


async def _fly(sim: Any, timeout_s: float, say: Any) -> dict[str, Any]:
    """Wait until the sim has reached the mission's last item (or the timeout); flight summary."""
    t0 = time.monotonic()
    last_seq = -1
    state = sim.state()
    while time.monotonic() - t0 < timeout_s:
        state = sim.state()
        if state.mission_seq != last_seq:
            last_seq = state.mission_seq
            say(f"  sim: mode {state.mode}, mission item {state.mission_seq}/{max(state.mission_count - 1, 0)}, "
                f"altitude {-state.pos_ned_m[2]:.1f} m")
        if state.mission_count > 1 and (state.mission_count - 1) in state.reached:
            break
        await asyncio.sleep(0.2)
    done = state.mission_count > 1 and (state.mission_count - 1) in state.reached
    return {"completed": done, "flight_s": round(time.monotonic() - t0, 1), "mode": state.mode,
            "reached": len(state.reached), "items": state.mission_count}


async def _live(args: argparse.Namespace, out: Path, scene: Path, cfg: Config, say: Any) -> dict[str, Any]:
    from mission.capture import open_source
    from mission.daemon import SurveyDaemon, default_pipeline
    from mission.ground import trigger_survey
    from mission.link import MavlinkLink
    from mission.mavlink_env import mavlink2 as mavlink
    from mission.sim.background import SimThread
    from mission.sim.camera import load_scene_view
    from mission.sim.config import SimConfig
    from mission.sim_truth import oracle_pipeline

    frames = out / "frames"
    truth = out / "frames_truth"  # beside the watched folder, never inside it
    for d in (frames, truth):
        if d.exists():
            shutil.rmtree(d)
    frames.mkdir(parents=True)
    pc, pg = _free_udp_port(), _free_udp_port()
    oracle = None if args.oracle == "none" else args.oracle
    sim_cfg = SimConfig(connect=f"udpin:127.0.0.1:{pc}", gcs=f"udpin:127.0.0.1:{pg}", scene=scene,
                        frames_dir=frames, truth_dir=truth if oracle else None, speedup=args.speedup,
                        start_airborne=True, survey_area_enu_m=survey_area_about_entrance(scene))
    view = load_scene_view(scene, 320)
    pipeline = oracle_pipeline(truth, scene, oracle) if oracle else default_pipeline
    info: dict[str, Any] = {"companion_port": pc, "gcs_port": pg}
    with SimThread(sim_cfg, view) as sim:
        say(f"sim: ArduCopter-like vehicle on udp 127.0.0.1:{pc} (companion) and :{pg} (ground station)")
        m = cfg.mission
        async with MavlinkLink(f"udpout:127.0.0.1:{pc}", component_id=m.component_id, heartbeat_hz=m.heartbeat_hz,
                               link_timeout_s=m.link_timeout_s, stream_rate_hz=m.odometry_rate_hz) as link, \
                open_source(f"dir:{frames}") as source:
            daemon = SurveyDaemon(link, source, cfg, pipeline=pipeline, camera_model=view.camera)
            async with asyncio.TaskGroup() as tg:
                task = tg.create_task(daemon.run(), name="daemon")
                try:
                    await link.wait_autopilot(10.0)
                    say("daemon: connected to the autopilot as component 191")
                    async with MavlinkLink(f"udpout:127.0.0.1:{pg}", system_id=255,
                                           component_id=mavlink.MAV_COMP_ID_MISSIONPLANNER,
                                           mav_type=mavlink.MAV_TYPE_GCS, stream_rate_hz=None,
                                           adopt_system_id=False) as gcs:
                        mode = 1 if args.no_fly else 2
                        res = await trigger_survey(gcs, args.survey_s, 0, mode, wait=True,
                                                   timeout_s=max(30.0, args.timeout - 30.0),
                                                   on_line=lambda s: say(f"  gcs: {s}"))
                    info["trigger"] = {"first": int(res.first), "final": None if res.final is None else int(res.final),
                                       "elapsed_s": round(res.elapsed_s, 2)}
                    status = daemon.machine.status
                    info["daemon"] = status.result if isinstance(status.result, dict) else {}
                    if res.final != mavlink.MAV_RESULT_ACCEPTED:
                        raise LinkError(f"survey ended with result {res.final}: "
                                        + (res.statustext[-1] if res.statustext else "no status text"))
                    if not args.no_fly:
                        say("sim: flying the uploaded mission ...")
                        info["flight"] = await _fly(sim, 60.0, say)
                finally:
                    task.cancel()
    return info


def _summary(report: dict[str, Any], info: dict[str, Any], out_dir: Path, wall_s: float, live: bool) -> str:
    zones = report.get("zones") or []
    sel = next((z for z in zones if z.get("rank") == report.get("selected_zone")), None)
    scale = report.get("scale") or {}
    traj = report.get("trajectory") or {}
    lines = ["", "dropzone demo: summary", "-" * 40]
    mode = "live over MAVLink (sim + daemon + ground station)" if live else "OFFLINE fallback (synth + run_survey)"
    lines.append(f"mode            : {mode}")
    cap = (info.get("daemon") or {}).get("capture") or {}
    if cap:
        lines.append(f"capture         : {cap.get('frames')} frames + {cap.get('odometry_samples')} odometry samples "
                     f"over MAVLink in {cap.get('duration_s')} s")
    backend = report.get("backend") or {}
    oracle_note = (" (ground truth of the captured frames, from the sim: --oracle)" if "oracle" in backend.values()
                   else "")
    lines.append(f"perception      : reconstruction {backend.get('reconstruction')}, "
                 f"segmentation {backend.get('segmentation')}{oracle_note}")
    if "s" in scale:
        lines.append(f"scale           : s = {scale['s']:.4f}" + (f", residual {scale['residual_m']:.3f} m"
                                                               if scale.get("residual_m") is not None else "")
                     + f" ({scale.get('source', 'odometry')})")
    if sel:
        lines.append(f"selected zone   : #{sel['rank']} at ENU ({sel['xyz'][0]:.2f}, {sel['xyz'][1]:.2f}) m, "
                     f"T {sel['T']:.2f}, J {sel['J']:.2f}" + (f", {sel['lat']:.7f}, {sel['lon']:.7f}"
                                                            if sel.get("lat") is not None else ""))
        lines.append(f"UGV path        : {sel['ugv_path_m']:.1f} m" if sel.get("ugv_path_m") is not None
                     else "UGV path        : –")
    else:
        lines.append(f"selected zone   : none ({report.get('note', report.get('stopped_after'))})")
    if traj:
        lines.append(f"trajectory      : {traj.get('duration_s', float('nan')):.1f} s "
                     f"({len(traj.get('waypoints', []))} waypoints, trunk {traj.get('trunk_s', float('nan')):.1f} s)")
    mission = report.get("mission") or {}
    up = (info.get("daemon") or {}).get("upload") or {}
    if mission:
        lines.append(f"mission         : {len(mission.get('items', []))} items"
                     + (f", uploaded and verified ({up.get('count', '?')} incl. home)" if up.get("ok") else ""))
    if "flight" in info:
        f = info["flight"]
        lines.append(f"flight (sim)    : {'completed' if f['completed'] else 'NOT completed'} in {f['flight_s']} s, "
                     f"{f['reached']} items reached, mode {f['mode']}")
    lat = (info.get("daemon") or {}).get("latency") or {}
    if lat:
        lines.append(f"latency         : last frame -> verified upload {lat['last_frame_to_verified_upload_s']:.1f} s "
                     f"(to the plan {lat['last_frame_to_plan_s']:.1f} s, upload {lat['upload_s']:.1f} s)")
    lv = report.get("live") or {}
    if lv:
        lines.append(f"live worker     : {lv.get('mode')}" + (
            f", {lv.get('frames')} frames / {lv.get('pairs')} pairs during the capture, {lv.get('behind')} behind at "
            "its end" if "frames" in lv else "") + (f" ({lv['reason']})" if lv.get("reason") else "")
            + (f" ({lv['error']})" if lv.get("error") else ""))
    lines.append("timings (s)     : " + ", ".join(f"{k} {v:.2f}" for k, v in (report.get("timings_s") or {}).items()))
    lines.append(f"demo wall time  : {wall_s:.1f} s")
    lines.append(f"report          : {(out_dir / 'report.html').resolve()}")
    lines.append(f"QGC plan        : {(out_dir / 'mission.plan').resolve()}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = load_config(args.config, mission={"survey_dir": str(out / "surveys")})

    def say(text: str) -> None:
        print(text, flush=True)

    say(f"dropzone demo: synthesising a culvert scene (seed {args.seed}, {args.frames} frames) ...")
    scene = _synth(out, args.seed, args.frames)
    info: dict[str, Any] = {}
    live = True
    try:
        import mission.sim.background  # noqa: F401 - the live path needs the simulated vehicle
    except ImportError as exc:
        live = False
        say(f"dropzone demo: simulated vehicle unavailable ({exc}); OFFLINE fallback: synth + run_survey only")
    if live:
        os.environ.setdefault("MAVLINK20", "1")
        info = asyncio.run(asyncio.wait_for(_live(args, out, scene, cfg, say), args.timeout))
        out_dir = Path(info["daemon"].get("out", "")) if info.get("daemon") else None
        if out_dir is None or not (out_dir / "report.json").exists():
            raise DropzoneError("the daemon reported no output folder")
    else:
        from mission.pipeline import run_survey

        out_dir = out / "survey-out"
        oracle = None if args.oracle == "none" else args.oracle
        run_survey(scene, out_dir, cfg, oracle=oracle)  # type: ignore[arg-type]
    # A stable name for the latest run's outputs.
    latest = out / "latest"
    if latest.is_symlink() or latest.exists():
        latest.unlink()
    latest.symlink_to(out_dir.resolve(), target_is_directory=True)
    report = json.loads((out_dir / "report.json").read_text())
    latency = ((info.get("daemon") or {}).get("latency") or {}).get("last_frame_to_verified_upload_s")
    (out / "demo.json").write_text(json.dumps({"info": info, "out": str(out_dir),
                                               "last_frame_to_verified_upload_s": latency}, indent=2, default=str))
    say(_summary(report, info, out_dir, time.perf_counter() - t0, live))
    return 0
