"""The MAVLink link to the autopilot: one ``async with`` object owning the connection.

* pymavlink connection for ``udpin:``/``udpout:``/``tcp:``/serial URIs, MAVLink 2.
* A reader thread parses bytes and hands each message to the event loop
  (``call_soon_threadsafe``); the loop never blocks on the socket.
* Background tasks in one :class:`asyncio.TaskGroup`: our HEARTBEAT (``MAV_TYPE_ONBOARD_CONTROLLER``,
  component 191) at ``heartbeat_hz``; a watchdog that declares the link lost after
  ``link_timeout_s`` of autopilot silence (re-requesting streams and re-syncing time once it is
  back, reopening the port when the connection itself broke); TIMESYNC rounds.
* Autopilot discovery by HEARTBEAT (ArduPilot, PX4, generic: any ``autopilot`` other than
  ``MAV_AUTOPILOT_INVALID``); we adopt its system id.
* Message streams are async iterators (:meth:`MavlinkLink.messages`) or explicit subscriptions
  (:meth:`MavlinkLink.subscribe`) whose queues are removed in ``finally``.
* Times: :attr:`MavlinkLink.clock` maps autopilot ``time_boot_ms``/``time_usec`` onto
  ``time.monotonic()``.  The autopilot's boot clock running backwards (a reboot) resets the map
  and emits a ``"reboot"`` :class:`LinkEvent`, so consumers can drop state tied to the old boot.
* Hostile or corrupt input never stops the link: parser errors and exceptions while handling a
  message are counted (:attr:`MavlinkLink.bad_frames`, :attr:`MavlinkLink.handler_errors`) and
  the message is dropped; implausible origin/home positions are ignored.
* Optional MAVLink 2 signing (``signing_key``, see :mod:`mission.signing`): everything we send
  is signed; received messages carry their verdict for the daemon to enforce on commands.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterable
from dataclasses import dataclass
from typing import Any

from mission.mavlink_env import mavlink2 as mavlink
from mission.mavlink_env import mavutil
from mission.signing import configure_signing
from mission.statustext import ascii_narration, split_chunks
from mission.timesync import ClockMap
from perception.errors import LinkError

__all__ = [
    "AutopilotInfo",
    "LinkEvent",
    "MavlinkLink",
    "Subscription",
    "DEFAULT_STREAMS",
    "MAV_RESULT",
]

log = logging.getLogger("dropzone.link")

#: Streams requested from the autopilot (message name → interval multiplier of the odometry rate).
DEFAULT_STREAMS: dict[str, float] = {
    "ODOMETRY": 1.0,
    "LOCAL_POSITION_NED": 1.0,
    "ATTITUDE": 1.0,
    "GLOBAL_POSITION_INT": 0.25,
    "GPS_GLOBAL_ORIGIN": 0.05,
    "HOME_POSITION": 0.05,
}

MAV_RESULT = {v.name: k for k, v in mavlink.enums["MAV_RESULT"].items()}
_AUTOPILOT_NAMES = {
    mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot",
    mavlink.MAV_AUTOPILOT_PX4: "px4",
}
_NOT_AUTOPILOT_TYPES = {mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_TYPE_GIMBAL,
                        mavlink.MAV_TYPE_CAMERA, mavlink.MAV_TYPE_ADSB, mavlink.MAV_TYPE_ANTENNA_TRACKER}


@dataclass(frozen=True)
class AutopilotInfo:
    """The autopilot found by heartbeat: ids, flavour ("ardupilot" | "px4" | "generic"), MAV_TYPE."""

    system_id: int
    component_id: int
    flavour: str
    mav_type: int
    autopilot: int


@dataclass(frozen=True)
class LinkEvent:
    """``kind``: "found", "lost", "regained", "reopened", "reboot"; ``t`` companion monotonic seconds."""

    kind: str
    t: float
    detail: str = ""


class Subscription:
    """A bounded queue of messages matching a filter; iterate it or ``await get(timeout)``.

    Oldest messages are dropped when a slow consumer lets it fill (counted in ``dropped``).
    """

    def __init__(self, link: MavlinkLink, types: frozenset[str] | None, predicate: Callable[[Any], bool] | None,
                 maxsize: int) -> None:
        self._link = link
        self.types = types
        self.predicate = predicate
        self.queue: asyncio.Queue = asyncio.Queue(maxsize)
        self.dropped = 0

    def _offer(self, msg: Any) -> None:
        if self.types is not None and msg.get_type() not in self.types:
            return
        if self.predicate is not None and not self.predicate(msg):
            return
        if self.queue.full():
            self.queue.get_nowait()
            self.dropped += 1
        self.queue.put_nowait(msg)

    async def get(self, timeout_s: float | None = None) -> Any | None:
        """Next message, or None after ``timeout_s`` seconds."""
        try:
            return await asyncio.wait_for(self.queue.get(), timeout_s)
        except TimeoutError:
            return None

    def close(self) -> None:
        self._link._subs.discard(self)

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __aiter__(self) -> Subscription:
        return self

    async def __anext__(self) -> Any:
        return await self.queue.get()


class MavlinkLink:
    """``async with MavlinkLink(uri) as link``: the autopilot connection and its background tasks."""

    def __init__(
        self,
        uri: str,
        *,
        system_id: int | None = None,
        component_id: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER,
        mav_type: int = mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
        heartbeat_hz: float = 1.0,
        link_timeout_s: float = 3.0,
        stream_rate_hz: float | None = 20.0,
        streams: dict[str, float] | None = None,
        timesync_period_s: float = 2.0,
        baud: int = 57600,
        autopilot_system_id: int | None = None,
        adopt_system_id: bool = True,
        signing_key: bytes | None = None,
        signing_link_id: int = 0,
        reboot_jump_s: float = 1.0,
    ) -> None:
        if not uri:
            raise LinkError("empty MAVLink connection URI")
        self.uri = uri
        self.component_id = component_id
        self.mav_type = mav_type
        self._statustext_id = int(time.monotonic() * 1000) % 0xFFFF  # a restarted sender uses fresh ids
        self._system_id = system_id or 1
        self._adopt = adopt_system_id and system_id is None
        self.heartbeat_period_s = 1.0 / heartbeat_hz
        self.link_timeout_s = link_timeout_s
        self.stream_rate_hz = stream_rate_hz
        self.streams = dict(DEFAULT_STREAMS if streams is None else streams)
        self.timesync_period_s = timesync_period_s
        self.baud = baud
        self.want_autopilot_sysid = autopilot_system_id
        self.clock = ClockMap(reboot_jump_s=reboot_jump_s)
        self.signing_key = signing_key
        self.signing_link_id = signing_link_id
        self._signing_timestamp = 0
        self.bad_frames = 0  # BAD_DATA from the parser (bad CRC, truncated, garbage)
        self.handler_errors = 0  # exceptions raised while parsing or handling a message
        self.autopilot: AutopilotInfo | None = None
        self.stream_results: dict[str, int] = {}
        self.origin: tuple[float, float, float] | None = None  # GPS_GLOBAL_ORIGIN (lat, lon, alt AMSL m)
        self.home: tuple[float, float, float] | None = None  # HOME_POSITION
        self.events: list[LinkEvent] = []
        self.connected = False
        self.heartbeats_sent = 0
        self.received = 0
        self._conn: Any = None
        self._send_lock = threading.Lock()
        self._subs: set[Subscription] = set()
        self._listeners: list[Callable[[Any], None]] = []
        self._event_listeners: list[Callable[[LinkEvent], None]] = []
        self._last_ap_heartbeat = -math.inf
        self._found = asyncio.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._reader: threading.Thread | None = None
        self._stop = threading.Event()
        self._broken: str | None = None
        self._tg: asyncio.TaskGroup | None = None
        self._tasks: set[asyncio.Task] = set()
        self._timesync_pending: dict[int, float] = {}
        self._last_ap_s = -math.inf  # latest autopilot boot time seen (s)
        self._after_silence = False
        self._confirmation = 0

    # ------------------------------------------------------------------ lifecycle

    @property
    def system_id(self) -> int:
        return self._system_id

    def _open(self) -> None:
        kw: dict[str, Any] = dict(source_system=self._system_id, source_component=self.component_id,
                                  autoreconnect=True)
        if not self.uri.startswith(("udp", "tcp")):
            kw["baud"] = self.baud
        try:
            self._conn = mavutil.mavlink_connection(self.uri, **kw)
        except (OSError, ValueError) as exc:
            raise LinkError(f"cannot open MAVLink connection {self.uri!r}: {exc}") from exc
        self._conn.mav.robust_parsing = True
        if self.signing_key is not None:
            # Never reuse a signing timestamp after a reopen (replay protection at the peer).
            configure_signing(self._conn.mav, self.signing_key, self.signing_link_id)
            self._conn.mav.signing.timestamp = max(self._conn.mav.signing.timestamp, self._signing_timestamp + 1)
        self._broken = None

    async def __aenter__(self) -> MavlinkLink:
        self._loop = asyncio.get_running_loop()
        await self._loop.run_in_executor(None, self._open)
        self._start_reader()
        self._tg = asyncio.TaskGroup()
        await self._tg.__aenter__()
        self._spawn(self._heartbeat_loop(), "link-heartbeat")
        self._spawn(self._watchdog_loop(), "link-watchdog")
        self._spawn(self._timesync_loop(), "link-timesync")
        return self

    async def __aexit__(self, exc_type, exc, tb) -> None:
        for task in list(self._tasks):
            task.cancel()
        try:
            if self._tg is not None:
                await self._tg.__aexit__(None, None, None)
        finally:
            self._stop_reader()
            if self._conn is not None:
                self._close_conn()

    def _close_conn(self) -> None:
        self._signing_timestamp = max(self._signing_timestamp, self._conn.mav.signing.timestamp)
        with contextlib.suppress(OSError):
            self._conn.close()

    def _start_reader(self) -> None:
        self._stop.clear()
        self._reader = threading.Thread(target=self._read_loop, name=f"mavlink-reader {self.uri}", daemon=True)
        self._reader.start()

    def _stop_reader(self) -> None:
        self._stop.set()
        if self._reader is not None:
            self._reader.join(timeout=2.0)
            self._reader = None

    def _read_loop(self) -> None:
        conn, loop = self._conn, self._loop
        assert loop is not None
        while not self._stop.is_set():
            try:
                msg = conn.recv_match(blocking=True, timeout=0.05)
            except (OSError, ValueError) as exc:  # serial unplugged, socket closed
                self._broken = f"{type(exc).__name__}: {exc}"
                return
            except Exception as exc:  # noqa: BLE001 - a parser bug on hostile bytes must not kill the link
                self.handler_errors += 1
                log.debug("parser raised %s: %s", type(exc).__name__, exc)
                time.sleep(0.001)
                continue
            if msg is None:
                continue
            if msg.get_type() == "BAD_DATA":
                self.bad_frames += 1
                continue
            try:
                loop.call_soon_threadsafe(self._dispatch, msg, time.monotonic())
            except RuntimeError:  # loop closed
                return

    # ------------------------------------------------------------------ sending

    def send(self, msg: Any) -> None:
        """Send a pymavlink message object (built with ``link.mav.*_encode``)."""
        with self._send_lock:
            try:
                self._conn.mav.send(msg)
            except OSError as exc:
                log.debug("send %s failed: %s", msg.get_type(), exc)

    def enable_signing(self, key: bytes) -> None:
        """Sign what we send with ``key`` from now on (and after any reopen); see :mod:`mission.signing`."""
        self.signing_key = bytes(key)
        if self._conn is not None:
            configure_signing(self._conn.mav, self.signing_key, self.signing_link_id)

    @property
    def mav(self) -> Any:
        """The pymavlink MAVLink object (for ``*_encode``; send through :meth:`send`)."""
        return self._conn.mav

    @property
    def target(self) -> tuple[int, int]:
        """(system, component) of the autopilot; LinkError before discovery."""
        if self.autopilot is None:
            raise LinkError(f"no autopilot heartbeat seen on {self.uri}")
        return self.autopilot.system_id, self.autopilot.component_id

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        """Narrate to the ground station: ASCII STATUSTEXT in 50-byte chunks joined by ``id``."""
        chunks = split_chunks(ascii_narration(text))
        self._statustext_id = (self._statustext_id % 0xFFFF) + 1
        msg_id = self._statustext_id
        for k, chunk in enumerate(chunks):
            self.send(self.mav.statustext_encode(severity, chunk, msg_id if len(chunks) > 1 else 0, k))

    async def command_long(self, command: int, params: Iterable[float] = (), *, target: tuple[int, int] | None = None,
                           timeout_s: float = 1.0, retries: int = 3) -> int:
        """Send COMMAND_LONG and return its final MAV_RESULT (IN_PROGRESS ACKs are waited through)."""
        p = [float(x) for x in params] + [0.0] * 7
        tsys, tcomp = target or self.target
        with self.subscribe({"COMMAND_ACK"}, lambda m: m.command == command and m.get_srcSystem() == tsys) as sub:
            for attempt in range(retries + 1):
                self.send(self.mav.command_long_encode(tsys, tcomp, command, attempt, *p[:7]))
                deadline = time.monotonic() + timeout_s
                while (left := deadline - time.monotonic()) > 0:
                    ack = await sub.get(left)
                    if ack is None:
                        break
                    if ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
                        deadline = time.monotonic() + timeout_s
                        continue
                    return int(ack.result)
        raise LinkError(f"command {command} to {tsys}/{tcomp}: no COMMAND_ACK after {retries + 1} tries")

    # ------------------------------------------------------------------ receiving

    def subscribe(self, types: Iterable[str] | None = None, predicate: Callable[[Any], bool] | None = None,
                  maxsize: int = 256) -> Subscription:
        """A :class:`Subscription` (use as a context manager so it is removed)."""
        sub = Subscription(self, None if types is None else frozenset(types), predicate, maxsize)
        self._subs.add(sub)
        return sub

    async def messages(self, *types: str, predicate: Callable[[Any], bool] | None = None,
                       maxsize: int = 256) -> AsyncIterator[Any]:
        """Async iterator over incoming messages of ``types`` (all when empty)."""
        sub = self.subscribe(types or None, predicate, maxsize)
        try:
            while True:
                yield await sub.queue.get()
        finally:
            sub.close()

    def add_listener(self, fn: Callable[[Any], None]) -> Callable[[], None]:
        """Synchronous per-message hook run on the loop (for the odometry assembler)."""
        self._listeners.append(fn)
        return lambda: self._listeners.remove(fn) if fn in self._listeners else None

    def add_event_listener(self, fn: Callable[[LinkEvent], None]) -> Callable[[], None]:
        self._event_listeners.append(fn)
        return lambda: self._event_listeners.remove(fn) if fn in self._event_listeners else None

    def _event(self, kind: str, detail: str = "") -> None:
        ev = LinkEvent(kind, time.monotonic(), detail)
        self.events.append(ev)
        del self.events[:-100]
        log.info("link %s %s", kind, detail)
        for fn in list(self._event_listeners):
            fn(ev)

    def boot_to_companion(self, boot_s: float) -> float:
        """Companion monotonic time (s) of autopilot boot time ``boot_s``."""
        return self.clock.to_companion(boot_s, time.monotonic())

    def from_autopilot(self, msg: Any) -> bool:
        """True when ``msg`` comes from the discovered autopilot (system and component)."""
        ap = self.autopilot
        return ap is not None and msg.get_srcSystem() == ap.system_id and msg.get_srcComponent() == ap.component_id

    def _dispatch(self, msg: Any, t_rx: float) -> None:
        """Handle one received message on the loop; never raises (hostile input is counted)."""
        try:
            self._handle(msg, t_rx)
        except Exception:  # noqa: BLE001 - a malformed message must not take the link down
            self.handler_errors += 1
            log.debug("dropping %s that could not be handled", getattr(msg, "get_type", lambda: "?")(),
                      exc_info=True)

    def _handle(self, msg: Any, t_rx: float) -> None:
        self.received += 1
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self._on_heartbeat(msg, t_rx)
        if self.from_autopilot(msg):
            resets = self.clock.resets
            if kind == "TIMESYNC":
                self._on_timesync(msg, t_rx)
            elif kind in ("GPS_GLOBAL_ORIGIN", "HOME_POSITION"):
                pos = _wgs84(msg.latitude, msg.longitude, msg.altitude)
                if pos is None:
                    log.debug("ignoring implausible %s %s", kind, msg)
                elif kind == "GPS_GLOBAL_ORIGIN":
                    self.origin = pos
                else:
                    self.home = pos
            stamp = getattr(msg, "time_boot_ms", None)
            if stamp is not None and kind != "TIMESYNC":
                ap_s = stamp / 1000.0
                if self._after_silence and ap_s < self._last_ap_s - 0.05:
                    self.clock.reset()  # back after silence with an earlier boot time: it rebooted
                self._after_silence = False
                self._last_ap_s = ap_s if self.clock.resets != resets else max(ap_s, self._last_ap_s)
                self.clock.observe(ap_s, t_rx)
            if self.clock.resets != resets:
                self._event("reboot", "autopilot boot clock went backwards; time mapping reset")
        for fn in list(self._listeners):
            try:
                fn(msg)
            except Exception:  # a listener bug must not kill the link
                log.exception("listener failed on %s", kind)
        for sub in list(self._subs):
            sub._offer(msg)

    def _on_heartbeat(self, msg: Any, t_rx: float) -> None:
        if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID or msg.type in _NOT_AUTOPILOT_TYPES:
            return
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        if self.want_autopilot_sysid is not None and src != self.want_autopilot_sysid:
            return
        if self.autopilot is not None and (src, comp) != (self.autopilot.system_id, self.autopilot.component_id):
            return
        if self.autopilot is None:
            flavour = _AUTOPILOT_NAMES.get(msg.autopilot, "generic")
            self.autopilot = AutopilotInfo(src, comp, flavour, msg.type, msg.autopilot)
            if self._adopt:
                self._system_id = src
                self._conn.mav.srcSystem = src
            self._event("found", f"{flavour} system {src} component {comp}")
            self._found.set()
            self._spawn(self._request_streams(), "link-streams")
        elif not self.connected:
            self._after_silence = True
            self._event("regained", f"after {t_rx - self._last_ap_heartbeat:.1f} s")
            self._spawn(self._request_streams(), "link-streams")
        self.connected = True
        self._last_ap_heartbeat = t_rx

    def _spawn(self, coro, name: str) -> None:
        if self._tg is not None:
            task = self._tg.create_task(coro, name=name)
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)
        else:
            coro.close()

    async def wait_autopilot(self, timeout_s: float = 10.0) -> AutopilotInfo:
        """The autopilot, waiting up to ``timeout_s`` for its heartbeat (LinkError after)."""
        try:
            await asyncio.wait_for(self._found.wait(), timeout_s)
        except TimeoutError:
            raise LinkError(f"no autopilot heartbeat on {self.uri} within {timeout_s:g} s") from None
        assert self.autopilot is not None
        return self.autopilot

    # ------------------------------------------------------------------ background loops

    async def _heartbeat_loop(self) -> None:
        """Own HEARTBEAT on a fixed schedule (no drift; a late tick is not made up twice)."""
        nxt = time.monotonic()
        while True:
            self.send(self.mav.heartbeat_encode(self.mav_type, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                mavlink.MAV_STATE_ACTIVE))
            self.heartbeats_sent += 1
            nxt += self.heartbeat_period_s
            now = time.monotonic()
            if nxt < now:
                nxt = now + self.heartbeat_period_s
            await asyncio.sleep(nxt - now)

    async def _watchdog_loop(self) -> None:
        while True:
            await asyncio.sleep(min(0.2, self.link_timeout_s / 5))
            now = time.monotonic()
            if self.connected and now - self._last_ap_heartbeat > self.link_timeout_s:
                self.connected = False
                self._after_silence = True  # the next boot time seen is checked for a reboot
                self._event("lost", f"no heartbeat for {now - self._last_ap_heartbeat:.1f} s")
            if self._broken is not None:
                reason = self._broken
                self._stop_reader()
                self._close_conn()
                try:
                    await asyncio.get_running_loop().run_in_executor(None, self._open)
                except LinkError as exc:
                    log.warning("reopen failed: %s", exc)
                    self._broken = reason
                    await asyncio.sleep(1.0)
                    continue
                if self.autopilot is not None and self._adopt:
                    self._conn.mav.srcSystem = self._system_id
                self._start_reader()
                self._event("reopened", reason)

    async def _timesync_loop(self) -> None:
        await self._found.wait()
        while True:
            if self.connected:
                ts1 = time.monotonic_ns()
                self._timesync_pending[ts1] = ts1 / 1e9
                if len(self._timesync_pending) > 32:
                    self._timesync_pending.pop(next(iter(self._timesync_pending)))
                self.send(self.mav.timesync_encode(0, ts1))
            await asyncio.sleep(self.timesync_period_s if self.clock.synced else 0.5)

    def _on_timesync(self, msg: Any, t_rx: float) -> None:
        if msg.tc1 < 0 or msg.ts1 < 0:
            return
        if msg.tc1 == 0:  # the autopilot asks us: answer with our clock
            self.send(self.mav.timesync_encode(time.monotonic_ns(), msg.ts1))
            return
        sent = self._timesync_pending.pop(msg.ts1, None)
        if sent is not None:
            self.clock.add_timesync(sent, msg.tc1 / 1e9, t_rx)

    async def _request_streams(self) -> None:
        """SET_MESSAGE_INTERVAL for each stream; results kept in :attr:`stream_results`."""
        if self.stream_rate_hz is None:
            return
        for name, factor in self.streams.items():
            msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}")
            interval_us = 1e6 / (self.stream_rate_hz * factor)
            try:
                result = await self.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, [msg_id, interval_us],
                                                 timeout_s=0.5, retries=2)
            except LinkError:
                result = -1
            self.stream_results[name] = result
            if result != mavlink.MAV_RESULT_ACCEPTED:
                log.info("stream %s not granted (result %s)", name, result)


def _wgs84(lat_e7: int, lon_e7: int, alt_mm: int) -> tuple[float, float, float] | None:
    """(lat deg, lon deg, alt m) from MAVLink integers, or None when outside WGS84 / ±20 km."""
    lat, lon, alt = lat_e7 / 1e7, lon_e7 / 1e7, alt_mm / 1000.0
    if abs(lat) > 90 or abs(lon) > 180 or abs(alt) > 20_000 or (lat == 0 and lon == 0):
        return None
    return lat, lon, alt
