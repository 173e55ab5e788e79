"""Ground-station side of the survey protocol (what ``dropzone trigger`` runs).

Finds the companion by its HEARTBEAT (component 191), sends ``MAV_CMD_USER_1`` (resent with a
rising ``confirmation`` until the first ``COMMAND_ACK``), then — with ``wait`` — follows the
IN_PROGRESS ACKs and STATUSTEXT narration until the final ACK.  Narration is reassembled by
MAVLink 2 ``id`` and ``chunk_seq`` (:class:`StatusTextAssembler`); after the final ACK the chunks
still in flight get ``reason_grace_s`` to arrive, so that the daemon's last word — the reason a
survey failed — is the result's ``reason``.

:func:`reject_zone` (``dropzone trigger --reject [RANK]``) sends ``MAV_CMD_USER_2`` with param1 = 1
(reject a zone; param2 = its rank, 0 = the one being approached) and follows it the same way: the
daemon answers IN_PROGRESS, then ACCEPTED with the new zone's rank in ``result_param2`` once the new
mission is verified, or FAILED/DENIED with a STATUSTEXT reason.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from mission.link import MavlinkLink
from mission.mavlink_env import MAV_RESULT_CANCELLED
from mission.mavlink_env import mavlink2 as mavlink
from mission.statustext import StatusTextAssembler
from perception.errors import LinkError

__all__ = ["TriggerResult", "RejectResult", "find_companion", "trigger_survey", "reject_zone", "RESULT_NAMES"]

log = logging.getLogger("dropzone.ground")

RESULT_NAMES = {k: v.name for k, v in mavlink.enums["MAV_RESULT"].items()}
RESULT_NAMES[MAV_RESULT_CANCELLED] = "MAV_RESULT_CANCELLED"
_FINAL = {mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_FAILED, MAV_RESULT_CANCELLED,
          mavlink.MAV_RESULT_DENIED, mavlink.MAV_RESULT_TEMPORARILY_REJECTED, mavlink.MAV_RESULT_UNSUPPORTED}


@dataclass(frozen=True)
class TriggerResult:
    """``first`` the first ACK's MAV_RESULT; ``final`` the last one seen (None without ``wait``).

    ``reason`` is the daemon's last narrated text of the survey, preferring the last one of
    severity ERROR or worse (why it failed); '' when nothing was narrated.
    """

    target: tuple[int, int]
    first: int
    final: int | None
    survey_id: int
    progress: tuple[int, ...] = ()
    statustext: tuple[str, ...] = ()
    elapsed_s: float = 0.0
    log: tuple[str, ...] = field(default_factory=tuple)
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.first == mavlink.MAV_RESULT_ACCEPTED and self.final in (None, mavlink.MAV_RESULT_ACCEPTED)


@dataclass(frozen=True)
class RejectResult:
    """``first``/``final`` MAV_RESULTs of a reject; ``zone_rank`` the zone flown to now (final ACK's
    ``result_param2``); ``reason`` the daemon's last narration (why it refused or failed);
    ``final_s`` seconds from the first send to the final ACK (``elapsed_s`` adds finding the companion
    and the narration grace)."""

    target: tuple[int, int]
    first: int
    final: int | None
    zone_rank: int
    statustext: tuple[str, ...] = ()
    elapsed_s: float = 0.0
    reason: str = ""
    final_s: float = 0.0

    @property
    def ok(self) -> bool:
        return self.final == mavlink.MAV_RESULT_ACCEPTED



def _ends_a_survey(ack) -> bool:
    """Whether a survey COMMAND_ACK is a survey's final result (the daemon repeats it for a while).

    A command seen for the first time is answered ACCEPTED with progress 0, or refused, never with
    FAILED, CANCELLED or a 100 % ACCEPTED: those only answer a retransmission after the end.
    """
    return ack.result in (mavlink.MAV_RESULT_FAILED, MAV_RESULT_CANCELLED) or (
        ack.result == mavlink.MAV_RESULT_ACCEPTED and ack.progress == 100)


async def find_companion(link: MavlinkLink, component_id: int = 191, timeout_s: float = 10.0) -> tuple[int, int]:
    """(system, component) of the first HEARTBEAT from ``component_id``."""
    with link.subscribe({"HEARTBEAT"}, lambda m: m.get_srcComponent() == component_id) as sub:
        hb = await sub.get(timeout_s)
    if hb is None:
        raise LinkError(f"no companion (component {component_id}) heartbeat on {link.uri} within {timeout_s:g} s")
    return hb.get_srcSystem(), hb.get_srcComponent()


async def trigger_survey(
    link: MavlinkLink,
    duration_s: float,
    max_frames: int = 0,
    mode: int = 1,
    *,
    wait: bool = True,
    target: tuple[int, int] | None = None,
    ack_timeout_s: float = 1.0,
    retries: int = 5,
    timeout_s: float = 600.0,
    on_line: Callable[[str], None] | None = None,
    reason_grace_s: float = 1.0,
) -> TriggerResult:
    """Send the survey command (``mode`` = param7) and follow it to the end when ``wait``."""
    t0 = time.monotonic()
    tgt = target or await find_companion(link)
    lines: list[str] = []
    progress: list[int] = []
    texts: list[str] = []

    def say(line: str) -> None:
        lines.append(line)
        if on_line is not None:
            on_line(line)

    assembler = StatusTextAssembler()
    errors: list[str] = []

    def note(texts_done) -> None:
        for st in texts_done:
            texts.append(st.text)
            if st.severity <= mavlink.MAV_SEVERITY_ERROR:
                errors.append(st.text)
            say(f"status: {st.text}")

    def narrated(m) -> bool:
        """True, once narrated, when ``m`` is (a chunk of) a STATUSTEXT."""
        if m.get_type() != "STATUSTEXT":
            return False
        note(assembler.feed(m, time.monotonic()))
        return True

    def from_companion(m) -> bool:
        if (m.get_srcSystem(), m.get_srcComponent()) != tgt:
            return False
        return m.get_type() == "STATUSTEXT" or m.command == mavlink.MAV_CMD_USER_1

    with link.subscribe({"COMMAND_ACK", "STATUSTEXT"}, from_companion) as sub:
        first = None
        survey_id = 0
        for attempt in range(retries + 1):
            link.send(link.mav.command_long_encode(tgt[0], tgt[1], mavlink.MAV_CMD_USER_1, attempt, float(duration_s),
                                                   float(max_frames), 0, 0, 0, 0, float(mode)))
            deadline = time.monotonic() + ack_timeout_s
            while first is None and (left := deadline - time.monotonic()) > 0:
                m = await sub.get(left)
                if m is None:
                    break
                if narrated(m):
                    continue
                if attempt == 0 and _ends_a_survey(m):
                    continue  # the last survey's repeated final ACK: no answer to a command sent just now
                first, survey_id = int(m.result), int(m.result_param2)
                if first == mavlink.MAV_RESULT_IN_PROGRESS:  # the ACCEPTED ACK was lost on the way
                    first = mavlink.MAV_RESULT_ACCEPTED
                    progress.append(int(m.progress))
            if first is not None:
                break
        if first is None:
            raise LinkError(f"survey command to {tgt[0]}/{tgt[1]}: no COMMAND_ACK after {retries + 1} tries")
        say(f"ack: {RESULT_NAMES.get(first, first)} (survey {survey_id})")
        final = None
        if wait and first == mavlink.MAV_RESULT_ACCEPTED:
            end = t0 + timeout_s
            while (left := end - time.monotonic()) > 0:
                m = await sub.get(left)
                if m is None:
                    break
                if narrated(m):
                    continue
                if m.result_param2 != survey_id:
                    continue
                if m.result == mavlink.MAV_RESULT_IN_PROGRESS:
                    progress.append(int(m.progress))
                    say(f"progress: {m.progress}%")
                elif m.result in _FINAL and (progress or m.progress == 100 or m.result != mavlink.MAV_RESULT_ACCEPTED):
                    final = int(m.result)
                    say(f"result: {RESULT_NAMES.get(final, final)}")
                    break
            if final is None:
                raise LinkError(f"survey {survey_id}: no final result within {timeout_s:g} s")
            grace_end = time.monotonic() + reason_grace_s
            while assembler.pending and (left := grace_end - time.monotonic()) > 0:
                m = await sub.get(left)
                if m is not None:
                    narrated(m)
            note(assembler.expire(time.monotonic(), all_pending=True))
        elif not wait or first != mavlink.MAV_RESULT_ACCEPTED:
            final = None if first == mavlink.MAV_RESULT_ACCEPTED else first
    reason = errors[-1] if errors else (texts[-1] if texts else "")
    return TriggerResult(tgt, first, final, survey_id, tuple(progress), tuple(texts), time.monotonic() - t0,
                         tuple(lines), reason)


async def reject_zone(
    link: MavlinkLink,
    rank: int = 0,
    *,
    target: tuple[int, int] | None = None,
    ack_timeout_s: float = 1.0,
    retries: int = 5,
    timeout_s: float = 300.0,
    on_line: Callable[[str], None] | None = None,
    reason_grace_s: float = 1.3,
) -> RejectResult:
    """Reject zone ``rank`` (0 = the one being approached) and wait for the new mission's verdict.

    After the final ACK the link is listened to for ``reason_grace_s`` more: narration still in
    flight arrives, and the daemon's repeats of the final ACK (up to 1 s later) are used up here
    instead of answering the next command.
    """
    if not (isinstance(rank, int) and rank >= 0):
        raise ValueError(f"zone rank must be a non-negative integer, got {rank!r}")
    t0 = time.monotonic()
    tgt = target or await find_companion(link)
    cmd = mavlink.MAV_CMD_USER_2
    assembler = StatusTextAssembler()
    texts: list[str] = []

    def say(line: str) -> None:
        if on_line is not None:
            on_line(line)

    def from_companion(m) -> bool:
        return (m.get_srcSystem(), m.get_srcComponent()) == tgt and (
            m.get_type() == "STATUSTEXT" or m.command == cmd)

    def narrated(m) -> bool:
        if m.get_type() != "STATUSTEXT":
            return False
        for st in assembler.feed(m, time.monotonic()):
            texts.append(st.text)
            say(f"status: {st.text}")
        return True

    first: int | None = None
    final: int | None = None
    zone_rank = 0
    with link.subscribe({"COMMAND_ACK", "STATUSTEXT"}, from_companion) as sub:
        t_send = time.monotonic()
        for attempt in range(retries + 1):
            link.send(link.mav.command_long_encode(tgt[0], tgt[1], cmd, attempt, 1.0, float(rank), 0, 0, 0, 0, 0))
            deadline = time.monotonic() + ack_timeout_s
            while first is None and (left := deadline - time.monotonic()) > 0:
                m = await sub.get(left)
                if m is None or narrated(m):
                    continue
                first, zone_rank = int(m.result), int(m.result_param2)
            if first is not None:
                break
        if first is None:
            raise LinkError(f"reject command to {tgt[0]}/{tgt[1]}: no COMMAND_ACK after {retries + 1} tries")
        say(f"ack: {RESULT_NAMES.get(first, first)}")
        if first != mavlink.MAV_RESULT_IN_PROGRESS:
            final = first
        end = t0 + timeout_s
        while final is None and (left := end - time.monotonic()) > 0:
            m = await sub.get(left)
            if m is None or narrated(m):
                continue
            if m.result in _FINAL:
                final, zone_rank = int(m.result), int(m.result_param2)
        if final is None:
            raise LinkError(f"reject: no final result within {timeout_s:g} s")
        final_s = time.monotonic() - t_send
        say(f"result: {RESULT_NAMES.get(final, final)} (zone {zone_rank})")
        grace_end = time.monotonic() + reason_grace_s
        while (left := grace_end - time.monotonic()) > 0:
            m = await sub.get(left)
            if m is not None:
                narrated(m)
        for st in assembler.expire(time.monotonic(), all_pending=True):
            texts.append(st.text)
    return RejectResult(tgt, first, final, zone_rank, tuple(texts), time.monotonic() - t0,
                        texts[-1] if texts else "", final_s)
