"""The MQTT front end of the daemon: commands in, status / result / zones out (aiomqtt 2.x).

:func:`run_bridge` is what ``dropzone run --mqtt URL`` runs inside the daemon's TaskGroup.  The
bridge subscribes to exactly ``dropzone/<vehicle>/cmd/survey``, ``.../cmd/cancel`` and
``.../cmd/reject`` (commands for another vehicle never reach it), validates each payload
(:mod:`mission.mqtt_protocol`) and calls the same :class:`~mission.daemon.SurveyDaemon` API as the
MAVLink path (``submit``, ``cancel``, ``reject``), so both paths share one state machine: a survey
started over MAVLink shows on MQTT ``status`` and one started over MQTT is narrated to the ground
station by STATUSTEXT.  A reject is answered twice on ``cmd/reply``: at once (accepted or the
refusal), then with ``done: true`` once the new mission is verified or the re-decision failed; every
step of it (whoever rejected) is published on ``status`` with a ``redecision`` object.

Connection: one ``aiomqtt.Client`` per session owned by ``async with``, clean session (commands
sent while the daemon was away are *not* replayed), Last-Will = retained ``status``
``{"state": "OFFLINE", "online": false}`` — the same retained topic as the live status, so a
dashboard reads one topic for "what is the vehicle doing"; a clean shutdown publishes the same
message itself.  Retained commands are refused (a stale retained survey command would otherwise
start a survey on every reconnect).  Lost connections are retried with exponential backoff and
jitter; the bridge is one task on the daemon's event loop and aiomqtt connects in an executor
thread, so MAVLink heartbeats, telemetry and commands keep flowing while the broker is away.
Messages produced meanwhile wait in an :class:`~mission.mqtt_protocol.Outbox` (newest per
retained topic) and go out on reconnect.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import random
import socket
import ssl
import threading
import time
from collections import OrderedDict, deque
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import aiomqtt

from mission.mqtt_protocol import (
    Backoff,
    BrokerSettings,
    CommandError,
    Outbox,
    Publication,
    Topics,
    encode,
    offline_payload,
    parse_broker_url,
    parse_cancel_command,
    parse_reject_command,
    parse_survey_command,
    redecision_payload,
    reply_payload,
    result_payload,
    status_payload,
    survey_request,
    zones_from_report,
)
from mission.state_machine import SurveyState, SurveyStatus
from perception.config import MqttConfig
from perception.errors import ConfigError, InputError

if TYPE_CHECKING:
    from mission.daemon import SurveyDaemon

__all__ = ["MqttBridge", "BridgeEvent", "run_bridge", "tls_context", "check_config"]

log = logging.getLogger("dropzone.mqtt")

#: Largest zones.geojson the bridge forwards from the output directory (bytes).
MAX_ZONES_FILE_BYTES = 1 << 20


@dataclass(frozen=True)
class BridgeEvent:
    """A connection event: ``kind`` "connected", "disconnected" or "connect_failed"; monotonic ``t``."""

    kind: str
    t: float
    detail: str = ""


def tls_context(settings: BrokerSettings) -> ssl.SSLContext | None:
    """Verifying TLS context for ``mqtts://`` (None for ``mqtt://``); ConfigError naming a bad file."""
    if not settings.tls:
        return None
    try:
        ctx = ssl.create_default_context(cafile=str(settings.ca_file) if settings.ca_file else None)
    except (OSError, ssl.SSLError) as exc:
        raise ConfigError(f"MQTT ca_file {settings.ca_file}: {exc}") from exc
    if settings.cert_file:
        try:
            ctx.load_cert_chain(str(settings.cert_file), str(settings.key_file) if settings.key_file else None)
        except (OSError, ssl.SSLError) as exc:
            raise ConfigError(f"MQTT cert_file {settings.cert_file} / key_file {settings.key_file}: {exc}") from exc
    return ctx


def check_config(cfg: MqttConfig) -> BrokerSettings:
    """The broker settings of ``cfg``, or ConfigError (bad URL, TLS files) — call before serving."""
    if not cfg.url:
        raise ConfigError("mission.mqtt.url is not set (give --mqtt mqtt://host:port)")
    settings = parse_broker_url(cfg.url, cfg.ca_file, cfg.cert_file, cfg.key_file)
    tls_context(settings)
    if settings.password and not settings.tls and settings.host not in ("127.0.0.1", "localhost", "::1"):
        log.warning("MQTT password for %s is sent in clear text; use mqtts:// off the vehicle", settings.redacted)
    return settings


class MqttBridge:
    """Connects ``daemon`` to a broker until cancelled; observable through ``events``/``connected``."""

    def __init__(
        self,
        daemon: SurveyDaemon,
        config: MqttConfig | None = None,
        *,
        vehicle_id: str | None = None,
        rng: random.Random | None = None,
    ) -> None:
        self.daemon = daemon
        self.cfg = config or daemon.config.mission.mqtt
        self.settings = check_config(self.cfg)
        self._tls = tls_context(self.settings)
        self.topics = Topics.for_vehicle(vehicle_id or daemon.cfg.vehicle_id)
        self.backoff = Backoff(min(self.cfg.reconnect_initial_s, self.cfg.reconnect_max_s), self.cfg.reconnect_max_s)
        self.outbox = Outbox()
        self.events: deque[BridgeEvent] = deque(maxlen=256)
        self.connected = False
        self.counters = {"accepted": 0, "refused": 0, "invalid": 0, "ignored": 0, "published": 0}
        self._rng = rng or random.Random()
        self._wake = asyncio.Event()
        self._last_progress_t = 0.0
        self._recent: OrderedDict[str, int] = OrderedDict()  # request_id -> survey id (idempotency)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread = 0

    # ------------------------------------------------------------------ the connection

    def _client(self) -> aiomqtt.Client:
        s, t = self.settings, self.topics
        return aiomqtt.Client(
            s.host, s.port, username=s.username, password=s.password,
            identifier=f"dropzone-{t.vehicle}", clean_session=True, keepalive=self.cfg.keepalive_s,
            will=aiomqtt.Will(t.status, encode(offline_payload(t.vehicle)), qos=1, retain=True),
            tls_context=self._tls, timeout=10.0, max_queued_incoming_messages=64,
            # No Nagle: a small status/reply would otherwise wait ~40 ms for the broker's delayed ACK.
            socket_options=[(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)],
            logger=logging.getLogger("dropzone.mqtt.client"))

    def _event(self, kind: str, detail: str = "") -> None:
        self.events.append(BridgeEvent(kind, time.monotonic(), detail))

    async def run(self) -> None:
        """Serve until cancelled: connect, serve the session, back off and reconnect on loss."""
        self._loop, self._loop_thread = asyncio.get_running_loop(), threading.get_ident()
        remove = self.daemon.machine.add_listener(self)
        remove_redecision = self.daemon.add_redecision_listener(self.on_redecision)
        attempt = 0
        try:
            while True:
                try:
                    async with self._client() as client:
                        attempt = 0
                        self.connected = True
                        self._event("connected", self.settings.redacted)
                        log.info("MQTT connected to %s as vehicle %s", self.settings.redacted, self.topics.vehicle)
                        try:
                            await self._session(client)
                        except asyncio.CancelledError:
                            await self._say_offline(client)
                            raise
                except* aiomqtt.MqttError as eg:
                    reason = "; ".join(str(e) for e in eg.exceptions)[:200]
                    if self.connected:
                        self._event("disconnected", reason)
                        log.warning("MQTT connection to %s lost: %s", self.settings.redacted, reason)
                    else:
                        self._event("connect_failed", reason)
                        level = logging.ERROR if "authori" in reason.lower() else logging.WARNING
                        log.log(level, "MQTT connect to %s failed: %s", self.settings.redacted, reason)
                except* Exception:  # a bridge bug must not take down the daemon (and its MAVLink side)
                    self._event("disconnected" if self.connected else "connect_failed", "internal error")
                    log.exception("MQTT bridge session crashed; reconnecting")
                finally:
                    self.connected = False
                delay = self.backoff.delay(attempt, self._rng.random())
                attempt += 1
                await asyncio.sleep(delay)
        finally:
            remove()
            remove_redecision()

    async def _say_offline(self, client: aiomqtt.Client) -> None:
        """Clean shutdown: the broker sends no Last-Will on DISCONNECT, so say OFFLINE ourselves."""
        with contextlib.suppress(aiomqtt.MqttError, TimeoutError):
            async with asyncio.timeout(1.0):
                await client.publish(self.topics.status, encode(offline_payload(self.topics.vehicle)), qos=1,
                                     retain=True)

    async def _session(self, client: aiomqtt.Client) -> None:
        await client.subscribe([(topic, 1) for topic in self.topics.commands])
        self.outbox.compact()
        self._put(self._status_pub(self.daemon.machine.status, "transition"))  # replaces a Last-Will OFFLINE
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self._receive(client), name="mqtt-receive")
            tg.create_task(self._publish_loop(client), name="mqtt-publish")

    async def _publish_loop(self, client: aiomqtt.Client) -> None:
        period = self.cfg.status_period_s
        while True:
            self._wake.clear()
            pub = self.outbox.peek()
            if pub is None:
                await self._wake.wait()
                continue
            if pub.kind == "progress":
                wait_s = self._last_progress_t + period - time.monotonic()
                if wait_s > 0:
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(self._wake.wait(), wait_s)
                    continue
                self._last_progress_t = time.monotonic()
            await client.publish(pub.topic, pub.payload, qos=pub.qos, retain=pub.retain)
            self.outbox.done(pub)
            self.counters["published"] += 1

    async def _receive(self, client: aiomqtt.Client) -> None:
        async for message in client.messages:
            try:
                self.handle(str(message.topic), message.payload, bool(message.retain))
            except Exception:  # a bug here must not take the link down
                log.exception("MQTT command on %s crashed the handler", message.topic)

    # ------------------------------------------------------------------ commands

    def handle(self, topic: str, payload: Any, retained: bool = False) -> None:
        """One incoming message: validate, act through the daemon, queue the reply on ``cmd/reply``."""
        t = self.topics
        if topic not in t.commands:
            self.counters["ignored"] += 1
            log.debug("MQTT message on %s ignored (not a command topic of %s)", topic, t.vehicle)
            return
        command = {t.cmd_survey: "survey", t.cmd_cancel: "cancel", t.cmd_reject: "reject"}[topic]
        if retained:
            self._refuse(command, "retained commands are ignored; publish commands with retain=false")
            return
        max_bytes = self.cfg.max_payload_bytes
        try:
            if command == "survey":
                self._on_survey(parse_survey_command(payload, max_bytes))
            elif command == "reject":
                self._on_reject(parse_reject_command(payload, max_bytes))
            else:
                cmd = parse_cancel_command(payload, max_bytes)
                ok = self.daemon.cancel(cmd.reason or "cancelled over MQTT")
                self._reply("cancel", ok, survey_id=self.daemon.machine.status.survey_id or None,
                            error=None if ok else "no survey running", request_id=cmd.request_id)
        except CommandError as exc:
            self.counters["invalid"] += 1
            log.warning("MQTT %s command refused: %s", command, exc)
            self._refuse(command, str(exc))

    def _on_survey(self, cmd: Any) -> None:
        rid = cmd.request_id
        if rid is not None and rid in self._recent:
            sid = self._recent[rid]
            self._reply("survey", True, survey_id=sid, request_id=rid, duplicate=True)
            return
        try:
            request = survey_request(cmd)
        except InputError as exc:
            self._refuse("survey", str(exc), rid)
            return
        res = self.daemon.submit(request)
        if not res.accepted:
            self.counters["refused"] += 1
            self._reply("survey", False, survey_id=res.survey_id or None, request_id=rid,
                        error=res.reason if res.reason != "busy" else f"busy with survey {res.survey_id}")
            return
        self.counters["accepted"] += 1
        if rid is not None:
            self._recent[rid] = res.survey_id
            while len(self._recent) > 64:
                self._recent.popitem(last=False)
        log.info("MQTT survey %d accepted (%s)", res.survey_id, request.requester)
        self._reply("survey", True, survey_id=res.survey_id, request_id=rid)

    def _on_reject(self, cmd: Any) -> None:
        rid = cmd.request_id

        def done(ev: Any) -> None:
            self._reply("reject", ev.ok, request_id=rid, done=True, zone_rank=ev.zone_rank,
                        rejected_rank=ev.rejected_rank, error=None if ev.ok else ev.text)

        verdict = self.daemon.reject(cmd.rank, cmd.reason, by=f"mqtt:{rid or '-'}", on_done=done)
        self.counters["accepted" if verdict.accepted else "refused"] += 1
        if not verdict.accepted:
            self._reply("reject", False, request_id=rid, error=verdict.reason, rejected_rank=verdict.rank or None)
        elif not verdict.done:
            self._reply("reject", True, request_id=rid, done=False, rejected_rank=verdict.rank)

    def on_redecision(self, ev: Any) -> None:
        """A re-decision step (any front end's, or onboard) → the retained ``status``."""
        if self._loop is not None and threading.get_ident() != self._loop_thread:
            self._loop.call_soon_threadsafe(self.on_redecision, ev)
            return
        body = redecision_payload(self.daemon.machine.status, asdict(ev), self.topics.vehicle)
        self._put(Publication(self.topics.status, encode(body), 1, True, "transition"))

    def _refuse(self, command: str, error: str, request_id: str | None = None) -> None:
        self._reply(command, False, error=error, request_id=request_id)

    def _reply(self, command: str, accepted: bool, **kw: Any) -> None:
        body = reply_payload(self.topics.vehicle, command, accepted, **kw)
        self._put(Publication(self.topics.cmd_reply, encode(body), 1, False, "reply"))

    # ------------------------------------------------------------------ state machine listener

    def _put(self, pub: Publication) -> None:
        self.outbox.put(pub)
        self._wake.set()

    def _status_pub(self, status: SurveyStatus, kind: str) -> Publication:
        return Publication(self.topics.status, encode(status_payload(status, self.topics.vehicle)), 1, True, kind)

    def on_status(self, status: SurveyStatus, previous: SurveyState) -> None:
        """Every transition and progress update → ``status``; an end → ``zones`` and ``result`` first."""
        if self._loop is not None and threading.get_ident() != self._loop_thread:
            self._loop.call_soon_threadsafe(self.on_status, status, previous)  # keep the outbox loop-only
            return
        transition = status.state != previous
        if transition and status.state in (SurveyState.DONE, SurveyState.FAILED):
            report = self._report_of(status)
            zones = self._zones_of(status, report)
            if zones is not None:
                self._put(Publication(self.topics.zones, encode(zones), 1, True, "result"))
            body = result_payload(status, report, self.topics.vehicle)
            self._put(Publication(self.topics.result, encode(body), 1, True, "result"))
        self._put(self._status_pub(status, "transition" if transition else "progress"))

    def _report_of(self, status: SurveyStatus) -> dict[str, Any] | None:
        """report.json of this survey: the daemon's last pipeline result when it belongs to it."""
        res = self.daemon.last_result
        out = status.result.get("out")
        if res is None or out is None or Path(res.out_dir) != Path(out):
            return None
        return res.report if isinstance(res.report, dict) else None

    def _zones_of(self, status: SurveyStatus, report: dict[str, Any] | None) -> Any:
        """The pipeline's zones.geojson (parsed, so nothing unvalidated is forwarded) or one from report."""
        if report is None:
            return None
        path = Path(status.result.get("out", "")) / "zones.geojson"
        try:
            if path.is_file() and path.stat().st_size <= MAX_ZONES_FILE_BYTES:
                data = json.loads(path.read_text(encoding="utf-8"))
                if isinstance(data, dict) and data.get("type") == "FeatureCollection":
                    return data
        except (OSError, ValueError) as exc:
            log.warning("zones.geojson of survey %d unreadable: %s", status.survey_id, exc)
        return zones_from_report(report)


async def run_bridge(daemon: SurveyDaemon) -> None:
    """Front end for :class:`~mission.daemon.SurveyDaemon`: the bridge configured in ``mission.mqtt``."""
    await MqttBridge(daemon).run()
