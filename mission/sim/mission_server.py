"""Autopilot side of the MAVLink mission protocol (upload, read-back, clear), as ArduPilot answers it.

Upload: MISSION_COUNT → MISSION_REQUEST (ArduPilot's choice even for MISSION_ITEM_INT clients;
``request_int`` switches to MISSION_REQUEST_INT) for each seq → MISSION_ACK. An item is
re-requested after ``item_timeout_s`` of silence and the upload abandoned after
``upload_timeout_s`` (MISSION_ACK OPERATION_CANCELLED); a rejected item (NaN where ArduPilot
reads the parameter, unsupported command or frame) ends the upload with that error. The stored
mission changes only when the whole upload succeeded. Seq 0 is home: whatever is uploaded
there, the stored and read-back item 0 is the vehicle's home (MAV_FRAME_GLOBAL, AMSL).

Storage: each item is kept as ArduPilot's ``AP_Mission`` packs it (:func:`stored_as_ardupilot`,
checked against the round trip recorded from a real ArduCopter SITL): frames folded to their
non-INT form, altitude truncated to whole centimetres, integer parameters truncated, parameters
Copter does not store read back as it reports them.  Read-back: ArduPilot answers any in-range
request; ``strict_readback`` (PX4 and MAVSDK) serves items only in sequence after
MISSION_REQUEST_LIST (0, 1, 2, …; the item just sent may be asked again) and abandons the
transfer on a request out of order.

The server is transport-free: handlers return the replies to send, as ``(kind, fields)`` pairs
that the vehicle encodes, so the protocol logic is unit-testable.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mission.sim.mission import (
    DO_CHANGE_SPEED,
    DO_WINCH,
    NAV_LAND,
    NAV_LOITER_TIME,
    NAV_WAYPOINT,
    SimItem,
    validate_item,
)

NAV_LOITER_UNLIM = 17

__all__ = ["MissionServer", "Reply", "item_from_message", "home_item", "stored_as_ardupilot"]

MAV_MISSION_ACCEPTED, MAV_MISSION_ERROR, MAV_MISSION_INVALID_SEQUENCE = 0, 1, 13
MAV_MISSION_DENIED, MAV_MISSION_OPERATION_CANCELLED, MAV_MISSION_UNSUPPORTED = 14, 15, 3
MAV_MISSION_NO_SPACE = 4
_MAX_ITEMS = 700  # ArduPilot's mission storage on SITL holds ~700 items

#: A message to send: ("MISSION_REQUEST" | "MISSION_REQUEST_INT" | "MISSION_ACK" | "MISSION_COUNT" |
#: "MISSION_ITEM_INT" | "MISSION_ITEM" | "MISSION_CURRENT" | "STATUSTEXT", fields).
Reply = tuple[str, dict[str, Any]]


@dataclass
class _Upload:
    peer: tuple[int, int]
    count: int
    items: list[SimItem] = field(default_factory=list)
    last_rx_s: float = 0.0
    last_request_s: float = 0.0
    started_s: float = 0.0


@dataclass
class MissionServer:
    """Holds the stored mission (``items``; seq 0 = home) and the upload in progress, if any.

    ``home_item()`` gives the current home as a :class:`SimItem`; ``on_new_mission(items)`` is
    called once a complete upload (or a clear) replaced the mission.
    """

    home_item: Callable[[], SimItem]
    on_new_mission: Callable[[list[SimItem]], None]
    request_int: bool = False
    item_timeout_s: float = 1.0
    upload_timeout_s: float = 8.0
    strict_readback: bool = False
    items: list[SimItem] = field(default_factory=list)
    upload: _Upload | None = None
    uploads_accepted: int = 0
    uploads_failed: int = 0
    readback_refused: int = 0
    _readback_next: dict[tuple[int, int], int] = field(default_factory=dict)

    # ---------------------------------------------------------------- upload
    def on_count(self, peer: tuple[int, int], count: int, mission_type: int, now_s: float) -> list[Reply]:
        if mission_type != 0:
            return [self._ack(peer, MAV_MISSION_UNSUPPORTED, mission_type)]
        busy = self.upload is not None and now_s - self.upload.last_rx_s < self.upload_timeout_s
        if busy and self.upload is not None and self.upload.peer != peer:
            return [self._ack(peer, MAV_MISSION_DENIED)]
        if count > _MAX_ITEMS:
            return [self._ack(peer, MAV_MISSION_NO_SPACE)]
        if count == 0:
            self.upload = None
            self._store([])
            return [self._ack(peer, MAV_MISSION_ACCEPTED)]
        self.upload = _Upload(peer, int(count), last_rx_s=now_s, last_request_s=now_s, started_s=now_s)
        return [self._request(peer, 0)]

    def on_item(self, peer: tuple[int, int], item: SimItem, mission_type: int, now_s: float) -> list[Reply]:
        up = self.upload
        if up is None or up.peer != peer or mission_type != 0:
            return []  # ArduPilot ignores items outside an upload
        expected = len(up.items)
        up.last_rx_s = now_s
        if item.seq != expected:
            # a duplicate of an item already stored or one from the future: ask again for the one we need
            up.last_request_s = now_s
            return [self._request(peer, expected)]
        result = MAV_MISSION_ACCEPTED if item.seq == 0 else validate_item(item)
        if result != MAV_MISSION_ACCEPTED:
            self.upload = None
            self.uploads_failed += 1
            return [self._ack(peer, result)]
        up.items.append(item)
        if len(up.items) < up.count:
            up.last_request_s = now_s
            return [self._request(peer, len(up.items))]
        self.upload = None
        self.uploads_accepted += 1
        self._store(up.items)
        return [self._ack(peer, MAV_MISSION_ACCEPTED), ("STATUSTEXT", {"severity": 6, "text": "Flight plan received"})]

    def tick(self, now_s: float) -> list[Reply]:
        """Re-request a late item; abandon a silent upload."""
        up = self.upload
        if up is None:
            return []
        if now_s - up.last_rx_s > self.upload_timeout_s:
            self.upload = None
            self.uploads_failed += 1
            return [self._ack(up.peer, MAV_MISSION_OPERATION_CANCELLED)]
        if now_s - up.last_request_s > self.item_timeout_s:
            up.last_request_s = now_s
            return [self._request(up.peer, len(up.items))]
        return []

    # ---------------------------------------------------------------- read-back and housekeeping
    def on_request_list(self, peer: tuple[int, int], mission_type: int) -> list[Reply]:
        count = max(len(self.items), 1) if mission_type == 0 else 0  # home is always there on ArduPilot
        self._readback_next[peer] = 0
        return [("MISSION_COUNT", {"target": peer, "count": count, "mission_type": mission_type})]

    def on_request(self, peer: tuple[int, int], seq: int, mission_type: int, as_int: bool) -> list[Reply]:
        if mission_type != 0:
            return [self._ack(peer, MAV_MISSION_UNSUPPORTED, mission_type)]
        stored = self.items if self.items else [self.home_item()]
        if not 0 <= seq < len(stored):
            return [self._ack(peer, MAV_MISSION_INVALID_SEQUENCE)]
        if self.strict_readback:
            nxt = self._readback_next.get(peer)
            if nxt is None or seq not in (nxt, nxt - 1):  # PX4/MAVSDK: "sequence incorrect", transfer over
                self._readback_next.pop(peer, None)
                self.readback_refused += 1
                return [self._ack(peer, MAV_MISSION_INVALID_SEQUENCE)]
            self._readback_next[peer] = max(nxt, seq + 1)
        item = self.home_item() if seq == 0 else stored[seq]
        return [("MISSION_ITEM_INT" if as_int else "MISSION_ITEM", {"target": peer, "item": item})]

    def on_clear(self, peer: tuple[int, int], mission_type: int) -> list[Reply]:
        if mission_type != 0:
            return [self._ack(peer, MAV_MISSION_UNSUPPORTED, mission_type)]
        self.upload = None
        self._store([])
        return [self._ack(peer, MAV_MISSION_ACCEPTED)]

    # ---------------------------------------------------------------- helpers
    def _store(self, items: list[SimItem]) -> None:
        self.items = [self.home_item()] + [stored_as_ardupilot(it) for it in items[1:]] if items else []
        self.on_new_mission(self.items)

    def _request(self, peer: tuple[int, int], seq: int) -> Reply:
        kind = "MISSION_REQUEST_INT" if self.request_int else "MISSION_REQUEST"
        return (kind, {"target": peer, "seq": seq, "mission_type": 0})

    @staticmethod
    def _ack(peer: tuple[int, int], result: int, mission_type: int = 0) -> Reply:
        return ("MISSION_ACK", {"target": peer, "type": result, "mission_type": mission_type})


_NO_POSITION = (DO_CHANGE_SPEED, DO_WINCH, 20)  # DO commands and RTL: no location stored
_FRAME_STORED = {5: 0, 6: 3, 11: 10}  # *_INT frames are kept as their float twins


def _u16(v: float) -> int:
    return int(min(max(math.trunc(v), 0), 65535)) if math.isfinite(v) else 0


def _i8(v: float) -> int:
    return int(min(max(math.trunc(v), -128), 127)) if math.isfinite(v) else 0


def stored_as_ardupilot(item: SimItem) -> SimItem:
    """``item`` as ArduCopter's AP_Mission stores and reports it (15-byte command, int32 cm altitude).

    NAV_WAYPOINT keeps only its hold time (uint16 s); LOITER_TIME its time, direction (±1) and
    x-track flag; LOITER_UNLIM its radius (uint16 m, sign = direction); LAND its abort altitude and
    reads param4 back as 1; DO_CHANGE_SPEED speed type, speed (float) and throttle (int8 %);
    DO_WINCH number and action (uint8), length and rate (float).
    """
    alt_cm = int(np.float32(item.z) * np.float32(100.0)) if math.isfinite(item.z) else 0
    frame = 0 if item.command in _NO_POSITION else _FRAME_STORED.get(item.frame, item.frame)
    p1, p2, p3, p4 = item.param1, item.param2, item.param3, item.param4
    cmd = item.command
    if cmd == NAV_WAYPOINT:
        params = (_u16(p1), 0, 0, 0)
    elif cmd == NAV_LOITER_TIME:
        params = (_u16(p1), 0, -1 if p3 < 0 else 1, 1 if p4 > 0 else 0)
    elif cmd == NAV_LOITER_UNLIM:
        params = (0, 0, _u16(abs(p3)) * (-1 if p3 < 0 else 1), 0)
    elif cmd == NAV_LAND:
        params = (_u16(p1), 0, 0, 1)
    elif cmd == DO_CHANGE_SPEED:
        params = (_u16(p1) & 0xFF, float(np.float32(p2)), _i8(p3), 0)
    elif cmd == DO_WINCH:
        params = (_u16(p1) & 0xFF, _u16(p2) & 0xFF, float(np.float32(p3)), float(np.float32(p4)))
    else:
        params = tuple(float(np.float32(v)) for v in (p1, p2, p3, p4))
    return SimItem(item.seq, frame, cmd, *(float(v) for v in params), int(item.x), int(item.y), alt_cm / 100.0,
                   item.autocontinue)


def item_from_message(msg: Any) -> SimItem:
    """A :class:`SimItem` from a pymavlink MISSION_ITEM_INT or MISSION_ITEM (degrees → 1e-7 ints)."""
    if msg.get_type() == "MISSION_ITEM":
        x = int(round(msg.x * 1e7)) if math.isfinite(msg.x) else 0
        y = int(round(msg.y * 1e7)) if math.isfinite(msg.y) else 0
    else:
        x, y = int(msg.x), int(msg.y)
    return SimItem(int(msg.seq), int(msg.frame), int(msg.command), float(msg.param1), float(msg.param2),
                   float(msg.param3), float(msg.param4), x, y, float(msg.z), int(msg.autocontinue))


def home_item(lat_deg: float, lon_deg: float, alt_amsl_m: float) -> SimItem:
    """Seq 0 as ArduPilot reports it: a NAV_WAYPOINT at home in MAV_FRAME_GLOBAL (AMSL)."""
    return SimItem(0, 0, NAV_WAYPOINT, 0.0, 0.0, 0.0, 0.0, int(round(lat_deg * 1e7)), int(round(lon_deg * 1e7)),
                   float(alt_amsl_m))

