"""The seeded loss rule decides from the message and its occurrence, never from timing."""

from __future__ import annotations

import pytest

from mission.mavlink_env import mavlink2 as mavlink
from mission.sim.packet_fate import PacketFate, mavlink_message_key

MAV = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)


def _item(seq: int) -> bytes:
    MAV.seq = (MAV.seq + 1) % 256  # as sending does: every packet gets the next sequence byte
    return bytes(MAV.mission_request_int_encode(1, 1, seq, 0).pack(MAV))


def test_the_sequence_byte_does_not_change_the_message_key():
    a, b = _item(3), _item(3)  # packed twice: the MAVLink seq byte differs
    assert a != b and mavlink_message_key(a) == mavlink_message_key(b)
    assert mavlink_message_key(_item(3)) != mavlink_message_key(_item(4))


def test_same_messages_same_fates_whatever_is_interleaved():
    first, second = PacketFate(0.3, 0.2, seed=7), PacketFate(0.3, 0.2, seed=7)
    mission = [_item(k) for k in range(40)] + [_item(k) for k in range(40)]  # each sent twice
    noise = [bytes(MAV.heartbeat_encode(6, 8, 0, k, 0).pack(MAV)) for k in range(200)]
    fates_a = [first.copies("up", m) for m in mission]
    fates_b = []
    for k, m in enumerate(mission):  # the second link also carries telemetry in between
        for n in noise[k % 5::40]:
            second.copies("up", n)
        fates_b.append(second.copies("up", m))
    assert fates_a == fates_b
    assert 0 in fates_a and 2 in fates_a and 1 in fates_a
    assert fates_a[:40] != fates_a[40:]  # a retransmission gets a fate of its own


def test_direction_and_seed_matter_and_rates_are_close():
    f = PacketFate(0.2, 0.1, seed=1)
    n = 4000
    fates = [f.copies("down", bytes(MAV.heartbeat_encode(6, 8, 0, k % 256, k // 256).pack(MAV))) for k in range(n)]
    assert abs(fates.count(0) / n - 0.2) < 0.03
    assert abs(fates.count(2) / n - 0.8 * 0.1) < 0.03
    g, h = PacketFate(0.5, 0.0, seed=1), PacketFate(0.5, 0.0, seed=2)
    msgs = [_item(k) for k in range(64)]
    assert [g.copies("up", m) for m in msgs] != [h.copies("up", m) for m in msgs]
    assert [g.copies("up", m) for m in msgs] != [g.copies("down", m) for m in msgs]


def test_no_faults_and_bad_probabilities():
    assert PacketFate().copies("up", b"anything") == 1
    with pytest.raises(ValueError):
        PacketFate(1.5, 0.0)
