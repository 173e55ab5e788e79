"""Mission protocol client: upload, read back, verify; optionally switch to AUTO and start.

Upload: ``MISSION_COUNT`` → answer each ``MISSION_REQUEST_INT`` *or* ``MISSION_REQUEST``
(ArduPilot sends the latter) with ``MISSION_ITEM_INT`` → ``MISSION_ACK``.  Requests may repeat
or come out of order (lost packets, retries): every in-range request is answered.  When nothing
arrives for ``item_timeout_s`` the last message is resent, up to ``retries`` times in a row.
Read-back: ``MISSION_REQUEST_LIST`` → ``MISSION_COUNT`` → ``MISSION_REQUEST_INT`` for 0, 1, 2, …
strictly in order (PX4 and MAVSDK refuse a request out of sequence): a lost reply is answered by
asking for the same item again; a transaction the autopilot abandoned restarts from seq 0,
keeping what already arrived.  The read-back is compared by meaning with what was sent, through
the autopilot's storage table (:mod:`mission.autopilot_storage`: ArduPilot folds frames,
truncates altitude to centimetres and rewrites some parameters); ArduPilot's seq 0, home, is
its own and not compared.

A failed upload never leaves a partial mission: the autopilot only replaces its mission on
the final ACK, so with ``on_failure="keep"`` the previous mission stays.  When every item was
sent but the final ACK never came (it can be lost), the mission is read back: if it is the one
sent, the upload succeeded (``ack_lost``); otherwise the autopilot kept the previous one; a mission that was
accepted but reads back wrong is cleared (it cannot be trusted), and ``on_failure="clear"``
clears after any failure.  :class:`UploadReport` says which happened.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

from mission.autopilot_storage import AutopilotStorage, storage_for
from mission.link import MavlinkLink
from mission.mavlink_env import mavlink2 as mavlink
from mission.mission_items import MissionItem
from perception.errors import LinkError, UploadFailed

__all__ = ["UploadReport", "MissionClient"]

log = logging.getLogger("dropzone.upload")

_MISSION_RESULT = {k: v.name for k, v in mavlink.enums["MAV_MISSION_RESULT"].items()}


@dataclass(frozen=True)
class UploadReport:
    """Outcome of :meth:`MissionClient.upload_and_verify`.

    ``previous_mission`` is "replaced" on success, else "kept" or "cleared" (or "unknown" when
    clearing failed too).  ``resends`` counts every message sent again after a timeout (upload,
    read-back and the confirming read-back after a lost ACK); ``duplicates`` requests for an item
    already sent.  ``not_honoured`` lists parameters sent that this autopilot does not store as
    sent (they do not take effect); missions built by :func:`plan_to_items` send none.
    """

    ok: bool
    count: int
    upload_s: float
    verify_s: float
    resends: int
    duplicates: int
    verified: bool
    previous_mission: str
    error: str = ""
    started: bool = False
    mismatches: tuple[str, ...] = field(default_factory=tuple)
    ack_lost: bool = False
    autopilot: str = "exact"
    not_honoured: tuple[str, ...] = field(default_factory=tuple)

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


class MissionClient:
    """Mission protocol towards the link's autopilot."""

    def __init__(self, link: MavlinkLink, item_timeout_s: float = 1.0, retries: int = 5,
                 on_failure: str = "keep", storage: AutopilotStorage | None = None) -> None:
        if on_failure not in ("keep", "clear"):
            raise ValueError(f"on_failure must be 'keep' or 'clear', got {on_failure!r}")
        self.link = link
        self.item_timeout_s = item_timeout_s
        self.retries = retries
        self.on_failure = on_failure
        self._storage = storage
        self.items_requested = 0  # distinct items the autopilot asked for in the last upload
        self.resends = 0  # messages sent again after a timeout, since the last upload began
        self.duplicates = 0  # requests for an item already sent, since the last upload began

    @property
    def storage(self) -> AutopilotStorage:
        """The storage table: the one given, else the one of the autopilot found by heartbeat."""
        if self._storage is not None:
            return self._storage
        ap = self.link.autopilot
        return storage_for(ap.flavour if ap is not None else "generic")

    def _from_target(self, msg) -> bool:
        tsys, tcomp = self.link.target
        return (msg.get_srcSystem() == tsys and msg.get_srcComponent() == tcomp
                and getattr(msg, "target_system", self.link.system_id) in (0, self.link.system_id)
                and getattr(msg, "mission_type", 0) == 0)

    def _item_msg(self, it: MissionItem):
        tsys, tcomp = self.link.target
        return self.link.mav.mission_item_int_encode(
            tsys, tcomp, it.seq, it.frame, it.command, it.current, it.autocontinue,
            it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z, it.mission_type)

    async def upload(self, items: list[MissionItem]) -> tuple[int, int]:
        """Send ``items``; returns (resends, duplicate requests).  :class:`UploadFailed` on failure."""
        if not items:
            raise UploadFailed("refusing to upload an empty mission")
        tsys, tcomp = self.link.target
        n = len(items)
        count_msg = self.link.mav.mission_count_encode(tsys, tcomp, n, 0)
        sent: set[int] = set()
        misses = 0
        last = count_msg
        self.items_requested = 0
        types = {"MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"}
        with self.link.subscribe(types, self._from_target) as sub:
            self.link.send(count_msg)
            while True:
                msg = await sub.get(self.item_timeout_s)
                if msg is None:
                    misses += 1
                    if misses > self.retries:
                        self._cancel()
                        got = f"{len(sent)}/{n} items requested"
                        raise UploadFailed(f"mission upload timed out ({got}, {self.retries} resends)")
                    self.resends += 1
                    self.link.send(last)
                    continue
                misses = 0
                if msg.get_type() == "MISSION_ACK":
                    if msg.type == mavlink.MAV_MISSION_ACCEPTED:
                        if n - 1 in sent:
                            return self.resends, self.duplicates
                        continue  # a stale ACK from an earlier transaction
                    raise UploadFailed(f"autopilot refused the mission: {_MISSION_RESULT.get(msg.type, msg.type)} "
                                       f"after {len(sent)}/{n} items")
                seq = msg.seq
                if not isinstance(seq, int) or not 0 <= seq < n:
                    log.warning("autopilot requested item %d of a %d-item mission; ignored", seq, n)
                    continue
                if seq in sent:
                    self.duplicates += 1
                sent.add(seq)
                self.items_requested = len(sent)
                last = self._item_msg(items[seq])
                self.link.send(last)

    def _cancel(self) -> None:
        tsys, tcomp = self.link.target
        self.link.send(self.link.mav.mission_ack_encode(tsys, tcomp, mavlink.MAV_MISSION_OPERATION_CANCELLED, 0))

    async def download(self, restarts: int = 2, *, expected_count: int | None = None) -> list[MissionItem]:
        """Read the autopilot's mission: MISSION_REQUEST_LIST, then items 0, 1, 2, … in order.

        A lost reply is answered by asking for the same item again (``retries`` times); when it
        stays unanswered the autopilot has abandoned the transaction, which restarts from seq 0
        (up to ``restarts`` times), keeping the items that already arrived.  With
        ``expected_count`` (a read-back after an upload) a different count fails at once
        instead of requesting a hostile or stale number of items.
        """
        tsys, tcomp = self.link.target
        mav = self.link.mav
        got: dict[int, MissionItem] = {}
        count = None
        with self.link.subscribe({"MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM"}, self._from_target) as sub:
            for _ in range(restarts + 1):
                n = await self._request_count(sub)
                if count is not None and n != count:
                    raise UploadFailed(f"read-back: autopilot mission changed size ({count} -> {n}) during read-back")
                if expected_count is not None and n != expected_count:
                    raise UploadFailed(f"read-back: autopilot holds {n} items, {expected_count} were sent")
                count = n
                for seq in range(count):  # in sequence, also for items already held
                    item = await self._request_item(sub, seq)
                    if item is None:
                        break
                    got.setdefault(seq, item)
                if len(got) == count:
                    self.link.send(mav.mission_ack_encode(tsys, tcomp, mavlink.MAV_MISSION_ACCEPTED, 0))
                    return [got[k] for k in range(count)]
        raise UploadFailed(f"read-back: {len(got)}/{count} items received after {restarts + 1} transactions")

    async def _request_count(self, sub) -> int:
        tsys, tcomp = self.link.target
        for attempt in range(self.retries + 1):
            self.resends += attempt > 0
            self.link.send(self.link.mav.mission_request_list_encode(tsys, tcomp, 0))
            deadline = time.monotonic() + self.item_timeout_s
            while (left := deadline - time.monotonic()) > 0:
                msg = await sub.get(left)
                if msg is not None and msg.get_type() == "MISSION_COUNT":
                    return int(msg.count)
        raise UploadFailed(f"read-back: no MISSION_COUNT after {self.retries + 1} requests")

    async def _request_item(self, sub, seq: int) -> MissionItem | None:
        tsys, tcomp = self.link.target
        for attempt in range(self.retries + 1):
            self.resends += attempt > 0
            self.link.send(self.link.mav.mission_request_int_encode(tsys, tcomp, seq, 0))
            deadline = time.monotonic() + self.item_timeout_s
            while (left := deadline - time.monotonic()) > 0:
                msg = await sub.get(left)
                if msg is not None and msg.get_type() != "MISSION_COUNT" and msg.seq == seq:
                    return _to_item(msg)
        return None

    async def clear(self) -> bool:
        """MISSION_CLEAR_ALL; True when the autopilot acknowledged it."""
        tsys, tcomp = self.link.target
        with self.link.subscribe({"MISSION_ACK"}, self._from_target) as sub:
            for _ in range(self.retries + 1):
                self.link.send(self.link.mav.mission_clear_all_encode(tsys, tcomp, 0))
                msg = await sub.get(self.item_timeout_s)
                if msg is not None:
                    return msg.type == mavlink.MAV_MISSION_ACCEPTED
        return False

    async def upload_and_verify(self, items: list[MissionItem], skip_home: bool = False) -> UploadReport:
        """Upload, read back and compare by meaning; never raises for protocol failures (see the report).

        ``skip_home`` leaves seq 0 out of the comparison; it is implied for an autopilot whose
        seq 0 is its own home (ArduPilot).
        """
        t0 = time.monotonic()
        accepted = False
        self.resends = self.duplicates = 0
        storage = self.storage
        skip_home = skip_home or storage.skip_seq0
        not_honoured = tuple(m for it in items[int(skip_home):] for m in storage.not_honoured(it))
        for m in not_honoured:
            log.warning("mission parameter will not take effect: %s", m)

        def report(ok: bool, t1: float, t2: float, previous: str, error: str = "", **kw) -> UploadReport:
            return UploadReport(ok, len(items), t1 - t0, t2 - t1, self.resends, self.duplicates, ok, previous, error,
                                autopilot=storage.name, not_honoured=not_honoured, **kw)

        try:
            await self.upload(items)
            accepted = True
            t1 = time.monotonic()
            got = await self.download(expected_count=len(items))
            mismatches = _compare(storage, items, got, skip_home)
            if mismatches:
                raise UploadFailed(f"read-back differs: {mismatches[0]}"
                                   + (f" (+{len(mismatches) - 1} more)" if len(mismatches) > 1 else ""))
            return report(True, t1, time.monotonic(), "replaced")
        except (UploadFailed, LinkError) as exc:
            if not accepted and self.items_requested == len(items):
                t1 = time.monotonic()
                if await self._confirm_after_lost_ack(storage, items, skip_home):
                    return report(True, t1, time.monotonic(), "replaced", ack_lost=True)
            if accepted or self.on_failure == "clear":
                previous = "cleared" if await self._try_clear() else "unknown"
            else:
                previous = "kept"
            log.warning("mission upload failed: %s; previous mission %s", exc, previous)
            now = time.monotonic()
            return report(False, now, now, previous, str(exc))

    async def _confirm_after_lost_ack(self, storage: AutopilotStorage, items: list[MissionItem],
                                      skip_home: bool) -> bool:
        """Every item went out but no ACK came back: True when the autopilot holds the new mission."""
        try:
            got = await self.download(expected_count=len(items))
        except (UploadFailed, LinkError):
            return False
        if _compare(storage, items, got, skip_home):
            return False
        log.info("mission ACK was lost, but the read-back matches what was sent")
        return True

    async def _try_clear(self) -> bool:
        try:
            return await self.clear()
        except LinkError:
            return False

    async def start(self, flavour: str) -> None:
        """Switch to AUTO (ArduPilot custom mode 3, PX4 AUTO.MISSION) and MISSION_START."""
        link = self.link
        if flavour in ("ardupilot", "px4"):
            params = ([mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3] if flavour == "ardupilot"
                      else [mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 4])
            r = await link.command_long(mavlink.MAV_CMD_DO_SET_MODE, params, timeout_s=self.item_timeout_s,
                                        retries=self.retries)
            if r != mavlink.MAV_RESULT_ACCEPTED:
                raise UploadFailed(f"autopilot refused AUTO mode (MAV_RESULT {r})")
        r = await link.command_long(mavlink.MAV_CMD_MISSION_START, [0, 0], timeout_s=self.item_timeout_s,
                                    retries=self.retries)
        if r != mavlink.MAV_RESULT_ACCEPTED:
            raise UploadFailed(f"autopilot refused MISSION_START (MAV_RESULT {r})")


def _to_item(msg) -> MissionItem:
    if msg.get_type() == "MISSION_ITEM":  # float lat/lon
        x, y = round(msg.x * 1e7), round(msg.y * 1e7)
    else:
        x, y = msg.x, msg.y
    return MissionItem(msg.seq, msg.frame, msg.command, msg.param1, msg.param2, msg.param3, msg.param4, x, y, msg.z,
                       msg.current, msg.autocontinue, getattr(msg, "mission_type", 0))


def _compare(storage: AutopilotStorage, sent: list[MissionItem], got: list[MissionItem],
             skip_home: bool) -> list[str]:
    if len(sent) != len(got):
        return [f"autopilot holds {len(got)} items, {len(sent)} were sent"]
    out = []
    for a, b in zip(sent, got, strict=True):
        if skip_home and a.seq == 0:
            continue
        diff = storage.difference(a, b)
        if diff:
            out.append(diff)
    return out
