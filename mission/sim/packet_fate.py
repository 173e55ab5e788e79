"""Seeded packet loss and duplication that does not depend on timing.

A lossy link in a test must lose the same packets in every run, or a loaded machine changes
what the test exercises.  :class:`PacketFate` decides each packet from a hash of the seed, the
direction, the MAVLink message (ids, message id, payload; not the sequence byte, which counts
every packet sent) and how many times that same message was seen before: the first copy of
MISSION_ITEM_INT seq 7 is dropped (or not) in every run, and its retransmission gets a fate of
its own.  Only how many copies of a message exist can depend on timing, never which are lost.
"""

from __future__ import annotations

import hashlib
import threading
from collections import Counter

__all__ = ["PacketFate", "mavlink_message_key"]


def mavlink_message_key(data: bytes) -> bytes:
    """What identifies a MAVLink 1/2 frame's message: ids, message id and payload, without the seq byte."""
    if len(data) >= 12 and data[0] == 0xFD:  # v2: stx len incompat compat seq sys comp msgid[3] payload
        n = data[1]
        return data[5:10 + n]
    if len(data) >= 8 and data[0] == 0xFE:  # v1: stx len seq sys comp msgid payload
        n = data[1]
        return data[3:6 + n]
    return data


class PacketFate:
    """Decides how many copies of a packet to deliver: 0 (lost), 1, or 2 (duplicated).

    ``drop`` and ``dup`` are the probabilities per packet; the decision is a pure function of
    ``(seed, direction, message, occurrence)``.  Thread-safe: directions may be pumped by
    different threads.
    """

    def __init__(self, drop: float = 0.0, dup: float = 0.0, seed: int = 0) -> None:
        if not (0.0 <= drop <= 1.0 and 0.0 <= dup <= 1.0):
            raise ValueError(f"drop and dup must be probabilities, got {drop}, {dup}")
        self.drop, self.dup, self.seed = float(drop), float(dup), int(seed)
        self._seen: Counter[bytes] = Counter()
        self._lock = threading.Lock()

    def copies(self, direction: str, data: bytes) -> int:
        if self.drop == 0.0 and self.dup == 0.0:
            return 1
        key = hashlib.blake2b(direction.encode() + b"|" + mavlink_message_key(data), digest_size=16).digest()
        with self._lock:
            n = self._seen[key]
            self._seen[key] = n + 1
        h = hashlib.blake2b(key + n.to_bytes(4, "little"), digest_size=8,
                            key=self.seed.to_bytes(8, "little", signed=True)).digest()
        u_drop = int.from_bytes(h[:4], "little") / 2**32
        u_dup = int.from_bytes(h[4:], "little") / 2**32
        if u_drop < self.drop:
            return 0
        return 2 if u_dup < self.dup else 1
