"""A minimal ArduPilot-like autopilot on pymavlink, for the SITL tests (not the simulator).

Companion link on ``udpin:127.0.0.1:companion_port`` and a ground-station link on
``udpin:127.0.0.1:gcs_port``; it routes as ArduPilot does (messages for component 191 from the
GCS to the companion, everything from the companion to the GCS).  It streams
LOCAL_POSITION_NED + ATTITUDE (+ GLOBAL_POSITION_INT, GPS_GLOBAL_ORIGIN, HOME_POSITION), denies
ODOMETRY stream requests, answers TIMESYNC, and serves the mission protocol with
MISSION_REQUEST (not _INT) and item 0 = home, storing items as ArduPilot does (the simulator's
:func:`stored_as_ardupilot`, checked against a real ArduCopter's round trip).  ``silent`` stops all output (link loss);
``odometry_off`` stops only LOCAL_POSITION_NED + ATTITUDE; :meth:`reboot` restarts the boot
clock (``time_boot_ms`` from 0, the position track from the origin).
"""

from __future__ import annotations

import math
import os
import threading
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from mission.sim.mission import SimItem  # noqa: E402
from mission.sim.mission_server import item_from_message, stored_as_ardupilot  # noqa: E402

__all__ = ["AutopilotPeer"]

ORIGIN = (47.397742, 8.545594, 488.0)


class AutopilotPeer:
    def __init__(self, companion_port: int, gcs_port: int | None = None, rate_hz: float = 20.0,
                 sysid: int = 1, speed_m_s: float = 2.0, altitude_m: float = 20.0) -> None:
        self.sysid = sysid
        self.comp = mavutil.mavlink_connection(f"udpin:127.0.0.1:{companion_port}", source_system=sysid,
                                               source_component=1)
        self.gcs = (mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=sysid,
                                               source_component=1) if gcs_port else None)
        self.rate_hz = rate_hz
        self.speed = speed_m_s
        self.alt = altitude_m
        self.t_boot = time.monotonic()
        self.silent = threading.Event()
        self.odometry_off = threading.Event()
        self.reboots = 0
        self.companion_heartbeats: list[float] = []
        self.intervals: dict[int, float] = {}
        self.denied: list[int] = []
        self.mission: list[SimItem] = []
        self.mission_uploads = 0
        self.mode_auto = False
        self.started = False
        self.commands: list[int] = []
        self._rx_items: dict[int, object] = {}
        self._rx_count = 0
        self._rx_next_request = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="autopilot-peer", daemon=True)

    # ---------------------------------------------------------------- helpers

    def boot_ms(self) -> int:
        return int((time.monotonic() - self.t_boot) * 1000)

    def pose_ned(self, t: float) -> tuple[tuple[float, float, float], tuple[float, float, float], float]:
        """Straight flight north-east at ``speed`` m/s, 20 m up; yaw 30 deg."""
        d = self.speed * t
        return (d * 0.8, d * 0.6, -self.alt), (self.speed * 0.8, self.speed * 0.6, 0.0), math.radians(30.0)

    def reboot(self) -> None:
        """Restart as after a power cycle: boot clock from 0, mission kept (it is in EEPROM)."""
        self.t_boot = time.monotonic()
        self._rx_count = 0
        self.reboots += 1

    def _send(self, fn: str, *args) -> None:
        if self.silent.is_set():
            return
        getattr(self.comp.mav, fn)(*args)

    # ---------------------------------------------------------------- loop

    def __enter__(self) -> AutopilotPeer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.comp.close()
        if self.gcs is not None:
            self.gcs.close()

    def _run(self) -> None:
        next_hb = next_stream = next_slow = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + 1.0
                if not self.silent.is_set():
                    for c in (self.comp, self.gcs):
                        if c is not None:
                            c.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_QUADROTOR,
                                                 mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 1, 3 if self.mode_auto
                                                 else 0, mavutil.mavlink.MAV_STATE_ACTIVE)
            if now >= next_stream:
                next_stream = now + 1.0 / self.rate_hz
                self._stream(now)
            if now >= next_slow:
                next_slow = now + 0.5
                lat, lon, alt = ORIGIN
                self._send("gps_global_origin_send", int(lat * 1e7), int(lon * 1e7), int(alt * 1000))
                self._send("home_position_send", int(lat * 1e7), int(lon * 1e7), int(alt * 1000), 0, 0, 0,
                           [1, 0, 0, 0], 0, 0, 0)
            if self._rx_count and now >= self._rx_next_request:  # re-request a missing item
                self._request_next(now)
            got = False
            for c in (self.comp, self.gcs):
                if c is None:
                    continue
                msg = c.recv_msg()
                while msg is not None:
                    got = True
                    self._handle(msg, from_gcs=c is self.gcs)
                    msg = c.recv_msg()
            if not got:
                time.sleep(0.002)

    def _stream(self, now: float) -> None:
        t = now - self.t_boot
        (x, y, z), (vx, vy, vz), yaw = self.pose_ned(t)
        ms = self.boot_ms()
        if not self.odometry_off.is_set():
            self._send("local_position_ned_send", ms, x, y, z, vx, vy, vz)
            self._send("attitude_send", ms, 0.0, 0.0, yaw, 0.0, 0.0, 0.0)
        lat, lon, alt = ORIGIN
        self._send("global_position_int_send", ms, int((lat + x / 111_111.0) * 1e7), int(lon * 1e7), int(alt * 1000),
                   int(-z * 1000), int(vx * 100), int(vy * 100), 0, 3000)

    def _handle(self, msg, from_gcs: bool) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            return
        if from_gcs:
            if getattr(msg, "target_component", None) == 191 or kind == "HEARTBEAT":
                if not self.silent.is_set():
                    self.comp.write(msg.get_msgbuf())
            return
        if msg.get_srcComponent() == 191:
            if kind == "HEARTBEAT":
                self.companion_heartbeats.append(time.monotonic())
            if self.gcs is not None and not self.silent.is_set():
                self.gcs.write(msg.get_msgbuf())
        if self.silent.is_set():
            return
        if getattr(msg, "target_system", self.sysid) not in (0, self.sysid):
            return
        src, sc = msg.get_srcSystem(), msg.get_srcComponent()
        if kind == "COMMAND_LONG" and msg.target_component in (0, 1):
            self.commands.append(msg.command)
            result = 0
            if msg.command == mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                if int(msg.param1) == mavutil.mavlink.MAVLINK_MSG_ID_ODOMETRY:
                    result = mavutil.mavlink.MAV_RESULT_DENIED
                    self.denied.append(int(msg.param1))
                else:
                    self.intervals[int(msg.param1)] = msg.param2
            elif msg.command == mavutil.mavlink.MAV_CMD_DO_SET_MODE:
                self.mode_auto = int(msg.param2) == 3
            elif msg.command == mavutil.mavlink.MAV_CMD_MISSION_START:
                self.started = True
            self.comp.mav.command_ack_send(msg.command, result, 0, 0, src, sc)
        elif kind == "TIMESYNC" and msg.tc1 == 0:
            self.comp.mav.timesync_send(int((time.monotonic() - self.t_boot) * 1e9), msg.ts1)
        elif kind == "MISSION_COUNT":
            self._rx_items = {}
            self._rx_count = msg.count
            self._rx_src = (src, sc)
            self._request_next(time.monotonic())
        elif kind == "MISSION_ITEM_INT" and self._rx_count:
            if msg.seq == len(self._rx_items):
                self._rx_items[msg.seq] = msg
                if len(self._rx_items) == self._rx_count:
                    lat, lon, alt = ORIGIN  # ArduPilot: item 0 is home, overwritten with its own
                    home = SimItem(0, 0, 16, x=int(lat * 1e7), y=int(lon * 1e7), z=alt)
                    self.mission = [home] + [stored_as_ardupilot(item_from_message(self._rx_items[k]))
                                             for k in range(1, self._rx_count)]
                    self.mission_uploads += 1
                    self._rx_count = 0
                    self.comp.mav.mission_ack_send(src, sc, 0, 0)
                else:
                    self._request_next(time.monotonic())
        elif kind == "MISSION_REQUEST_LIST":
            self.comp.mav.mission_count_send(src, sc, len(self.mission), 0)
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            if 0 <= msg.seq < len(self.mission):
                it = self.mission[msg.seq]
                self.comp.mav.mission_item_int_send(src, sc, it.seq, it.frame, it.command, 0, it.autocontinue,
                                                    it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z, 0)
        elif kind == "MISSION_CLEAR_ALL":
            self.mission = []
            self.comp.mav.mission_ack_send(src, sc, 0, 0)

    def _request_next(self, now: float) -> None:
        self._rx_next_request = now + 0.25
        src, sc = self._rx_src
        self._send("mission_request_send", src, sc, len(self._rx_items), 0)
