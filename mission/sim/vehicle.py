"""The simulated vehicle: an ArduCopter-like MAVLink autopilot over a synthetic scene.

``async with SimVehicle(cfg, view) as sim: await sim.wait_stopped()`` opens the companion link
(and optionally a ground-station link) and runs, in one :class:`asyncio.TaskGroup`, a receive
task per link, the physics loop, the telemetry scheduler, the mission-protocol timer and the
camera. Protocol behaviour follows ArduPilot (DESIGN.md "MAVLink interoperability notes"):
HEARTBEAT as MAV_AUTOPILOT_ARDUPILOTMEGA / MAV_TYPE_QUADROTOR with Copter custom modes, streams
only what SET_MESSAGE_INTERVAL asked for (per link), ODOMETRY optionally denied, MISSION_REQUEST
answers to MISSION_COUNT, seq 0 = home, ground-station traffic addressed to the companion routed
to it and the companion's replies routed back.

Frames: the vehicle state is local NED (MAVLink); the scene and the camera are world ENU with
the same origin (the EKF origin = home). Clocks: ``time_boot_ms`` and TIMESYNC run on the wall
clock; the motion runs ``speedup`` times faster (see :class:`SimConfig`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

os.environ["MAVLINK20"] = "1"

import numpy as np  # noqa: E402
from pymavlink import mavutil  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from mission.sim.camera import FrameWriter, SceneView  # noqa: E402
from mission.sim.config import CMAC_ORIGIN, SimConfig  # noqa: E402
from mission.sim.endpoint import Endpoint  # noqa: E402
from mission.sim.kinematics import Limits, PointMass, attitude_from_accel  # noqa: E402
from mission.sim.mission import (  # noqa: E402
    FRAME_GLOBAL,
    FRAME_GLOBAL_INT,
    FRAME_GLOBAL_REL,
    FRAME_GLOBAL_REL_INT,
    NAV_LAND,
    Event,
    Guidance,
    MissionRunner,
    SimItem,
)
from mission.sim.mission_server import MissionServer, Reply, home_item, item_from_message  # noqa: E402
from mission.sim.survey import lawnmower, path_length_m  # noqa: E402
from perception.geometry import enu_from_ned, enu_to_geodetic, geodetic_to_enu, make_pose, rotation_enu_from_ned  # noqa: E402

__all__ = ["SimVehicle", "SimState", "COPTER_MODES"]

log = logging.getLogger("dropzone.sim")
M = mavutil.mavlink

#: ArduCopter custom modes the sim flies.
COPTER_MODES = {"STABILIZE": 0, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "LAND": 9}
_MODE_NAMES = {v: k for k, v in COPTER_MODES.items()}
MAV_CMD_USER_1 = 31010
MAV_CMD_DO_WINCH = 42600
MAV_CMD_DO_SEND_BANNER = 42428
FORCE_DISARM_MAGIC = 21196
_SENSORS = 0x0020FC2F  # gyro, accel, mag, baro, gps, rc, motors, ahrs ... (present/enabled/healthy)


@dataclass(frozen=True)
class SimState:
    """A snapshot for tests and logs: NED metres and m/s (wall-clock derivative), mode name."""

    t_s: float
    mode: str
    armed: bool
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    mission_seq: int
    mission_count: int
    reached: tuple[int, ...]
    frames_written: int
    surveying: bool


class SimVehicle:
    """The autopilot emulator; see the module docstring. ``view`` None flies over flat ground, no camera."""

    def __init__(self, cfg: SimConfig, view: SceneView | None = None) -> None:
        self.cfg = cfg
        self.view = view
        origin = cfg.origin or (view.origin if view is not None and view.origin is not None else CMAC_ORIGIN)
        self.origin: tuple[float, float, float] = (float(origin[0]), float(origin[1]), float(origin[2]))
        self._rng = np.random.default_rng(cfg.seed + 7)
        self._t_boot = time.monotonic()
        self.sim_t_s = 0.0
        self.mode = COPTER_MODES["STABILIZE"]
        self.armed = False
        x0, y0 = 0.0, 0.0
        self.pm = PointMass.at([x0, y0, self._ground_ned(x0, y0)])
        self.R_ned_frd = attitude_from_accel(np.zeros(3), math.radians(cfg.heading_deg), False)
        self._euler = np.array([0.0, 0.0, math.radians(cfg.heading_deg)])
        self._rates = np.zeros(3)
        self.speed_h_m_s = cfg.max_speed_h_m_s
        self.hold_ned_m = self.pm.pos_ned_m.copy()
        self.guided_target: np.ndarray | None = None
        self.survey_path: deque[np.ndarray] = deque()
        self.surveying = False
        self._survey_speed: float | None = None
        self.runner: MissionRunner | None = None
        self.mission_seq = 0
        self.reached: list[int] = []
        self.statustexts: list[str] = []
        self.winch: list[tuple[float, float]] = []
        self._touchdown_s: float | None = None
        self._landing = False
        self.mission = MissionServer(self._home_item, self._on_new_mission, cfg.mission_request_int,
                                     cfg.mission_item_timeout_s, cfg.mission_upload_timeout_s,
                                     strict_readback=cfg.strict_readback)
        self.frames: FrameWriter | None = None
        if cfg.frames_dir is not None and view is not None:
            self.frames = FrameWriter(cfg.frames_dir, cfg.image_format, cfg.poses_csv, cfg.truth_dir, view.camera)
        self.companion: Endpoint | None = None
        self.gcs: Endpoint | None = None
        self._stack: contextlib.AsyncExitStack | None = None
        self._tg: asyncio.TaskGroup | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._upload_ep: Endpoint | None = None
        self._stop = asyncio.Event()
        if cfg.start_airborne:
            self.armed = True
            self.mode = COPTER_MODES["GUIDED"]
            self.pm.pos_ned_m[2] = -self.survey_altitude_m
            self.hold_ned_m = self.pm.pos_ned_m.copy()

    # ================================================================ lifecycle
    async def __aenter__(self) -> SimVehicle:
        cfg = self.cfg
        self._stack = contextlib.AsyncExitStack()
        await self._stack.__aenter__()
        try:
            self.companion = await self._stack.enter_async_context(
                Endpoint(cfg.connect, "companion", cfg.system_id, cfg.component_id, cfg.loss, cfg.dup, cfg.seed))
            if cfg.gcs:
                self.gcs = await self._stack.enter_async_context(
                    Endpoint(cfg.gcs, "gcs", cfg.system_id, cfg.component_id, 0.0, 0.0, cfg.seed + 1))
        except BaseException:
            await self._stack.aclose()
            raise
        now = time.monotonic()
        for ep in self.links:
            ep.intervals_s[0] = 1.0  # HEARTBEAT at 1 Hz, always
            for msg_id, hz in cfg.extra_streams.items():
                ep.intervals_s[int(msg_id)] = 1.0 / hz
            for k in ep.intervals_s:
                ep.next_due_s[k] = now
        self._tg = asyncio.TaskGroup()
        await self._tg.__aenter__()
        spawn = self._tg.create_task
        self._tasks = [spawn(self._rx(ep), name=f"sim-rx-{ep.name}") for ep in self.links]
        self._tasks += [
            spawn(self._physics(), name="sim-physics"),
            spawn(self._streams(), name="sim-streams"),
            spawn(self._housekeeping(), name="sim-housekeeping"),
        ]
        if self.frames is not None:
            self._tasks.append(spawn(self._camera(), name="sim-camera"))
        log.info("sim vehicle up: sysid %d, companion %s, gcs %s, origin %s", cfg.system_id, cfg.connect,
                 cfg.gcs, self.origin)
        return self

    async def __aexit__(self, *exc: object) -> None:
        for task in self._tasks:
            task.cancel()
        try:
            if self._tg is not None:
                await self._tg.__aexit__(None, None, None)
        finally:
            if self._stack is not None:
                await self._stack.aclose()

    def stop(self) -> None:
        """Ask :meth:`wait_stopped` to return (thread-safe through ``loop.call_soon_threadsafe``)."""
        self._stop.set()

    async def wait_stopped(self) -> None:
        await self._stop.wait()

    @property
    def links(self) -> list[Endpoint]:
        return [ep for ep in (self.companion, self.gcs) if ep is not None]

    # ================================================================ clocks and frames
    def boot_s(self) -> float:
        return time.monotonic() - self._t_boot

    def _boot_ms(self) -> int:
        return int(self.boot_s() * 1000) & 0xFFFFFFFF

    @property
    def ekf_ready(self) -> bool:
        return self.boot_s() >= self.cfg.ekf_ready_after_s

    def _ground_ned(self, north_m: float, east_m: float) -> float:
        return -self.view.ground_z_enu(east_m, north_m) if self.view is not None else 0.0

    @property
    def survey_altitude_m(self) -> float:
        """Survey height above the home level (m, positive up)."""
        if self.cfg.survey_altitude_m is not None:
            return float(self.cfg.survey_altitude_m)
        if self.view is not None:
            return float(self.view.altitude_m + self.view.scene.ground_z)
        return 20.0

    @property
    def landed(self) -> bool:
        p = self.pm.pos_ned_m
        return p[2] >= self._ground_ned(p[0], p[1]) - 0.05

    def snapshot(self) -> SimState:
        return SimState(self.boot_s(), _MODE_NAMES.get(self.mode, str(self.mode)), self.armed,
                        self.pm.pos_ned_m.copy(), self.pm.vel_ned_m_s * self.cfg.speedup, self.mission_seq,
                        len(self.mission.items), tuple(self.reached), self.frames.index if self.frames else 0,
                        self.surveying)

    def T_world_camera(self) -> np.ndarray:
        """Camera-to-world pose (4, 4), world ENU, now."""
        T_wb = make_pose(rotation_enu_from_ned(self.R_ned_frd), enu_from_ned(self.pm.pos_ned_m))
        return T_wb @ self.view.camera.T_body_camera  # type: ignore[union-attr]

    # ================================================================ sending
    def _send(self, ep: Endpoint, msg: Any) -> None:
        ep.send(msg)

    def _broadcast(self, build: Any) -> None:
        for ep in self.links:
            self._send(ep, build(ep.mav))

    def statustext(self, text: str, severity: int = 6) -> None:
        """STATUSTEXT on every link (INFO by default), as ArduPilot narrates."""
        self.statustexts.append(text)
        log.info("sim: %s", text)
        self._broadcast(lambda mav: mav.statustext_encode(severity, text.encode()[:50]))

    def _ack(self, ep: Endpoint, msg: Any, command: int, result: int, progress: int = 0) -> None:
        self._send(ep, ep.mav.command_ack_encode(command, result, progress, 0, msg.get_srcSystem(),
                                                 msg.get_srcComponent()))

    def _send_replies(self, ep: Endpoint, replies: list[Reply]) -> None:
        for kind, f in replies:
            mav = ep.mav
            if kind == "STATUSTEXT":
                self.statustext(f["text"], f["severity"])
                continue
            ts, tc = f.get("target", (0, 0))
            if kind == "MISSION_REQUEST":
                m = mav.mission_request_encode(ts, tc, f["seq"], f["mission_type"])
            elif kind == "MISSION_REQUEST_INT":
                m = mav.mission_request_int_encode(ts, tc, f["seq"], f["mission_type"])
            elif kind == "MISSION_ACK":
                m = mav.mission_ack_encode(ts, tc, f["type"], f["mission_type"])
            elif kind == "MISSION_COUNT":
                m = mav.mission_count_encode(ts, tc, f["count"], f["mission_type"])
            elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
                it: SimItem = f["item"]
                current = int(it.seq == self.mission_seq)
                if kind == "MISSION_ITEM_INT":
                    m = mav.mission_item_int_encode(ts, tc, it.seq, it.frame, it.command, current, it.autocontinue,
                                                    it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z, 0)
                else:
                    m = mav.mission_item_encode(ts, tc, it.seq, it.frame, it.command, current, it.autocontinue,
                                                it.param1, it.param2, it.param3, it.param4, it.x * 1e-7, it.y * 1e-7,
                                                it.z, 0)
            else:  # pragma: no cover - a programming error
                raise ValueError(f"unknown reply kind {kind}")
            self._send(ep, m)

    # ================================================================ receiving and routing
    async def _rx(self, ep: Endpoint) -> None:
        async for msg in ep.messages():
            try:
                self._route(ep, msg)
            except Exception:  # one malformed message must not stop the link
                log.exception("sim: error handling %s on %s", msg.get_type(), ep.name)

    def _route(self, ep: Endpoint, msg: Any) -> None:
        """Handle ``msg`` locally and/or forward it to the other link, as ArduPilot's router does."""
        sysid, compid = self.cfg.system_id, self.cfg.component_id
        tsys = getattr(msg, "target_system", None)
        tcomp = getattr(msg, "target_component", None)
        if msg.get_srcSystem() == sysid and msg.get_srcComponent() == compid:
            return  # our own packet echoed back
        local = tsys is None or tsys == 0 or (tsys == sysid and tcomp in (None, 0, compid))
        # Only what is addressed to the autopilot itself stays here: a broadcast (system 0, or
        # component 0 of our system) also reaches the companion's components, as ArduPilot routes it.
        forward = tsys is None or tsys == 0 or tsys != sysid or tcomp != compid
        other = self.gcs if ep is self.companion else self.companion
        if forward and other is not None:
            other.write_raw(msg.get_msgbuf())
            if (ep is self.gcs and msg.get_type() == "COMMAND_LONG" and msg.command == MAV_CMD_USER_1
                    and tcomp in (0, self.cfg.companion_component_id) and self.cfg.survey_on_trigger):
                self.start_survey(float(msg.param1) if msg.param1 > 0 else 30.0)
        if local:
            self._handle(ep, msg)

    def _handle(self, ep: Endpoint, msg: Any) -> None:
        t = msg.get_type()
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        now = time.monotonic()
        if t == "COMMAND_LONG":
            self._command(ep, msg, msg.command, [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5,
                                                 msg.param6, msg.param7])
        elif t == "COMMAND_INT":
            self._command(ep, msg, msg.command, [msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7,
                                                 msg.y * 1e-7, msg.z])
        elif t == "TIMESYNC":
            if msg.tc1 == 0:
                self._send(ep, ep.mav.timesync_encode(time.monotonic_ns() - int(self._t_boot * 1e9), msg.ts1))
        elif t == "MISSION_COUNT":
            self._upload_ep = ep
            self._send_replies(ep, self.mission.on_count(peer, msg.count, msg.mission_type, now))
        elif t in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            self._send_replies(ep, self.mission.on_item(peer, item_from_message(msg), msg.mission_type, now))
        elif t == "MISSION_REQUEST_LIST":
            self._send_replies(ep, self.mission.on_request_list(peer, msg.mission_type))
        elif t in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            self._send_replies(ep, self.mission.on_request(peer, msg.seq, msg.mission_type, t == "MISSION_REQUEST_INT"))
        elif t == "MISSION_CLEAR_ALL":
            self._send_replies(ep, self.mission.on_clear(peer, msg.mission_type))
        elif t == "MISSION_SET_CURRENT":
            self._set_current(int(msg.seq))
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            if self.mode == COPTER_MODES["GUIDED"] and msg.coordinate_frame == M.MAV_FRAME_LOCAL_NED \
                    and not (msg.type_mask & 0b111):
                self.survey_path.clear()
                self.surveying = False
                self.guided_target = np.array([msg.x, msg.y, msg.z], dtype=np.float64)

    # ================================================================ commands
    def _command(self, ep: Endpoint, msg: Any, cmd: int, p: list[float]) -> None:
        R = M
        result = R.MAV_RESULT_ACCEPTED
        if cmd == R.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(ep, int(p[0]), p[1])
        elif cmd == R.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(p[0])
            result = self._can_stream(msg_id)
            if result == R.MAV_RESULT_ACCEPTED:
                self._ack(ep, msg, cmd, result)
                self._emit(ep, msg_id)
                return
        elif cmd == R.MAV_CMD_GET_HOME_POSITION:
            self._ack(ep, msg, cmd, result)
            self._emit(ep, M.MAVLINK_MSG_ID_HOME_POSITION)
            return
        elif cmd == R.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(ep, msg, cmd, result)
            self._emit(ep, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            return
        elif cmd == MAV_CMD_DO_SEND_BANNER:
            self._ack(ep, msg, cmd, result)
            self.statustext("ArduCopter V4.7.0-dev (dropzone sim)")
            self.statustext("Frame: QUAD/PLUS")
            return
        elif cmd == R.MAV_CMD_DO_SET_MODE:
            custom = int(p[0]) & R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            result = self.set_mode(int(p[1])) if custom else R.MAV_RESULT_DENIED
        elif cmd == R.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self.arm() if p[0] >= 0.5 else self.disarm(force=int(p[1]) == FORCE_DISARM_MAGIC)
        elif cmd == R.MAV_CMD_NAV_TAKEOFF:
            result = self.takeoff(float(p[6]))
        elif cmd == R.MAV_CMD_MISSION_START:
            result = self.mission_start(int(p[0]))
        elif cmd == R.MAV_CMD_DO_CHANGE_SPEED:
            if p[1] > 0:
                self.speed_h_m_s = float(p[1])
            else:
                result = R.MAV_RESULT_DENIED
        elif cmd == R.MAV_CMD_NAV_LAND:
            result = self.set_mode(COPTER_MODES["LAND"])
        elif cmd == MAV_CMD_DO_WINCH:
            self._winch(float(p[2]), float(p[3]))
        else:
            result = R.MAV_RESULT_UNSUPPORTED
        self._ack(ep, msg, cmd, result)

    def _can_stream(self, msg_id: int) -> int:
        if msg_id == M.MAVLINK_MSG_ID_ODOMETRY and self.cfg.deny_odometry:
            return M.MAV_RESULT_DENIED
        return M.MAV_RESULT_ACCEPTED if msg_id in _BUILDERS else M.MAV_RESULT_UNSUPPORTED

    def _set_interval(self, ep: Endpoint, msg_id: int, interval_us: float) -> int:
        result = self._can_stream(msg_id)
        if result != M.MAV_RESULT_ACCEPTED:
            return result
        if interval_us < 0 or interval_us == 0:  # -1 disables; 0 = default, which is off on Copter's SRx
            ep.intervals_s.pop(msg_id, None)
            ep.next_due_s.pop(msg_id, None)
        else:
            ep.intervals_s[msg_id] = float(interval_us) * 1e-6
            ep.next_due_s[msg_id] = time.monotonic()
        return M.MAV_RESULT_ACCEPTED

    def set_mode(self, mode: int) -> int:
        if mode not in _MODE_NAMES:
            return M.MAV_RESULT_DENIED
        if mode in (COPTER_MODES["GUIDED"], COPTER_MODES["AUTO"], COPTER_MODES["LOITER"]) and not self.ekf_ready:
            self.statustext("Mode change failed: requires position", 3)
            return M.MAV_RESULT_FAILED
        if mode == COPTER_MODES["AUTO"] and len(self.mission.items) < 2:
            self.statustext("Mode change failed: no mission", 3)
            return M.MAV_RESULT_FAILED
        previous = self.mode
        self.mode = mode
        self.hold_ned_m = self.pm.pos_ned_m.copy()
        if mode != COPTER_MODES["GUIDED"]:
            self.survey_path.clear()
            self.surveying = False
            self.guided_target = None
        if mode == COPTER_MODES["AUTO"] and (previous != mode or self.runner is None):
            n = len(self.mission.items)
            self._start_runner(self.mission_seq if 1 <= self.mission_seq < n else 1)
        return M.MAV_RESULT_ACCEPTED

    def arm(self) -> int:
        if self.armed:
            return M.MAV_RESULT_ACCEPTED
        if not self.ekf_ready:
            self.statustext("PreArm: Need Position Estimate", 3)
            return M.MAV_RESULT_FAILED
        if self.mode == COPTER_MODES["LAND"]:
            return M.MAV_RESULT_FAILED
        self.armed = True
        self._touchdown_s = None
        self.hold_ned_m = self.pm.pos_ned_m.copy()
        self.statustext("Arming motors", 5)
        return M.MAV_RESULT_ACCEPTED

    def disarm(self, force: bool = False) -> int:
        if not self.armed:
            return M.MAV_RESULT_ACCEPTED
        if not self.landed and not force:
            return M.MAV_RESULT_FAILED
        self.armed = False
        self.statustext("Disarming motors", 5)
        self.surveying = False
        self.survey_path.clear()
        if self.cfg.disarm_resets_mission and self.mode == COPTER_MODES["AUTO"] and len(self.mission.items) >= 2:
            # ArduPilot resets the mission on disarm, re-running its leading DO items (a spurious reached 1)
            self._start_runner(1)
        return M.MAV_RESULT_ACCEPTED

    def takeoff(self, alt_rel_m: float) -> int:
        if self.mode != COPTER_MODES["GUIDED"] or not self.armed or not self.landed or not alt_rel_m > 0:
            return M.MAV_RESULT_FAILED
        p = self.pm.pos_ned_m
        self.guided_target = np.array([p[0], p[1], -float(alt_rel_m)])
        return M.MAV_RESULT_ACCEPTED

    def mission_start(self, first: int) -> int:
        if not self.armed or len(self.mission.items) < 2:
            return M.MAV_RESULT_FAILED
        if self.mode != COPTER_MODES["AUTO"]:
            result = self.set_mode(COPTER_MODES["AUTO"])
            if result != M.MAV_RESULT_ACCEPTED:
                return result
        # ArduCopter: start_or_resume only when the mission is not already running
        if self.runner is None or self.runner.done:
            self._start_runner(first if first >= 1 else 1)
        return M.MAV_RESULT_ACCEPTED

    def _winch(self, length_m: float, rate_m_s: float) -> None:
        self.winch.append((length_m, rate_m_s))
        rate = f" at {rate_m_s:.1f} m/s" if rate_m_s > 0 else ""
        self.statustext(f"Winch: lowering {length_m:.1f} m{rate}")

    # ================================================================ mission execution
    def _home_item(self) -> SimItem:
        return home_item(*self.origin)

    def _on_new_mission(self, items: list[SimItem]) -> None:
        log.info("sim: mission of %d items stored", len(items))
        self.mission_seq = 0
        if self.mode == COPTER_MODES["AUTO"] and len(items) >= 2:
            self._start_runner(1)
        elif len(items) < 2:
            self.runner = None
            if self.mode == COPTER_MODES["AUTO"]:
                self.mode = COPTER_MODES["LOITER"]
                self.hold_ned_m = self.pm.pos_ned_m.copy()

    def _item_to_ned(self, it: SimItem, pos_ned_m: np.ndarray) -> np.ndarray:
        if it.x == 0 and it.y == 0:
            north, east = float(pos_ned_m[0]), float(pos_ned_m[1])
        else:
            enu = geodetic_to_enu(it.x * 1e-7, it.y * 1e-7, self.origin[2], self.origin)
            east, north = float(enu[0]), float(enu[1])
        if it.command == NAV_LAND:
            down = self._ground_ned(north, east)
        elif it.frame in (FRAME_GLOBAL_REL, FRAME_GLOBAL_REL_INT):
            down = -it.z  # home is the EKF origin
        elif it.frame in (FRAME_GLOBAL, FRAME_GLOBAL_INT):
            down = -(it.z - self.origin[2])
        else:
            down = float(pos_ned_m[2])
        return np.array([north, east, down])

    def _start_runner(self, seq: int) -> None:
        self.runner = MissionRunner(self.mission.items, self._item_to_ned, self.cfg.wp_radius_m)
        self._apply_events(self.runner.start(self.sim_t_s, self.pm.pos_ned_m, seq))

    def _set_current(self, seq: int) -> None:
        if 0 <= seq < len(self.mission.items):
            if self.mode == COPTER_MODES["AUTO"]:
                self._start_runner(max(seq, 1))
            else:
                self.mission_seq = seq
                self._broadcast(lambda mav: self._mission_current(mav))

    def _apply_events(self, events: list[Event]) -> None:
        for e in events:
            if e.kind == "current":
                self.mission_seq = e.seq
                self._broadcast(lambda mav: self._mission_current(mav))
            elif e.kind == "reached":
                self.reached.append(e.seq)
                self._broadcast(lambda mav, s=e.seq: mav.mission_item_reached_encode(s))
            elif e.kind == "text":
                self.statustext(e.text)
            elif e.kind == "speed":
                self.speed_h_m_s = e.value
            elif e.kind == "winch":
                self._winch(e.value, e.value2)

    # ================================================================ the built-in survey
    def start_survey(self, duration_s: float = 30.0) -> bool:
        """Fly the lawnmower over the scene (GUIDED), sized to finish within ``duration_s`` wall seconds."""
        if self.surveying:
            return False
        if not self.ekf_ready:
            self.statustext("Survey: no position estimate yet", 4)
            return False
        cfg = self.cfg
        alt = self.survey_altitude_m
        if cfg.survey_area_enu_m is not None:
            area = cfg.survey_area_enu_m
        elif self.view is not None:
            area = self.view.area_enu_m
        else:
            area = (-15.0, 15.0, -15.0, 15.0)
        if self.view is not None:
            cam = self.view.camera
            footprint = alt * min(cam.width / cam.fx, cam.height / cam.fy)
        else:
            footprint = alt
        pos_enu = enu_from_ned(self.pm.pos_ned_m)
        pts_enu = lawnmower(area, alt, footprint * (1.0 - cfg.survey_sidelap), (pos_enu[0], pos_enu[1]))
        pts_ned = enu_from_ned(pts_enu)  # the map is its own inverse
        path = [np.array([*self.pm.pos_ned_m[:2], -alt])] if self.pm.pos_ned_m[2] > -alt + 1.0 else []
        path += list(pts_ned)
        if cfg.survey_speed_m_s is not None:
            speed = cfg.survey_speed_m_s
        else:
            length = path_length_m(np.asarray(path), self.pm.pos_ned_m)
            speed = float(np.clip(length / max(0.7 * duration_s * cfg.speedup, 1e-3), 1.0, cfg.max_speed_h_m_s))
        if not self.armed:
            self.mode = COPTER_MODES["GUIDED"]
            self.armed = True
            self.statustext("Arming motors", 5)
        elif self.mode != COPTER_MODES["GUIDED"]:
            self.mode = COPTER_MODES["GUIDED"]
        self.runner = None
        self.guided_target = None
        self.survey_path = deque(path)
        self._survey_speed = speed
        self.surveying = True
        self.statustext(f"Survey: {len(pts_enu) // 2} lines at {alt:.0f} m, {speed:.1f} m/s")
        return True

    # ================================================================ physics
    def _limits(self, speed_h: float | None = None, landing: bool = False) -> Limits:
        c = self.cfg
        return Limits(speed_h or self.speed_h_m_s, c.max_speed_up_m_s,
                      c.land_speed_m_s if landing else c.max_speed_down_m_s, c.max_accel_m_s2)

    def _guidance(self) -> Guidance:
        pos = self.pm.pos_ned_m
        if self.mode == COPTER_MODES["AUTO"] and self.runner is not None:
            guidance, events = self.runner.update(self.sim_t_s, pos, self.landed)
            self._apply_events(events)
            return guidance
        if self.mode == COPTER_MODES["LAND"]:
            return Guidance("land", np.array([self.hold_ned_m[0], self.hold_ned_m[1], pos[2]]))
        if self.mode == COPTER_MODES["GUIDED"]:
            while self.survey_path and np.linalg.norm(self.survey_path[0] - pos) <= self.cfg.wp_radius_m:
                self.hold_ned_m = self.survey_path.popleft()
                if not self.survey_path:
                    self.surveying = False
                    self.statustext("Survey: complete")
            if self.survey_path:
                return Guidance("survey", self.survey_path[0])
            if self.guided_target is not None:
                return Guidance("goto", self.guided_target)
        return Guidance("hold", self.hold_ned_m)

    def _step(self, dt_s: float) -> None:
        """Advance the vehicle ``dt_s`` simulated seconds."""
        self.sim_t_s += dt_s
        pm = self.pm
        p = pm.pos_ned_m
        ground = self._ground_ned(p[0], p[1])
        if not self.armed:
            pm.vel_ned_m_s[:] = 0.0
            pm.accel_ned_m_s2[:] = 0.0
            p[2] = ground
            return
        g = self._guidance()
        if g.mode == "land":
            target = np.array([g.target_ned_m[0], g.target_ned_m[1], ground + 1.0])
            pm.step_towards(target, dt_s, self._limits(landing=True))
        elif g.mode == "survey":
            pm.step_towards(g.target_ned_m, dt_s, self._limits(self._survey_speed))
        else:
            pm.step_towards(g.target_ned_m, dt_s, self._limits())
        v_down = float(pm.vel_ned_m_s[2])
        touching = pm.clamp_ground(self._ground_ned(pm.pos_ned_m[0], pm.pos_ned_m[1]))
        if g.mode == "land" and touching:
            if self._touchdown_s is None:
                self._touchdown_s = self.sim_t_s
                self.statustext(f"SIM Hit ground at {v_down * self.cfg.speedup:.6f} m/s")
            elif self.sim_t_s - self._touchdown_s >= self.cfg.land_disarm_delay_s:
                self.disarm(force=True)
        self.R_ned_frd = attitude_from_accel(pm.accel_ned_m_s2, math.radians(self.cfg.heading_deg),
                                             self.cfg.tilt_from_accel and not touching)

    async def _physics(self) -> None:
        period = 1.0 / self.cfg.physics_hz
        last = time.monotonic()
        while True:
            await asyncio.sleep(period)
            now = time.monotonic()
            dt_sim = min(now - last, 0.5) * self.cfg.speedup
            last = now
            n = max(1, int(math.ceil(dt_sim / 0.02)))
            for _ in range(n):
                self._step(dt_sim / n)
            euler = Rotation.from_matrix(self.R_ned_frd).as_euler("ZYX")[::-1]  # roll, pitch, yaw
            if dt_sim > 0:
                d = (euler - self._euler + np.pi) % (2 * np.pi) - np.pi
                self._rates = d / (dt_sim / self.cfg.speedup)
            self._euler = euler

    # ================================================================ telemetry
    async def _streams(self) -> None:
        while True:
            now = time.monotonic()
            soonest = now + 0.02
            for ep in self.links:
                if not ep.has_peer:
                    continue
                for msg_id, interval in list(ep.intervals_s.items()):
                    due = ep.next_due_s.get(msg_id, now)
                    if now >= due:
                        self._emit(ep, msg_id)
                        due = due + interval if now - due < interval else now + interval
                        ep.next_due_s[msg_id] = due
                    soonest = min(soonest, due)
            await asyncio.sleep(max(soonest - time.monotonic(), 0.0005))

    def _emit(self, ep: Endpoint, msg_id: int) -> None:
        build = _BUILDERS.get(msg_id)
        if build is None:
            return
        msg = build(self, ep.mav)
        if msg is not None:
            self._send(ep, msg)

    def _noisy(self, v: np.ndarray, std: float) -> np.ndarray:
        return v + self._rng.normal(0.0, std, 3) if std > 0 else v

    def _pos_vel(self) -> tuple[np.ndarray, np.ndarray]:
        pos = self._noisy(self.pm.pos_ned_m, self.cfg.pos_noise_m)
        vel = self._noisy(self.pm.vel_ned_m_s * self.cfg.speedup, self.cfg.vel_noise_m_s)
        return pos, vel

    def _att(self) -> np.ndarray:
        std = math.radians(self.cfg.att_noise_deg)
        return self._euler + (self._rng.normal(0.0, std, 3) if std > 0 else 0.0)

    def _heartbeat(self, mav: Any) -> Any:
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode in (COPTER_MODES["GUIDED"], COPTER_MODES["AUTO"]):
            base |= M.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.mode == COPTER_MODES["AUTO"]:
            base |= M.MAV_MODE_FLAG_AUTO_ENABLED
        if self.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        status = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
        return mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode, status, 3)

    def _sys_status(self, mav: Any) -> Any:
        health = _SENSORS if self.ekf_ready else _SENSORS & ~M.MAV_SYS_STATUS_PREARM_CHECK
        return mav.sys_status_encode(_SENSORS, _SENSORS, health, 100, 12600, 1000 if self.armed else 0, 100,
                                     0, 0, 0, 0, 0, 0)

    def _attitude(self, mav: Any) -> Any:
        r, p, y = self._att()
        return mav.attitude_encode(self._boot_ms(), r, p, y, *self._rates)

    def _local_position(self, mav: Any) -> Any:
        if not self.ekf_ready:
            return None
        pos, vel = self._pos_vel()
        return mav.local_position_ned_encode(self._boot_ms(), *pos, *vel)

    def _global_position(self, mav: Any) -> Any:
        pos, vel = self._pos_vel()
        hdg = int(round(math.degrees(self._euler[2]) % 360 * 100)) % 36000
        if not self.ekf_ready:  # ArduPilot reads lat/lon 0 before its GPS fix
            return mav.global_position_int_encode(self._boot_ms(), 0, 0, 0, 0, 0, 0, 0, hdg)
        lat, lon, alt = (float(v) for v in enu_to_geodetic(enu_from_ned(pos), self.origin))
        cm = np.clip(np.round(vel * 100), -32768, 32767).astype(int)
        return mav.global_position_int_encode(self._boot_ms(), int(round(lat * 1e7)), int(round(lon * 1e7)),
                                              int(round(alt * 1000)), int(round(-pos[2] * 1000)), *cm.tolist(), hdg)

    def _odometry(self, mav: Any) -> Any:
        if not self.ekf_ready:
            return None
        pos, vel = self._pos_vel()
        r, p, y = self._att()
        R = Rotation.from_euler("ZYX", [y, p, r])
        qx, qy, qz, qw = R.as_quat()
        v_body = R.inv().apply(vel)  # ODOMETRY velocity is in child_frame_id (body FRD), as PX4 sends it
        nan21 = [math.nan] + [0.0] * 20
        return mav.odometry_encode(int(self.boot_s() * 1e6), M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_FRD,
                                   *pos, [qw, qx, qy, qz], *v_body, *self._rates, nan21, nan21, 0,
                                   M.MAV_ESTIMATOR_TYPE_GPS_INS, 100)

    def _origin_msg(self, mav: Any) -> Any:
        if not self.ekf_ready:
            return None
        lat, lon, alt = self.origin
        return mav.gps_global_origin_encode(int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                                            int(self.boot_s() * 1e6))

    def _home(self, mav: Any) -> Any:
        if not self.ekf_ready:
            return None
        lat, lon, alt = self.origin
        return mav.home_position_encode(int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                                        0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(self.boot_s() * 1e6))

    def _mission_current(self, mav: Any) -> Any:
        n = len(self.mission.items)
        state = M.MISSION_STATE_NO_MISSION if n < 2 else (
            M.MISSION_STATE_COMPLETE if self.runner is not None and self.runner.done else
            M.MISSION_STATE_ACTIVE if self.mode == COPTER_MODES["AUTO"] else M.MISSION_STATE_NOT_STARTED)
        return mav.mission_current_encode(self.mission_seq, n, state, int(self.mode == COPTER_MODES["AUTO"]))

    def _vfr_hud(self, mav: Any) -> Any:
        _, vel = self._pos_vel()
        hdg = int(round(math.degrees(self._euler[2]))) % 360
        return mav.vfr_hud_encode(0.0, float(np.hypot(vel[0], vel[1])), hdg, 40 if self.armed else 0,
                                  float(self.origin[2] - self.pm.pos_ned_m[2]), float(-vel[2]))

    def _extended_state(self, mav: Any) -> Any:
        if not self.armed or self.landed:
            landed = M.MAV_LANDED_STATE_ON_GROUND
        elif self.mode == COPTER_MODES["LAND"]:
            landed = M.MAV_LANDED_STATE_LANDING
        else:
            landed = M.MAV_LANDED_STATE_IN_AIR
        return mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, landed)

    def _autopilot_version(self, mav: Any) -> Any:
        caps = (M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
        return mav.autopilot_version_encode(caps, 0x04070000, 0, 0, 0, list(b"dzsim\0\0\0"), [0] * 8, [0] * 8, 0, 0,
                                            self.cfg.system_id)

    async def _housekeeping(self) -> None:
        """Mission-protocol timeouts and autopilot-initiated TIMESYNC, at 10 Hz."""
        next_sync = time.monotonic() + 1.0
        while True:
            await asyncio.sleep(0.1)
            now = time.monotonic()
            if self.mission.upload is not None and self._upload_ep is not None:
                self._send_replies(self._upload_ep, self.mission.tick(now))
            if self.cfg.timesync_period_s > 0 and now >= next_sync:
                next_sync = now + self.cfg.timesync_period_s
                ts = time.monotonic_ns() - int(self._t_boot * 1e9)
                self._broadcast(lambda mav, ts=ts: mav.timesync_encode(0, ts))

    # ================================================================ camera
    async def _camera(self) -> None:
        assert self.frames is not None and self.view is not None  # guarded by __aenter__
        period = 1.0 / self.cfg.camera_hz
        next_t = time.monotonic()
        while True:
            next_t += period
            await asyncio.sleep(max(next_t - time.monotonic(), 0.0))
            if self.cfg.camera_only_airborne and (not self.armed or self.landed):
                continue
            t0 = time.monotonic()
            # The pose now, stamped now: the file appears once rendered, its mtime in the past
            # (as a camera's exposure time precedes its delivery), so a slow render on a loaded
            # machine delays a frame but never moves it.
            T_wc = self.T_world_camera()
            t_pose_wall = time.time()
            index = self.frames.index
            seed = self.cfg.seed * 100003 + index
            if self.frames.truth is not None:
                rgb, depth, labels = await asyncio.to_thread(self.view.render_truth, T_wc, seed)
                await asyncio.to_thread(self.frames.write, rgb, T_wc, t_pose_wall, depth, labels)
            else:
                rgb = await asyncio.to_thread(self.view.render, T_wc, seed)
                await asyncio.to_thread(self.frames.write, rgb, T_wc, t_pose_wall)
            took = time.monotonic() - t0
            if took > period:
                next_t = time.monotonic()


_BUILDERS: dict[int, Any] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: SimVehicle._heartbeat,
    M.MAVLINK_MSG_ID_SYS_STATUS: SimVehicle._sys_status,
    M.MAVLINK_MSG_ID_ATTITUDE: SimVehicle._attitude,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: SimVehicle._local_position,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: SimVehicle._global_position,
    M.MAVLINK_MSG_ID_ODOMETRY: SimVehicle._odometry,
    M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: SimVehicle._origin_msg,
    M.MAVLINK_MSG_ID_HOME_POSITION: SimVehicle._home,
    M.MAVLINK_MSG_ID_MISSION_CURRENT: SimVehicle._mission_current,
    M.MAVLINK_MSG_ID_VFR_HUD: SimVehicle._vfr_hud,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: SimVehicle._extended_state,
    M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: SimVehicle._autopilot_version,
}
