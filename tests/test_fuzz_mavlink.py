"""Bad-input fuzzing of the daemon's MAVLink handling (hypothesis), in-process and fast.

The link is a real :class:`MavlinkLink` whose connection is replaced by a pymavlink parser
and an in-memory sink, so every case goes through the same code as the reader thread: bytes →
pymavlink parser (robust mode) → :meth:`MavlinkLink._dispatch` → odometry assembler and the
daemon's command loop, with the daemon's TaskGroup running on a private event loop.  Cases:

* hostile but well-formed messages (wrong target/source ids, NaN/inf/huge fields, huge
  counts, random commands, boot clocks jumping) — 4,000 cases;
* malformed frames (random bytes, truncated frames, flipped bytes / bad CRC, bad lengths and
  flags, frames glued to garbage) — 4,000 cases;
* a mission upload against hostile replies (out-of-order/duplicate/out-of-range requests,
  wrong ids, random ACKs and counts) — 2,000 cases;

plus a smaller run over a real UDP socket.  Checked after every case: nothing raised, no
handler error, the state machine is consistent with the survey task, commands from outside
the ground-station list are DENIED and change nothing, and every buffer stays bounded; traced
memory growth over a whole run stays under a few MB.
"""

from __future__ import annotations

import asyncio
import math
import socket
import struct
import time
import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mission.daemon import MAV_CMD_SURVEY, MAV_CMD_SURVEY_CANCEL, SurveyDaemon
from mission.link import MavlinkLink
from mission.mavlink_env import mavlink2 as mavlink
from mission.mission_items import plan_to_items
from mission.state_machine import ACTIVE_STATES, SurveyState
from mission.upload import MissionClient
from perception.config import Config
from perception.types import MissionPlan, Waypoint

pytestmark = pytest.mark.timeout(300)

N_HOSTILE, N_MALFORMED, N_UPLOAD, N_SOAK = 4000, 4000, 1000, 2000
FUZZ = settings(deadline=None, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


class _Sink:
    """Stands in for the socket: keeps what the daemon sends, parsed (cleared after every case)."""

    def __init__(self) -> None:
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.sent: list = []

    def write(self, buf: bytes) -> None:
        for m in self.parser.parse_buffer(bytes(buf)) or []:
            self.sent.append(m)


class _Conn:
    def __init__(self) -> None:
        self.sink = _Sink()
        self.mav = mavlink.MAVLink(self.sink, 1, 191)
        self.mav.robust_parsing = True

    def close(self) -> None:
        return None


class _NoCamera:
    skipped = 0

    async def frames(self):
        while True:
            await asyncio.sleep(3600)
            yield None  # pragma: no cover


class Harness:
    """A daemon on a private loop, its link fed bytes directly."""

    def __init__(self, survey_dir) -> None:
        self.loop = asyncio.new_event_loop()
        self.link = MavlinkLink("udpout:127.0.0.1:9", link_timeout_s=1e6)
        self.conn = _Conn()
        self.link._conn = self.conn
        self.link._loop = self.loop
        cfg = Config.model_validate({"mission": {"gcs_system_ids": [255], "survey_dir": str(survey_dir)},
                                     "capture": {"odometry_timeout_s": 0.05}})
        self.daemon = SurveyDaemon(self.link, _NoCamera(), cfg)
        self.task = self.loop.create_task(self.daemon.run())
        self.enc: dict[tuple[int, int], object] = {}

        async def command_loop_up() -> None:
            # run() first recovers interrupted surveys in a worker thread, so its command loop
            # starts after a wall-clock delay (long on a loaded machine): until then commands only
            # queue, and a case would see no ACK.
            while self.daemon._tg is None:  # noqa: ASYNC110 - waiting on the daemon's own start-up
                await asyncio.sleep(0.001)
            await asyncio.sleep(0)

        self.loop.run_until_complete(asyncio.wait_for(command_loop_up(), 60.0))
        self.feed_bytes(self.frame(1, 1, mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3)))
        assert self.link.autopilot is not None
        self.last_id = 0
        self.cases = 0

    def frame(self, src: int, comp: int, msg) -> bytes:
        enc = self.enc.get((src, comp))
        if enc is None:
            enc = self.enc[(src, comp)] = mavlink.MAVLink(None, src, comp)
        return bytes(msg.pack(enc))

    def feed_bytes(self, data: bytes) -> list:
        """What the reader thread does with received bytes (BAD_DATA counted, the rest dispatched)."""
        out = self.conn.mav.parse_buffer(data) or []
        for m in out:
            if m.get_type() == "BAD_DATA":
                self.link.bad_frames += 1
            else:
                self.link._dispatch(m, time.monotonic())
        self.settle()
        return out

    def settle(self, rounds: int = 4) -> None:
        for _ in range(rounds):
            self.loop.run_until_complete(asyncio.sleep(0))

    def check(self) -> None:
        d, m = self.daemon, self.daemon.machine
        assert not self.task.done(), self.task.exception() if self.task.done() else None
        assert self.link.handler_errors == 0, "a message raised inside the link's handlers"
        status = m.status
        assert isinstance(status.state, SurveyState) and 0.0 <= status.progress <= 1.0
        assert status.survey_id >= self.last_id
        self.last_id = status.survey_id
        task = d._survey_task
        if m.state in ACTIVE_STATES:
            assert task is not None and not task.done(), f"{m.state} without a running survey"
        # bounded structures
        assert len(self.link.events) <= 100 and len(self.link._timesync_pending) <= 33
        assert len(d.odometry) <= d.odometry.max_samples
        for pos in (self.link.origin, self.link.home):  # implausible positions are never adopted
            assert pos is None or (abs(pos[0]) <= 90 and abs(pos[1]) <= 180 and math.isfinite(pos[2]))
        latest = d.odometry.latest
        if latest is not None:  # NaN/inf never makes it into the buffer
            assert np.all(np.isfinite(np.r_[latest.t, latest.pos_enu_m, latest.quat_wxyz, latest.vel_enu_m_s]))
        assert all(s.queue.qsize() <= s.queue.maxsize for s in self.link._subs)
        assert len(self.link._subs) <= 4 and len(d.refused) <= 4
        self.conn.sink.sent.clear()
        self.cases += 1

    def close(self) -> None:
        self.task.cancel()
        self.loop.run_until_complete(asyncio.gather(self.task, return_exceptions=True))
        self.loop.close()


# ---------------------------------------------------------------- strategies

u8, u16, u32 = st.integers(0, 255), st.integers(0, 65535), st.integers(0, 2**32 - 1)
i32 = st.integers(-(2**31), 2**31 - 1)
i64 = st.integers(-(2**63), 2**63 - 1)
f32 = st.one_of(st.floats(width=32, allow_nan=True, allow_infinity=True),
                st.sampled_from([0.0, 1.0, 2.0, -1.0, 1e30, -1e30, math.nan, math.inf]))
sysid = st.one_of(st.sampled_from([1, 255, 0, 2, 250]), u8)
compid = st.one_of(st.sampled_from([1, 191, 190, 0]), u8)
source = st.one_of(st.just((1, 1)), st.tuples(sysid, compid))


class _Blob:
    """Field values read from one drawn byte string (one hypothesis draw for a whole message)."""

    def __init__(self, data: bytes, special: float | None, where: int) -> None:
        self.data, self.pos, self.special, self.where, self.nf = data, 0, special, where, 0

    def _take(self, fmt: str):
        n = struct.calcsize(fmt)
        if self.pos + n > len(self.data):
            self.pos = 0
        v = struct.unpack_from(fmt, self.data, self.pos)[0]
        self.pos += n
        return v

    def f(self) -> float:
        self.nf += 1
        return self.special if self.special is not None and self.nf % 7 == self.where else self._take("<f")

    def u8(self) -> int:
        return self._take("<B")

    def u16(self) -> int:
        return self._take("<H")

    def u32(self) -> int:
        return self._take("<I")

    def i32(self) -> int:
        return self._take("<i")

    def i64(self) -> int:
        return self._take("<q")

    def u64(self) -> int:
        return self._take("<Q")


SPECIAL = st.sampled_from([None, math.nan, math.inf, -math.inf, 1e30, -1e30, 0.0, 3601.0, 2.0])
KINDS = ["cmd", "cmd", "cmd", "hb", "lpn", "att", "odo", "origin", "home", "ts", "mreq", "mack", "mcount", "text", "ack"]


@st.composite
def hostile(draw):
    """(src, comp, message) — valid MAVLink, hostile content."""
    kind = draw(st.sampled_from(KINDS))
    src = draw(st.sampled_from([(1, 1), (1, 1), (255, 190), (255, 191), (250, 190), (2, 1), (0, 0), (77, 191)]))
    b = _Blob(draw(st.binary(min_size=96, max_size=96)), draw(SPECIAL), draw(st.integers(0, 6)))
    if kind == "cmd":
        cmd = draw(st.sampled_from([MAV_CMD_SURVEY, MAV_CMD_SURVEY, MAV_CMD_SURVEY_CANCEL, 400, -1]))
        target = draw(st.sampled_from([(1, 191), (1, 191), (1, 191), (1, 1), (0, 0), (2, 191)]))
        params = [b.f() for _ in range(7)]
        params[0] = draw(st.sampled_from([params[0], 0.05, 1.0, 3600.0, -1.0]))
        params[1] = draw(st.sampled_from([params[1], 0.0, 0.0, 10.0, 1e9]))
        params[6] = draw(st.sampled_from([params[6], 0.0, 1.0, 2.0]))
        msg = mavlink.MAVLink_command_long_message(*target, cmd if cmd >= 0 else b.u16(), b.u8(), *params)
    elif kind == "hb":
        msg = mavlink.MAVLink_heartbeat_message(b.u8(), b.u8(), b.u8(), b.u32(), b.u8(), 3)
    elif kind == "lpn":
        msg = mavlink.MAVLink_local_position_ned_message(b.u32(), *[b.f() for _ in range(6)])
    elif kind == "att":
        msg = mavlink.MAVLink_attitude_message(b.u32(), *[b.f() for _ in range(6)])
    elif kind == "odo":
        msg = mavlink.MAVLink_odometry_message(b.u64(), draw(st.sampled_from([1, 20, 0, 8])),
                                               draw(st.sampled_from([12, 0, 8])), b.f(), b.f(), b.f(),
                                               [b.f() for _ in range(4)], *[b.f() for _ in range(6)],
                                               [0.0] * 21, [0.0] * 21, b.u8(), b.u8(), b.u8() - 128)
    elif kind == "origin":
        msg = mavlink.MAVLink_gps_global_origin_message(b.i32(), b.i32(), b.i32(), b.u64())
    elif kind == "home":
        msg = mavlink.MAVLink_home_position_message(b.i32(), b.i32(), b.i32(), b.f(), b.f(), b.f(),
                                                    [b.f() for _ in range(4)], b.f(), b.f(), b.f(), 0)
    elif kind == "ts":
        msg = mavlink.MAVLink_timesync_message(b.i64(), b.i64())
    elif kind == "mreq":
        msg = mavlink.MAVLink_mission_request_int_message(1, 191, b.u16(), b.u8())
    elif kind == "mack":
        msg = mavlink.MAVLink_mission_ack_message(1, 191, b.u8(), b.u8())
    elif kind == "mcount":
        msg = mavlink.MAVLink_mission_count_message(b.u8(), 191, b.u16(), b.u8())
    elif kind == "text":
        msg = mavlink.MAVLink_statustext_message(b.u8(), b.data[:50], b.u16(), b.u8())
    else:
        msg = mavlink.MAVLink_command_ack_message(b.u16(), b.u8(), b.u8(), b.i32(), b.u8(), 191)
    return src[0], src[1], msg


def _acks_to(sink: _Sink, src: int, comp: int, cmd: int, since: int) -> list[int]:
    return [m.result for m in sink.sent[since:] if m.get_type() == "COMMAND_ACK" and m.command == cmd
            and (m.target_system, m.target_component) == (src, comp)]


def test_hostile_messages_keep_the_daemon_consistent(tmp_path):
    h = Harness(tmp_path)

    @settings(FUZZ, max_examples=N_HOSTILE)
    @given(st.lists(hostile(), min_size=1, max_size=4))
    def case(msgs):
        for src, comp, msg in msgs:
            before_id = h.daemon.machine.status.survey_id
            mark = len(h.conn.sink.sent)
            h.feed_bytes(h.frame(src, comp, msg))
            ours = (msg.get_type() == "COMMAND_LONG" and msg.target_system == 1 and msg.target_component == 191
                    and msg.command in (MAV_CMD_SURVEY, MAV_CMD_SURVEY_CANCEL))
            if ours and src != 255:
                assert _acks_to(h.conn.sink, src, comp, msg.command, mark) == [mavlink.MAV_RESULT_DENIED]
                assert h.daemon.machine.status.survey_id == before_id
            elif ours:
                assert len(_acks_to(h.conn.sink, src, comp, msg.command, mark)) >= 1
        h.check()

    try:
        case()
        h.settle(50)
    finally:
        d = h.daemon
        h.close()
    assert h.cases >= N_HOSTILE
    assert d.refused.get("not a configured ground station", 0) > 0 and h.last_id > 0
    print(f"\nhostile messages: {h.cases} cases, surveys started {h.last_id}, refused {d.refused}")


def _valid_frames() -> list[bytes]:
    enc = mavlink.MAVLink(None, 255, 190)
    ap = mavlink.MAVLink(None, 1, 1)
    msgs = [(enc, mavlink.MAVLink_command_long_message(1, 191, MAV_CMD_SURVEY, 0, 3.0, 0, 0, 0, 0, 0, 0)),
            (enc, mavlink.MAVLink_command_long_message(1, 191, MAV_CMD_SURVEY_CANCEL, 0, 0, 0, 0, 0, 0, 0, 0)),
            (ap, mavlink.MAVLink_local_position_ned_message(1000, 1, 2, -20, 0, 0, 0)),
            (ap, mavlink.MAVLink_attitude_message(1000, 0, 0, 0.5, 0, 0, 0)),
            (ap, mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)),
            (ap, mavlink.MAVLink_timesync_message(0, 123456789)),
            (ap, mavlink.MAVLink_mission_request_message(1, 191, 3, 0)),
            (ap, mavlink.MAVLink_statustext_message(4, b"x" * 50, 0, 0))]
    return [bytes(m.pack(e)) for e, m in msgs]


VALID = _valid_frames()


@st.composite
def malformed(draw):
    how = draw(st.sampled_from(["random", "truncate", "flip", "length", "flags", "glue", "v1"]))
    if how == "random":
        return draw(st.binary(min_size=1, max_size=300))
    f = bytearray(draw(st.sampled_from(VALID)))
    if how == "truncate":
        return bytes(f[: draw(st.integers(1, len(f) - 1))])
    if how == "flip":
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, len(f) - 1))
            f[i] ^= draw(st.integers(1, 255))
        return bytes(f)
    if how == "length":
        f[1] = draw(u8)
        return bytes(f)
    if how == "flags":
        f[2] = draw(u8)
        return bytes(f)
    if how == "v1":
        f[0] = 0xFE
        return bytes(f)
    junk = draw(st.binary(max_size=40))
    return junk + bytes(f) + draw(st.binary(max_size=40)) + bytes(f[: len(f) // 2])


def test_malformed_frames_are_dropped_and_counted(tmp_path):
    h = Harness(tmp_path)

    @settings(FUZZ, max_examples=N_MALFORMED)
    @given(st.lists(malformed(), min_size=1, max_size=4))
    def case(chunks):
        for data in chunks:
            h.feed_bytes(data)
        h.check()

    try:
        case()
        # the parser recovers: a good frame after all that garbage is understood
        h.feed_bytes(b"\xfd\x09" + bytes(20))  # and a dangling partial header
        h.feed_bytes(bytes(300))
        got = h.feed_bytes(VALID[4])
    finally:
        link = h.link
        h.close()
    assert h.cases >= N_MALFORMED and link.bad_frames > N_MALFORMED // 2
    assert any(m.get_type() == "HEARTBEAT" for m in got)
    print(f"\nmalformed frames: {h.cases} cases, {link.bad_frames} bad frames dropped")


def _soak_input(rng: np.random.Generator, k: int) -> bytes:
    """Deterministic mixed garbage: random bytes, mutated frames, hostile commands, odometry floods."""
    r = k % 5
    if r == 0:
        return rng.bytes(int(rng.integers(1, 300)))
    f = bytearray(VALID[int(rng.integers(0, len(VALID)))])
    if r == 1:
        f[int(rng.integers(0, len(f)))] ^= int(rng.integers(1, 256))
        return bytes(f[: int(rng.integers(1, len(f) + 1))])
    if r == 2:
        src = int(rng.choice([255, 77, 250, 1]))
        m = mavlink.MAVLink_command_long_message(1, 191, int(rng.choice([MAV_CMD_SURVEY, MAV_CMD_SURVEY_CANCEL])), 0,
                                                 *struct.unpack("<7f", rng.bytes(28)))
        return bytes(m.pack(mavlink.MAVLink(None, src, 190)))
    ap = mavlink.MAVLink(None, 1, 1)
    t_ms = 1000 + 5 * k  # 200 Hz, increasing: the buffer must cap by count, not only by span
    if r == 3:
        return bytes(mavlink.MAVLink_attitude_message(t_ms, *struct.unpack("<3f", rng.bytes(12)), 0, 0, 0).pack(ap))
    return bytes(mavlink.MAVLink_local_position_ned_message(t_ms, *rng.normal(0, 3, 6).tolist()).pack(ap))


def test_soak_memory_stays_bounded(tmp_path):
    """2,000 mixed bad inputs under tracemalloc: growth over the last 1,500 stays small."""
    h = Harness(tmp_path)
    h.daemon.odometry.max_samples = 100  # a small cap, so the soak runs past it
    rng = np.random.default_rng(9)
    tracemalloc.start()
    try:
        samples = []
        for k in range(N_SOAK):
            h.feed_bytes(_soak_input(rng, k))
            h.check()
            if k in (N_SOAK // 4, N_SOAK - 1):
                samples.append(tracemalloc.get_traced_memory()[0])
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
        d = h.daemon
        h.close()
    growth = samples[1] - samples[0]
    print(f"\nsoak: {N_SOAK} bad inputs, traced memory growth {growth / 1e6:.3f} MB over the last "
          f"{N_SOAK - N_SOAK // 4}, peak {peak / 1e6:.2f} MB; odometry held {len(d.odometry)}")
    assert len(d.odometry) == 100  # capped by count (200 Hz stamps all fit in the 600 s span)
    assert growth < 1e6, f"memory grew {growth / 1e6:.2f} MB"


ITEMS = plan_to_items(MissionPlan(tuple(Waypoint(np.array([2.0 * i, 0.0, 20.0]), 3.0) for i in range(4)), "winch"),
                      (47.4, 8.5, 488.0))


@st.composite
def upload_reply(draw):
    """A reply 'from the autopilot' during an upload: mostly right ids, hostile content."""
    src = draw(st.sampled_from([(1, 1), (1, 1), (1, 1), (255, 190), (1, 2)]))
    kind = draw(st.sampled_from(["req", "req", "reqint", "ack", "count", "item"]))
    tgt, tcomp = draw(st.sampled_from([(1, 191), (1, 191), (1, 191), (0, 0), (2, 191), (1, 190)]))
    b = _Blob(draw(st.binary(min_size=48, max_size=48)), draw(SPECIAL), draw(st.integers(0, 6)))
    seq = draw(st.sampled_from([0, 1, 2, 3, 4, 5, -1]))
    seq = seq if seq >= 0 else b.u16()
    mtype = draw(st.sampled_from([0, 0, 0, 1, 255]))
    if kind == "req":
        return src, mavlink.MAVLink_mission_request_message(tgt, tcomp, seq, mtype)
    if kind == "reqint":
        return src, mavlink.MAVLink_mission_request_int_message(tgt, tcomp, seq, mtype)
    if kind == "ack":
        return src, mavlink.MAVLink_mission_ack_message(tgt, tcomp, draw(st.sampled_from([0, 0, 1, 4, 13, 15, 255])),
                                                        mtype)
    if kind == "count":
        return src, mavlink.MAVLink_mission_count_message(tgt, tcomp, draw(st.sampled_from([len(ITEMS), 0, 65535,
                                                                                            b.u16()])), mtype)
    return src, mavlink.MAVLink_mission_item_int_message(tgt, tcomp, seq, 3, 16, 0, 1, b.f(), b.f(), 0, 0,
                                                         b.i32(), b.i32(), b.f(), mtype)


def test_mission_upload_against_hostile_replies(tmp_path):
    h = Harness(tmp_path)
    client = MissionClient(h.link, item_timeout_s=0.002, retries=1)
    outcomes: dict[str, int] = {}

    @settings(FUZZ, max_examples=N_UPLOAD)
    @given(st.lists(upload_reply(), max_size=12))
    def case(replies):
        async def run():
            task = asyncio.ensure_future(client.upload_and_verify(ITEMS))
            await asyncio.sleep(0)
            for (src, comp), msg in replies:
                h.link._dispatch(h.conn.mav.parse_buffer(h.frame(src, comp, msg))[0], time.monotonic())
                await asyncio.sleep(0)
            return await asyncio.wait_for(task, 5.0)  # bounded: no hang whatever came in

        report = h.loop.run_until_complete(run())
        assert report.previous_mission in ("replaced", "kept", "cleared", "unknown")
        if report.ok:  # only possible when the whole mission was requested, accepted and read back
            assert report.verified and client.items_requested == len(ITEMS)
        else:
            assert report.error
        outcomes[report.previous_mission] = outcomes.get(report.previous_mission, 0) + 1
        assert not h.link._subs - {s for s in h.link._subs if s.types == frozenset({"COMMAND_LONG"})}, \
            "upload left a subscription behind"
        h.check()

    try:
        case()
    finally:
        h.close()
    assert h.cases >= N_UPLOAD and outcomes.get("kept", 0) > 0
    print(f"\nhostile upload replies: {h.cases} cases, outcomes {outcomes}")


async def test_garbage_over_a_real_socket_leaves_the_daemon_responsive(tmp_path):
    """~600 hostile datagrams at a udpin link, then a valid survey command is still answered."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    rng = np.random.default_rng(5)
    ap, gcs = mavlink.MAVLink(None, 1, 1), mavlink.MAVLink(None, 255, 190)
    cfg = Config.model_validate({"mission": {"survey_dir": str(tmp_path / "s")}, "capture": {"odometry_timeout_s": 0.2}})
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setblocking(False)
    try:
        async with MavlinkLink(f"udpin:127.0.0.1:{port}", stream_rate_hz=None) as link:
            daemon = SurveyDaemon(link, _NoCamera(), cfg)
            run = asyncio.create_task(daemon.run())
            dest = ("127.0.0.1", port)
            sock.sendto(bytes(mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(ap)), dest)
            await link.wait_autopilot(3.0)
            for k in range(600):
                f = bytearray(rng.choice(VALID))
                r = k % 4
                if r == 0:
                    data = rng.bytes(int(rng.integers(1, 280)))
                elif r == 1:
                    data = bytes(f[: int(rng.integers(1, len(f)))])
                elif r == 2:
                    f[int(rng.integers(0, len(f)))] ^= 0x5A
                    data = bytes(f)
                else:
                    m = mavlink.MAVLink_command_long_message(1, 191, MAV_CMD_SURVEY, 0, *struct.unpack(
                        "<7f", rng.bytes(28)))
                    data = bytes(m.pack(mavlink.MAVLink(None, int(rng.integers(1, 250)), 190)))
                sock.sendto(data, dest)
                if k % 50 == 0:
                    await asyncio.sleep(0.005)
            await asyncio.sleep(0.3)
            assert link._reader is not None and link._reader.is_alive() and not run.done()
            sock.sendto(bytes(mavlink.MAVLink_command_long_message(1, 191, MAV_CMD_SURVEY, 1, 2.0, 0, 0, 0, 0, 0, 0)
                              .pack(gcs)), dest)
            parser = mavlink.MAVLink(None)
            parser.robust_parsing = True
            result = None
            end = time.monotonic() + 3.0
            while result is None and time.monotonic() < end:
                try:
                    data = sock.recv(4096)
                except BlockingIOError:
                    await asyncio.sleep(0.02)
                    continue
                for m in parser.parse_buffer(data) or []:
                    if m.get_type() == "COMMAND_ACK" and m.target_system == 255 and m.command == MAV_CMD_SURVEY:
                        result = m.result
            assert result == mavlink.MAV_RESULT_ACCEPTED, result
            assert link.bad_frames > 100 and daemon.refused.get("not a configured ground station", 0) > 50
            assert link.handler_errors == 0
            run.cancel()
            await asyncio.gather(run, return_exceptions=True)
    finally:
        sock.close()
