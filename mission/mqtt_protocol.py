"""The MQTT side of the ground-station protocol, pure: topics, command schemas, payloads, backoff.

Topics live under ``dropzone/<vehicle>/`` (DESIGN.md, "Ground-station protocol"):

=================  =========  ======  ==================================================================
topic              direction  QoS/R   payload (JSON, UTF-8)
=================  =========  ======  ==================================================================
``cmd/survey``     in         1       :class:`SurveyCommand` ``{duration_s, max_frames, upload, auto_start,
                                      request_id}``
``cmd/cancel``     in         1       empty, or :class:`CancelCommand` ``{request_id, reason}``
``cmd/reject``     in         1       empty, or :class:`RejectCommand` ``{rank, request_id, reason}``: reject a
                                      zone of the mission being flown (rank 0 = the one approached)
``cmd/reply``      out        1       ``{vehicle, command, accepted, survey_id, error, request_id, ...}``
``status``         out        1, R    :func:`status_payload` — also the Last-Will ``{"state": "OFFLINE",
                                      "online": false}``; a re-decision step adds ``redecision``
                                      (:func:`redecision_payload`)
``result``         out        1, R    :func:`result_payload` — the report summary of the last survey
``zones``          out        1, R    GeoJSON FeatureCollection of the last survey's zones
=================  =========  ======  ==================================================================

Payloads are parsed as data only (``json`` + a strict pydantic schema; nothing is evaluated),
size-limited before decoding, and every number is range-checked.  No asyncio and no sockets here:
:mod:`mission.mqtt_bridge` does the I/O.
"""

from __future__ import annotations

import json
import math
import re
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar
from urllib.parse import unquote, urlsplit

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from mission.state_machine import MAX_DURATION_S, MAX_FRAMES, SurveyRequest, SurveyState, SurveyStatus
from perception.errors import ConfigError, InputError

__all__ = [
    "TOPIC_ROOT",
    "OFFLINE_STATE",
    "Topics",
    "BrokerSettings",
    "parse_broker_url",
    "CommandError",
    "SurveyCommand",
    "CancelCommand",
    "RejectCommand",
    "parse_reject_command",
    "redecision_payload",
    "parse_survey_command",
    "parse_cancel_command",
    "survey_request",
    "status_payload",
    "offline_payload",
    "reply_payload",
    "result_payload",
    "trajectory_summary",
    "zones_from_report",
    "encode",
    "Backoff",
    "Publication",
    "Outbox",
]

TOPIC_ROOT = "dropzone"
#: ``state`` of the retained status while the daemon is not connected (the Last-Will).
OFFLINE_STATE = "OFFLINE"
_VEHICLE_RE = re.compile(r"^[A-Za-z0-9_-]{1,32}$")  # as MissionConfig.vehicle_id: no '/', '+', '#'
_REQUEST_ID_RE = r"^[A-Za-z0-9_.:-]{1,64}$"


@dataclass(frozen=True)
class Topics:
    """The topic names of one vehicle (``dropzone/<vehicle>/...``)."""

    vehicle: str
    cmd_survey: str
    cmd_cancel: str
    cmd_reject: str
    cmd_reply: str
    status: str
    result: str
    zones: str

    @classmethod
    def for_vehicle(cls, vehicle: str) -> Topics:
        if not isinstance(vehicle, str) or not _VEHICLE_RE.match(vehicle):
            raise ConfigError(f"MQTT vehicle id must match {_VEHICLE_RE.pattern} (no topic wildcards), got {vehicle!r}")
        b = f"{TOPIC_ROOT}/{vehicle}"
        return cls(vehicle, f"{b}/cmd/survey", f"{b}/cmd/cancel", f"{b}/cmd/reject", f"{b}/cmd/reply", f"{b}/status",
                   f"{b}/result", f"{b}/zones")

    @property
    def commands(self) -> tuple[str, str, str]:
        """The topics the daemon subscribes to (exact names, no wildcard: other vehicles never reach it)."""
        return (self.cmd_survey, self.cmd_cancel, self.cmd_reject)


# ---------------------------------------------------------------------------------------------- broker URL


@dataclass(frozen=True)
class BrokerSettings:
    """Where and how to connect: ``mqtt://[user[:pass]@]host[:port]`` or ``mqtts://`` (TLS)."""

    host: str
    port: int
    username: str | None = None
    password: str | None = None  # never in repr (see __repr__)
    tls: bool = False
    ca_file: Path | None = None
    cert_file: Path | None = None
    key_file: Path | None = None

    @property
    def redacted(self) -> str:
        """The URL without the password (for logs)."""
        user = f"{self.username}:***@" if self.username and self.password else (
            f"{self.username}@" if self.username else "")
        return f"{'mqtts' if self.tls else 'mqtt'}://{user}{self.host}:{self.port}"

    def __repr__(self) -> str:  # never print the password
        return f"BrokerSettings({self.redacted!r}, ca_file={self.ca_file}, cert_file={self.cert_file})"


def parse_broker_url(url: str, ca_file: Path | None = None, cert_file: Path | None = None,
                     key_file: Path | None = None) -> BrokerSettings:
    """:class:`BrokerSettings` from a broker URL (``ConfigError`` naming the bad part).

    ``mqtt://`` defaults to port 1883 and refuses TLS files; ``mqtts://`` defaults to 8883 and
    verifies the broker against ``ca_file`` (the system store when None); ``cert_file`` +
    ``key_file`` give a client certificate.  User and password are percent-decoded.
    """
    if not isinstance(url, str) or not url:
        raise ConfigError(f"MQTT URL must be a non-empty string, got {url!r}")
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as exc:
        raise ConfigError(f"MQTT URL {_redact(url)!r}: {exc}") from exc
    scheme = parts.scheme.lower()
    if scheme not in ("mqtt", "mqtts"):
        raise ConfigError(f"MQTT URL {_redact(url)!r}: scheme must be mqtt:// or mqtts://, got {parts.scheme!r}")
    if not parts.hostname:
        raise ConfigError(f"MQTT URL {_redact(url)!r}: no host")
    if parts.path not in ("", "/") or parts.query or parts.fragment:
        raise ConfigError(f"MQTT URL {_redact(url)!r}: unexpected path, query or fragment")
    tls = scheme == "mqtts"
    if not tls and (ca_file or cert_file or key_file):
        raise ConfigError(f"MQTT URL {_redact(url)!r}: ca_file/cert_file/key_file need an mqtts:// URL")
    if key_file and not cert_file:
        raise ConfigError("MQTT key_file given without cert_file")
    return BrokerSettings(
        host=parts.hostname, port=port or (8883 if tls else 1883),
        username=unquote(parts.username) if parts.username else None,
        password=unquote(parts.password) if parts.password is not None else None,
        tls=tls, ca_file=Path(ca_file) if ca_file else None, cert_file=Path(cert_file) if cert_file else None,
        key_file=Path(key_file) if key_file else None)


def _redact(url: str) -> str:
    return re.sub(r"(//[^:/@]*:)[^@]*@", r"\1***@", str(url))


# ---------------------------------------------------------------------------------------------- commands


class CommandError(InputError):
    """An MQTT command payload that is too large, not JSON, or outside its schema."""


class _Command(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)


class SurveyCommand(_Command):
    """``cmd/survey``: capture ``duration_s`` s or ``max_frames`` frames (0 = no limit).

    ``upload`` sends the mission without further confirmation; ``auto_start`` also switches to
    AUTO and starts it (implies ``upload``) — MAVLink param7 = 0 / 1 / 2.  ``request_id`` is
    echoed in the reply and makes a repeated delivery idempotent.
    """

    duration_s: float = Field(gt=0, le=MAX_DURATION_S)
    max_frames: int = Field(0, ge=0, le=MAX_FRAMES)
    upload: bool = False
    auto_start: bool = False
    request_id: str | None = Field(None, pattern=_REQUEST_ID_RE)


class CancelCommand(_Command):
    """``cmd/cancel``: cancel the running survey (an empty payload is the same as ``{}``)."""

    request_id: str | None = Field(None, pattern=_REQUEST_ID_RE)
    reason: str = Field("", max_length=120)


class RejectCommand(_Command):
    """``cmd/reject``: reject zone ``rank`` of the mission being flown (0 = the zone being approached;
    the same as MAVLink ``MAV_CMD_USER_2`` param1 = 1, param2 = rank)."""

    rank: int = Field(0, ge=0, le=1000)
    request_id: str | None = Field(None, pattern=_REQUEST_ID_RE)
    reason: str = Field("", max_length=120)


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f"duplicate key {k[:40]!r}")
        out[k] = v
    return out


def _load_json(payload: bytes | bytearray, max_bytes: int, allow_empty: bool) -> Any:
    if not isinstance(payload, bytes | bytearray):
        raise CommandError(f"payload must be bytes, got {type(payload).__name__}")
    if len(payload) > max_bytes:
        raise CommandError(f"payload of {len(payload)} bytes exceeds the limit of {max_bytes} bytes")
    if allow_empty and not bytes(payload).strip():
        return {}
    try:
        text = bytes(payload).decode("utf-8", errors="strict")
        data = json.loads(text, parse_constant=_no_constant, object_pairs_hook=_no_duplicates)
    except UnicodeDecodeError as exc:
        raise CommandError(f"payload is not UTF-8 (byte {exc.start})") from None
    except RecursionError:
        raise CommandError("payload is nested too deeply") from None
    except ValueError as exc:  # json.JSONDecodeError is a ValueError
        raise CommandError(f"payload is not valid JSON: {str(exc)[:120]}") from None
    if not isinstance(data, dict):
        raise CommandError(f"payload must be a JSON object, got {_JSON_NAMES.get(type(data), type(data).__name__)}")
    return data


_JSON_NAMES = {list: "an array", str: "a string", int: "a number", float: "a number", bool: "a boolean",
               type(None): "null"}


def _validation_reason(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors(include_input=False, include_url=False)[:5]:
        loc = ".".join(str(p) for p in err["loc"])[:40] or "<payload>"
        parts.append(f"{loc}: {err['msg']}")
    return "; ".join(parts)


_M = TypeVar("_M", bound=BaseModel)


def _parse(model: type[_M], what: str, payload: bytes | bytearray, max_bytes: int, allow_empty: bool) -> _M:
    data = _load_json(payload, max_bytes, allow_empty=allow_empty)
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise CommandError(f"invalid {what} command: {_validation_reason(exc)}") from None


def parse_survey_command(payload: bytes | bytearray, max_bytes: int = 4096) -> SurveyCommand:
    """Validate a ``cmd/survey`` payload (``CommandError`` with a short, input-free reason)."""
    return _parse(SurveyCommand, "survey", payload, max_bytes, allow_empty=False)


def parse_cancel_command(payload: bytes | bytearray, max_bytes: int = 4096) -> CancelCommand:
    """Validate a ``cmd/cancel`` payload (empty is allowed)."""
    return _parse(CancelCommand, "cancel", payload, max_bytes, allow_empty=True)


def parse_reject_command(payload: bytes | bytearray, max_bytes: int = 4096) -> RejectCommand:
    """Validate a ``cmd/reject`` payload (empty is allowed: reject the zone being approached)."""
    return _parse(RejectCommand, "reject", payload, max_bytes, allow_empty=True)


def survey_request(cmd: SurveyCommand) -> SurveyRequest:
    """The state machine's request for ``cmd`` (origin ``mqtt``, requester ``mqtt:<request_id>``)."""
    return SurveyRequest(cmd.duration_s, cmd.max_frames, upload=cmd.upload or cmd.auto_start,
                         start=cmd.auto_start, origin="mqtt", requester=f"mqtt:{cmd.request_id or '-'}")


# ---------------------------------------------------------------------------------------------- outgoing


def _finite(obj: Any) -> Any:
    """JSON-safe copy: non-finite floats → None, tuples → lists, Paths → str, unknown → str."""
    if isinstance(obj, bool) or obj is None or isinstance(obj, int | str):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "tolist"):  # numpy scalars and arrays
        return _finite(obj.tolist())
    return str(obj)


def encode(obj: Any) -> bytes:
    """Compact UTF-8 JSON (strict: no NaN/Infinity tokens)."""
    return json.dumps(_finite(obj), separators=(",", ":"), allow_nan=False).encode("utf-8")


def status_payload(status: SurveyStatus, vehicle: str) -> dict[str, Any]:
    """The retained ``status``: state, survey id, progress in [0, 1], stage, message, who asked."""
    req = status.request
    return {
        "vehicle": vehicle, "online": True, "state": str(status.state), "survey_id": status.survey_id,
        "progress": round(float(status.progress), 4), "stage": status.stage, "message": status.message,
        "error": status.error or None,
        "origin": req.origin if req is not None else None,
        "requester": req.requester if req is not None else None,
        "t_wall": round(status.t_wall, 3),
    }


def redecision_payload(status: SurveyStatus, step: dict[str, Any], vehicle: str) -> dict[str, Any]:
    """The retained ``status`` during an in-flight re-decision: the survey's status, its ``message``
    the narrated step, and ``redecision`` {kind, text, rejected_rank, zone_rank, source, elapsed_s, by}."""
    keys = ("kind", "text", "rejected_rank", "zone_rank", "source", "elapsed_s", "by")
    red = {k: step.get(k) for k in keys}
    return {**status_payload(status, vehicle), "message": str(step.get("text", "")), "redecision": red}


def offline_payload(vehicle: str) -> dict[str, Any]:
    """The Last-Will (and the clean-shutdown message) on ``status``."""
    return {"vehicle": vehicle, "online": False, "state": OFFLINE_STATE}


def reply_payload(vehicle: str, command: str, accepted: bool, *, survey_id: int | None = None,
                  error: str | None = None, request_id: str | None = None, **extra: Any) -> dict[str, Any]:
    """``cmd/reply`` to one command."""
    return {"vehicle": vehicle, "command": command, "accepted": bool(accepted), "survey_id": survey_id,
            "error": error, "request_id": request_id, **extra}


def trajectory_summary(traj: dict[str, Any] | None) -> dict[str, Any] | None:
    """Scalars of report.json ``trajectory``: duration, length, end points, peak speed, solver figures.

    ``pos``/``vel`` are (N, 3) ENU m and m/s sampled at the knots; the arrays themselves stay in
    report.json (a dashboard gets the summary, not the samples).
    """
    if not traj:
        return None
    out: dict[str, Any] = {k: traj.get(k) for k in ("zone_rank", "duration_s", "trunk_s", "solves", "wall_s")
                           if k in traj}
    pos = traj.get("pos") or []
    vel = traj.get("vel") or []
    try:
        if len(pos) >= 1:
            out["start_enu_m"] = [float(v) for v in pos[0]]
            out["end_enu_m"] = [float(v) for v in pos[-1]]
            out["length_m"] = float(sum(math.dist(a, b) for a, b in zip(pos[:-1], pos[1:], strict=True)))
        if vel:
            out["max_speed_m_s"] = float(max(math.hypot(*v) for v in vel))
    except (TypeError, ValueError):
        out["note"] = "trajectory samples malformed"
    out["knots"] = len(pos)
    if "waypoints" in traj:
        out["waypoints"] = len(traj["waypoints"])
    if traj.get("dropped"):
        out["dropped"] = traj["dropped"]
    return out


_ZONE_KEYS = ("rank", "xyz", "lat", "lon", "alt", "T", "J", "reachable", "ugv_path_m", "reason")


def result_payload(status: SurveyStatus, report: dict[str, Any] | None, vehicle: str) -> dict[str, Any]:
    """``result``: the summary of a finished survey (DONE or FAILED).

    ``status.result`` is the daemon's summary (bundle, capture, mission, upload, elapsed);
    ``report`` is the pipeline's report.json of the same survey (None when it never ran).
    """
    summary = dict(status.result)
    rep = report or {}
    sub = summary.get("report") or {}
    zones = [{k: z.get(k) for k in _ZONE_KEYS if k in z} for z in rep.get("zones") or [] if isinstance(z, dict)]
    req = status.request
    return {
        "vehicle": vehicle, "survey_id": status.survey_id, "ok": status.state is SurveyState.DONE,
        "state": str(status.state), "message": status.message, "error": status.error or None,
        "origin": req.origin if req is not None else None,
        "requester": req.requester if req is not None else None,
        "capture": summary.get("capture"),
        "stopped_after": summary.get("stopped_after"),
        "scale": rep.get("scale", sub.get("scale")),
        "zones": zones,
        "selected_zone": rep.get("selected_zone", sub.get("selected_zone")),
        "trajectory": trajectory_summary(rep.get("trajectory")),
        "mission": summary.get("mission"),
        "upload": summary.get("upload"),
        "started": bool(summary.get("started", False)),
        "timings_s": rep.get("timings_s", sub.get("timings_s")),
        "elapsed_s": summary.get("elapsed_s"),
        "out": summary.get("out"),
        "t_wall": round(status.t_wall, 3),
    }


def zones_from_report(report: dict[str, Any] | None) -> dict[str, Any] | None:
    """A GeoJSON FeatureCollection of report.json ``zones`` that carry lat/lon (None when none do).

    Used when the pipeline wrote no ``zones.geojson`` (which also holds the entrance and UGV paths).
    """
    zones = (report or {}).get("zones") or []
    sel = (report or {}).get("selected_zone")
    feats = []
    for z in zones:
        if not isinstance(z, dict) or z.get("lat") is None or z.get("lon") is None:
            continue
        coords = [z["lon"], z["lat"]] + ([z["alt"]] if z.get("alt") is not None else [])
        props = {"kind": "zone", **{k: z.get(k) for k in ("rank", "T", "J", "reachable", "ugv_path_m", "reason")}}
        props["selected"] = z.get("rank") == sel
        feats.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": coords}, "properties": props})
    return {"type": "FeatureCollection", "features": feats} if feats else None


# ---------------------------------------------------------------------------------------------- reconnects


@dataclass(frozen=True)
class Backoff:
    """Reconnect delay: ``initial_s · factor^attempt`` capped at ``max_s``, times a jitter in (1 - jitter, 1]."""

    initial_s: float = 0.5
    max_s: float = 30.0
    factor: float = 2.0
    jitter: float = 0.5

    def __post_init__(self) -> None:
        if not (0 < self.initial_s <= self.max_s and self.factor >= 1 and 0 <= self.jitter < 1):
            raise ConfigError(f"backoff needs 0 < initial_s <= max_s, factor >= 1, 0 <= jitter < 1, got {self}")

    def delay(self, attempt: int, u: float) -> float:
        """Delay before reconnect ``attempt`` (0-based); ``u`` is a uniform draw in [0, 1)."""
        base = min(self.max_s, self.initial_s * self.factor ** min(max(attempt, 0), 64))
        return base * (1.0 - self.jitter * u)


# ---------------------------------------------------------------------------------------------- outbox


@dataclass(frozen=True, eq=False)
class Publication:
    """One message to send; ``kind`` is "transition", "progress", "reply" or "result"."""

    topic: str
    payload: bytes
    qos: int = 1
    retain: bool = False
    kind: str = "reply"


class Outbox:
    """Messages waiting for the broker, in order, with the coalescing that keeps it bounded.

    * a progress update replaces a queued progress update of the same topic (only the latest
      matters), and a transition drops the queued progress updates it supersedes — transitions
      themselves are never coalesced while connected, so subscribers see every one;
    * :meth:`compact` (on reconnect) keeps only the newest message of each retained topic:
      what a late subscriber would have seen anyway;
    * beyond ``max_items`` the oldest messages are dropped and counted in ``dropped``.
    """

    def __init__(self, max_items: int = 256) -> None:
        self._q: deque[Publication] = deque()
        self.max_items = max_items
        self.dropped = 0

    def __len__(self) -> int:
        return len(self._q)

    def __iter__(self) -> Iterator[Publication]:
        return iter(list(self._q))

    def put(self, pub: Publication) -> None:
        if pub.kind in ("progress", "transition"):
            stale = [p for p in self._q if p.kind == "progress" and p.topic == pub.topic]
            for p in stale:
                self._q.remove(p)
        self._q.append(pub)
        while len(self._q) > self.max_items:
            self._q.popleft()
            self.dropped += 1

    def peek(self) -> Publication | None:
        return self._q[0] if self._q else None

    def done(self, pub: Publication) -> None:
        """``pub`` was delivered (a no-op when coalescing already removed it)."""
        try:
            self._q.remove(pub)
        except ValueError:
            pass

    def compact(self) -> None:
        """Keep the newest message per retained topic (and every non-retained one), in order."""
        seen: set[str] = set()
        keep: list[Publication] = []
        for p in reversed(self._q):
            if p.retain:
                if p.topic in seen:
                    continue
                seen.add(p.topic)
            keep.append(p)
        self._q = deque(reversed(keep))
