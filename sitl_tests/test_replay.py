"""``dropzone replay`` of the recorded ArduPilot SITL logs onto a real UDP socket.

The listener is a raw socket (so it never falls behind and drops datagrams) whose frames are
parsed with pymavlink afterwards; README facts of ``shared/data/sitl`` are the expected values.
"""

from __future__ import annotations

import asyncio
import os
import socket
import threading
import time
from collections import Counter

import numpy as np
import pytest
from scipy.stats import theilslopes

os.environ["MAVLINK20"] = "1"

from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from mission.cli import main as dropzone  # noqa: E402
from mission.sim.replay import read_records, replay_tlog  # noqa: E402
from mission.tlog import read_tlog  # noqa: E402
from perception.geometry import enu_from_ned  # noqa: E402
from sitl_tests.sim_fixture import SITL_DATA  # noqa: E402

pytestmark = pytest.mark.sitl

SURVEY_COUNTS = {
    "ATTITUDE": 3909, "AUTOPILOT_VERSION": 1, "BATTERY_STATUS": 156, "COMMAND_ACK": 13, "COMMAND_LONG": 1,
    "GLOBAL_POSITION_INT": 3909, "GPS_GLOBAL_ORIGIN": 141, "HEARTBEAT": 319, "HOME_POSITION": 141,
    "LOCAL_POSITION_NED": 2929, "MISSION_ACK": 1, "MISSION_ITEM_REACHED": 5, "MISSION_REQUEST": 6,
    "PARAM_VALUE": 41, "STATUSTEXT": 39, "SYS_STATUS": 156, "TIMESYNC": 15,
}


class RawListener:
    """Receives every datagram sent to ``port`` with its monotonic arrival time, on a thread."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.packets: list[tuple[float, bytes]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65535)
            except TimeoutError:
                continue
            self.packets.append((time.monotonic(), data))

    def __enter__(self) -> RawListener:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        time.sleep(0.2)
        self._stop.set()
        self._thread.join(2)
        self.sock.close()

    def messages(self) -> list[tuple[float, object]]:
        mav = mavlink.MAVLink(None)
        mav.robust_parsing = True
        out = []
        for t, data in self.packets:
            for m in mav.parse_buffer(data) or []:
                if m.get_type() != "BAD_DATA":
                    out.append((t, m))
        return out


@pytest.fixture
def sitl_data():
    if not (SITL_DATA / "survey_flight.tlog").is_file():
        pytest.skip(f"SITL logs not found at {SITL_DATA}")
    return SITL_DATA


def test_survey_log_replays_every_frame_with_its_timing(sitl_data):
    rate = 30.0
    path = sitl_data / "survey_flight.tlog"
    records = read_records(path)
    with RawListener() as rx:
        stats = asyncio.run(replay_tlog(path, f"udpout:127.0.0.1:{rx.port}", rate=rate))
    assert stats.messages == 11782 and stats.span_s == pytest.approx(157.95, abs=0.01)
    assert stats.counts == SURVEY_COUNTS
    # every frame arrives, in order, byte for byte (ids, sequence numbers and all)
    assert [d for _, d in rx.packets] == [r.raw for r in records]
    msgs = rx.messages()
    assert Counter(m.get_type() for _, m in msgs) == SURVEY_COUNTS
    # timing: arrival = t0 + (t_log - t_first) / rate, within a few milliseconds
    t_log = np.array([r.t_s for r in records]) - records[0].t_s
    t_rx = np.array([t for t, _ in rx.packets])
    slope, icpt = np.polyfit(t_log, t_rx, 1)
    # 2 % slower was seen beside two busy loops (11782 messages in 5.3 s); a replay without pacing
    # or at another rate is far outside 3 %
    assert slope == pytest.approx(1.0 / rate, rel=0.03)
    # lateness against the schedule, from the least delayed messages: unloaded 99 % within 1 ms; beside
    # two busy loops a stall of sender or receiver delayed a whole stretch (median 58 ms off the fit),
    # so the bounds are loose; a replay without pacing sends 5.3 s of log at once (median ~2.6 s)
    late = t_rx - t_log / rate
    late -= np.percentile(late, 1)
    assert np.median(late) < 0.15 and np.percentile(late, 90) < 0.3
    assert stats.wall_s == pytest.approx(stats.span_s / rate, rel=0.05)
    # the recorded structure survives: LOCAL_POSITION_NED starts only once the EKF uses GPS (t = 40.56 s)
    first_lpn = next(t for t, m in msgs if m.get_type() == "LOCAL_POSITION_NED")
    assert (first_lpn - icpt) / slope == pytest.approx(40.56, abs=0.3)  # arrival mapped back onto the log clock
    lpn = [m for _, m in msgs if m.get_type() == "LOCAL_POSITION_NED"]
    rate_hz = (len(lpn) - 1) / ((lpn[-1].time_boot_ms - lpn[0].time_boot_ms) * 1e-3)
    assert rate_hz == pytest.approx(25.0, rel=0.01)  # the recorded 25 Hz stream, on the autopilot clock
    reached = [m.seq for _, m in msgs if m.get_type() == "MISSION_ITEM_REACHED"]
    assert reached == [1, 2, 3, 4, 1]  # including ArduPilot's spurious reached 1 after disarm


def test_hover_log_through_the_cli_gives_enu_odometry(sitl_data):
    rate = 20.0  # ~6.5 s: fast enough for CI, slow enough that a loaded receiver drops nothing
    path = sitl_data / "hover_only.tlog"
    records = read_records(path)
    with RawListener() as rx:
        code = dropzone(["-q", "replay", str(path), "--connect", f"udpout:127.0.0.1:{rx.port}", "--rate", str(rate)])
    assert code == 0
    assert len(rx.packets) == 9579 == len(records)
    msgs = rx.messages()
    t_first = records[0].t_s
    t_log = {id(m): r.t_s - t_first for (_, m), r in zip(msgs, records, strict=True)}
    lpn = [(t_rx, m) for t_rx, m in msgs if m.get_type() == "LOCAL_POSITION_NED"]
    assert len(lpn) == 2260
    ned = np.array([[m.x, m.y, m.z] for _, m in lpn])
    enu = enu_from_ned(ned)
    t = np.array([t_log[id(m)] for _, m in lpn])
    hover = (t > 60.0) & (t < 95.0)
    # README: the 40 s hover at NED x 0.02..0.03, y -0.04..-0.02, z -19.97..-19.95 -> ENU (y, x, -z)
    assert enu[hover, 0].min() >= -0.045 and enu[hover, 0].max() <= -0.015
    assert enu[hover, 1].min() >= 0.015 and enu[hover, 1].max() <= 0.035
    assert enu[hover, 2].min() >= 19.94 and enu[hover, 2].max() <= 19.98
    # a hover: 20 m of climb but centimetres of horizontal motion, so metric scale is unobservable
    assert np.ptp(enu[:, 2]) > 19.0 and np.ptp(enu[:, 0]) < 0.1 and np.ptp(enu[:, 1]) < 0.1
    # the same numbers as mission.tlog's offline reader (same ENU convention, same log clock)
    odo = read_tlog(path).odometry
    idx = np.searchsorted(odo.t, t + t_first)
    ok = (idx < len(odo.t)) & np.isclose(odo.t[np.minimum(idx, len(odo.t) - 1)], t + t_first, atol=1e-6)
    assert ok.mean() > 0.95
    np.testing.assert_allclose(odo.position_enu_m[idx[ok]], enu[ok], atol=1e-6)
    # time mapping: the autopilot clock in the replayed stream advances `rate` times faster than arrival
    t_rx = np.array([t_rx for t_rx, _ in lpn])
    boot_s = np.array([m.time_boot_ms for _, m in lpn]) * 1e-3
    # Theil-Sen, not least squares: a stall of sender or receiver beside busy loops (943 ms late, then a
    # burst to catch up) tilted the least-squares slope to 21.0; the median of pairwise slopes ignores it
    slope = theilslopes(boot_s, t_rx)[0]
    assert slope == pytest.approx(rate, rel=0.03)  # arrival times carry the receiver's scheduling jitter
