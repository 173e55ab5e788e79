"""One MAVLink link of the simulated autopilot, owned by ``async with``, with fault injection.

Reading never blocks the event loop: the link's socket is watched with ``loop.add_reader`` (UDP
and TCP), or polled every few milliseconds for other pymavlink transports (serial). Received
messages come out of :meth:`Endpoint.messages`, an async iterator. ``loss`` drops and ``dup``
duplicates each packet with that probability, in both directions — the faults a radio link or a
congested UDP path produces — decided per packet by :class:`PacketFate`, so that the same packets
are lost in every run whatever the timing.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
from collections.abc import AsyncIterator
from typing import Any

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402

from mission.sim.packet_fate import PacketFate  # noqa: E402
from perception.errors import LinkError  # noqa: E402

__all__ = ["Endpoint"]

log = logging.getLogger("dropzone.sim.link")


class Endpoint:
    """A pymavlink connection speaking as ``(system_id, component_id)``.

    ``name`` labels log lines; ``stats`` counts sent, received, dropped and duplicated packets.
    """

    def __init__(self, uri: str, name: str, system_id: int = 1, component_id: int = 1, loss: float = 0.0,
                 dup: float = 0.0, seed: int = 0) -> None:
        self.uri = uri
        self.name = name
        self.system_id = system_id
        self.component_id = component_id
        self.loss = float(loss)
        self.dup = float(dup)
        self._fate = PacketFate(self.loss, self.dup, seed)
        self._conn: Any = None
        self._queue: asyncio.Queue[Any] = asyncio.Queue(maxsize=10000)
        self._poll_task: asyncio.Task[None] | None = None
        self._fd: int | None = None
        self.stats = {"sent": 0, "received": 0, "dropped_tx": 0, "dropped_rx": 0, "dup_tx": 0, "dup_rx": 0}
        #: per-link stream table: message id -> interval (s); and the next due time (monotonic s)
        self.intervals_s: dict[int, float] = {}
        self.next_due_s: dict[int, float] = {}

    @property
    def mav(self) -> Any:
        """The pymavlink ``MAVLink`` encoder of this link (for ``*_encode`` message builders)."""
        return self._conn.mav

    async def __aenter__(self) -> Endpoint:
        try:
            self._conn = mavutil.mavlink_connection(
                self.uri, source_system=self.system_id, source_component=self.component_id,
                dialect="common", autoreconnect=True,
            )
        except Exception as exc:  # pymavlink raises bare socket/serial errors
            raise LinkError(f"sim link {self.name}: cannot open {self.uri!r}: {exc}") from exc
        self._conn.robust_parsing = True
        loop = asyncio.get_running_loop()
        port = getattr(self._conn, "port", None)
        fileno = getattr(port, "fileno", None)
        if fileno is not None and hasattr(port, "recv"):
            self._fd = fileno()
            loop.add_reader(self._fd, self._drain)
        else:
            self._poll_task = asyncio.create_task(self._poll(), name=f"sim-{self.name}-poll")
        log.info("sim link %s open on %s", self.name, self.uri)
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self._fd is not None:
            asyncio.get_running_loop().remove_reader(self._fd)
            self._fd = None
        if self._poll_task is not None:
            self._poll_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._poll_task
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def _drain(self) -> None:
        """Parse everything readable now into the queue (applying receive-side faults)."""
        while self._conn is not None:
            try:
                msg = self._conn.recv_msg()
            except (OSError, ConnectionError) as exc:
                log.debug("sim link %s read error: %s", self.name, exc)
                return
            if msg is None:
                return
            if msg.get_type() == "BAD_DATA":
                continue
            copies = self._fate.copies("rx", msg.get_msgbuf())
            if copies == 0:
                self.stats["dropped_rx"] += 1
                continue
            self.stats["dup_rx"] += copies - 1
            for _ in range(copies):
                self.stats["received"] += 1
                with contextlib.suppress(asyncio.QueueFull):
                    self._queue.put_nowait(msg)

    async def _poll(self) -> None:
        while True:
            self._drain()
            await asyncio.sleep(0.005)

    async def messages(self) -> AsyncIterator[Any]:
        """Received messages, in order, for as long as the link is open."""
        while True:
            yield await self._queue.get()

    def write_raw(self, buf: bytes) -> None:
        """Send an already-packed frame (routing keeps the originator's ids); subject to faults."""
        if self._conn is None:
            return
        copies = self._fate.copies("tx", buf)
        if copies == 0:
            self.stats["dropped_tx"] += 1
            return
        self.stats["dup_tx"] += copies - 1
        for _ in range(copies):
            try:
                self._conn.write(buf)
            except OSError as exc:  # peer not there yet (udp refused, tcp reconnecting)
                log.debug("sim link %s write error: %s", self.name, exc)
                return
            self.stats["sent"] += 1

    def send(self, msg: Any) -> None:
        """Pack ``msg`` as this link's ``(system_id, component_id)`` and send it."""
        if self._conn is None:
            return
        mav = self._conn.mav
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        self.write_raw(buf)

    @property
    def has_peer(self) -> bool:
        """False for a listening UDP link that has not heard anyone yet (it has nowhere to send)."""
        conn = self._conn
        if conn is None:
            return False
        if getattr(conn, "udp_server", False):  # pymavlink >= 2.4.4x keeps the set of clients heard
            return bool(getattr(conn, "clients", None)) or getattr(conn, "last_address", None) is not None
        return True
