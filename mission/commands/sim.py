"""``dropzone sim``: the simulated vehicle (an ArduCopter-like autopilot over a synthetic scene)."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
from pathlib import Path

from perception.errors import InputError

log = logging.getLogger("dropzone.sim")


def _origin(text: str) -> tuple[float, float, float]:
    try:
        lat, lon, alt = (float(v) for v in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"origin must be LAT,LON,ALT, got {text!r}") from exc
    return lat, lon, alt


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="the simulated vehicle: MAVLink autopilot, mission flight, camera frames")
    p.add_argument("--scene", help="synth bundle folder, or a scene kind (culvert|vent|field[:seed]); "
                                   "default culvert when --frames-dir is given")
    p.add_argument("--connect", required=True, help="companion link as the sim sees it, e.g. udpin:127.0.0.1:14555")
    p.add_argument("--gcs", help="ground-station link, e.g. udpin:127.0.0.1:14550 (routed to/from the companion)")
    p.add_argument("--frames-dir", type=Path, help="where rendered frames appear (for the daemon's dir: camera)")
    p.add_argument("--speedup", type=float, default=1.0, help="motion runs X times faster (clocks stay wall-clock)")
    p.add_argument("--loss", type=float, default=0.0, help="packet loss probability on the companion link")
    p.add_argument("--dup", type=float, default=0.0, help="packet duplication probability on the companion link")
    p.add_argument("--seed", type=int, default=0, help="seed of noise and fault injection")
    p.add_argument("--origin", type=_origin, help="home/EKF origin LAT,LON,ALT (default: the scene's, else CMAC)")
    p.add_argument("--airborne", action="store_true", help="start armed in GUIDED, hovering at the survey altitude")
    p.add_argument("--deny-odometry", action="store_true", help="deny ODOMETRY stream requests, as ArduPilot does")
    p.add_argument("--request-int", action="store_true", help="ask for mission items with MISSION_REQUEST_INT")
    p.add_argument("--strict-readback", action="store_true",
                   help="serve mission read-backs only in sequence, as PX4 and MAVSDK do")
    p.add_argument("--ekf-delay", type=float, default=0.0, help="seconds before position is available (SITL: ~40)")
    p.add_argument("--pos-noise", type=float, default=0.0, help="telemetry position noise std (m)")
    p.add_argument("--att-noise", type=float, default=0.0, help="telemetry attitude noise std (deg)")
    p.add_argument("--camera-hz", type=float, default=2.0, help="frame rate of the rendered camera")
    p.add_argument("--camera-width", type=int, help="render at this width (aspect kept); default the scene camera")
    p.add_argument("--poses-out", type=Path, help="write the true T_wc of every frame here (poses.csv format)")
    p.add_argument("--no-survey-on-trigger", action="store_true",
                   help="do not fly the built-in survey when a survey trigger is routed to the companion")
    p.add_argument("--duration", type=float, help="exit after this many seconds (default: until SIGINT/SIGTERM)")
    p.set_defaults(func=run)


def build(args: argparse.Namespace):
    """The :class:`SimConfig` and scene view the parsed arguments describe."""
    from mission.sim.camera import load_scene_view
    from mission.sim.config import SimConfig

    scene = args.scene if args.scene is not None else ("culvert" if args.frames_dir is not None else None)
    view = load_scene_view(scene, args.camera_width) if scene is not None else None
    cfg = SimConfig(
        connect=args.connect, gcs=args.gcs, scene=Path(scene) if scene else None, frames_dir=args.frames_dir,
        origin=args.origin, speedup=args.speedup, loss=args.loss, dup=args.dup, seed=args.seed,
        start_airborne=args.airborne, deny_odometry=args.deny_odometry, mission_request_int=args.request_int,
        strict_readback=args.strict_readback,
        ekf_ready_after_s=args.ekf_delay, pos_noise_m=args.pos_noise, att_noise_deg=args.att_noise,
        camera_hz=args.camera_hz, poses_csv=args.poses_out, survey_on_trigger=not args.no_survey_on_trigger,
    )
    return cfg, view


async def _serve(cfg, view, duration_s: float | None) -> None:
    from mission.sim.vehicle import SimVehicle

    async with SimVehicle(cfg, view) as sim:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, sim.stop)
        if duration_s is not None:
            loop.call_later(duration_s, sim.stop)
        await sim.wait_stopped()
        s = sim.snapshot()
        log.info("sim stopped after %.1f s: mode %s, armed %s, NED %s, reached %s, %d frames", s.t_s, s.mode,
                 s.armed, s.pos_ned_m.round(2).tolist(), list(s.reached), s.frames_written)


def run(args: argparse.Namespace) -> int:
    if args.duration is not None and not args.duration > 0:
        raise InputError(f"--duration must be positive, got {args.duration}")
    cfg, view = build(args)
    asyncio.run(_serve(cfg, view, args.duration))
    return 0
