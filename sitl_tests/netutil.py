"""Loopback helpers for the SITL tests: free UDP ports and a lossy/duplicating UDP proxy."""

from __future__ import annotations

import socket
import threading

from mission.sim.packet_fate import PacketFate

__all__ = ["free_udp_port", "LossyUdpProxy"]


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LossyUdpProxy:
    """Forwards datagrams between a client and ``upstream``, dropping/duplicating some.

    Clients send to ``port``; datagrams go to ``upstream`` and replies back to the latest client.
    ``drop`` and ``dup`` are probabilities per datagram and direction, decided by
    :class:`PacketFate` from the message and its occurrence, never from timing; ``cut`` drops
    everything while set (link loss).  ``lost`` lists ``(direction, message id, seq field)``
    of every MAVLink message dropped by the rule, so a test can assert what recovery it forced.
    """

    def __init__(self, upstream_port: int, drop: float = 0.0, dup: float = 0.0, seed: int = 1) -> None:
        self.upstream = ("127.0.0.1", upstream_port)
        self.cut = threading.Event()
        self._fate = PacketFate(drop, dup, seed)
        self.lost: list[tuple[str, int, int | None]] = []
        self._front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._front.bind(("127.0.0.1", 0))
        self.port = self._front.getsockname()[1]
        self._back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._back.bind(("127.0.0.1", 0))
        self._client: tuple[str, int] | None = None
        self._stop = threading.Event()
        self.dropped = self.duplicated = self.forwarded = 0
        self._threads = [threading.Thread(target=self._pump, args=(self._front, True), daemon=True),
                         threading.Thread(target=self._pump, args=(self._back, False), daemon=True)]

    def _pump(self, sock: socket.socket, from_client: bool) -> None:
        sock.settimeout(0.05)
        while not self._stop.is_set():
            try:
                data, addr = sock.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                return
            if from_client:
                self._client = addr
            dest_sock, dest = (self._back, self.upstream) if from_client else (self._front, self._client)
            if dest is None:
                continue
            if self.cut.is_set():
                self.dropped += 1
                continue
            direction = "up" if from_client else "down"
            copies = self._fate.copies(direction, data)
            if copies == 0:
                self.dropped += 1
                self.lost.append((direction, *_message_id_and_seq(data)))
                continue
            self.duplicated += copies - 1
            for _ in range(copies):
                try:
                    dest_sock.sendto(data, dest)
                except OSError:
                    pass
            self.forwarded += 1

    @property
    def drop(self) -> float:
        return self._fate.drop

    @drop.setter
    def drop(self, p: float) -> None:
        self._fate.drop = float(p)

    @property
    def dup(self) -> float:
        return self._fate.dup

    @dup.setter
    def dup(self, p: float) -> None:
        self._fate.dup = float(p)

    def lost_messages(self, direction: str, msgid: int) -> list[int | None]:
        """The seq fields of the ``msgid`` messages the rule dropped going ``direction`` ("up": to upstream)."""
        return [seq for d, m, seq in self.lost if d == direction and m == msgid]

    def __enter__(self) -> LossyUdpProxy:
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(1.0)
        self._front.close()
        self._back.close()


_SEQ_OFFSET = {39: 28, 40: 0, 51: 0, 73: 28}  # msg id -> byte offset of the uint16 seq in the payload


def _message_id_and_seq(data: bytes) -> tuple[int, int | None]:
    """(message id, the mission ``seq`` field or None) of a MAVLink 2 datagram."""
    if len(data) < 12 or data[0] != 0xFD:
        return -1, None
    n = data[1]
    msgid = int.from_bytes(data[7:10], "little")
    payload = data[10:10 + n] + bytes(64)  # MAVLink 2 trims trailing zero bytes
    off = _SEQ_OFFSET.get(msgid)
    return msgid, (int.from_bytes(payload[off:off + 2], "little") if off is not None else None)
