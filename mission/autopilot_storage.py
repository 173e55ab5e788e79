"""What an autopilot keeps of a mission item, so that a read-back is compared by meaning.

Autopilots do not store the bytes they are sent.  ArduPilot packs each item into a 15-byte
``AP_Mission::Mission_Command`` (recorded against a real ArduCopter SITL in
``shared/data/sitl/mission_roundtrip.json``): frames fold into equivalence classes (GLOBAL_INT is
kept as GLOBAL, RELATIVE_ALT_INT as RELATIVE_ALT, TERRAIN_ALT_INT as TERRAIN_ALT; a command
without a position reads back frame 0), altitude is truncated to whole centimetres, a waypoint's
hold time to whole seconds, and some parameters are not stored at all or come back rewritten.
PX4 keeps floats (altitude, every parameter) and reads frames back in the *_INT form.

:data:`ARDUPILOT`, :data:`PX4` and :data:`EXACT` (an autopilot that stores what it is sent,
e.g. MAVSDK's MissionRawServer) say, per command, how each parameter is stored
(:class:`ParamRule`).  :meth:`AutopilotStorage.stored` is the item the autopilot will hold;
:meth:`AutopilotStorage.difference` compares a read-back with it; :meth:`AutopilotStorage.not_honoured`
lists what was sent but will not take effect, so a mission never relies on it silently.
The same table is in ``docs/companion.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from mission.mission_items import (
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_DO_WINCH,
    MAV_CMD_NAV_LAND,
    MAV_CMD_NAV_LOITER_TIME,
    MAV_CMD_NAV_WAYPOINT,
    MissionItem,
)

__all__ = ["ParamRule", "CommandStorage", "AutopilotStorage", "ARDUPILOT", "PX4", "EXACT", "storage_for"]

MAV_CMD_NAV_LOITER_UNLIM = 17
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20

RuleKind = Literal["exact", "whole", "sign", "flag", "fixed"]


@dataclass(frozen=True)
class ParamRule:
    """How one parameter is stored.

    ``exact``: kept as float32 (NaN stays NaN).  ``whole``: truncated toward zero to an integer
    (seconds, metres).  ``sign``: only its sign is kept, read back as +1 or -1 (a loiter
    direction).  ``flag``: kept as 0 or 1 (nonzero → 1).  ``fixed``: not stored; it reads back
    ``value`` whatever was sent.  ``meaning`` names the parameter for messages.
    """

    kind: RuleKind = "exact"
    meaning: str = ""
    value: float = 0.0

    def stored(self, sent: float) -> float:
        if self.kind == "exact":
            return float(np.float32(sent))
        if self.kind == "fixed":
            return self.value
        if not math.isfinite(sent):
            return 0.0  # ArduPilot stores integers: a NaN or inf becomes 0
        if self.kind == "whole":
            return float(math.trunc(sent))
        if self.kind == "sign":
            return -1.0 if sent < 0 else 1.0
        return 1.0 if sent != 0 else 0.0

    def honours(self, sent: float) -> bool:
        """True when storing ``sent`` keeps what it means (0 and NaN mean "default" for a parameter not stored)."""
        if self.kind == "exact":
            return True
        if self.kind == "fixed":
            return sent == 0 or math.isnan(sent) or sent == self.value
        if self.kind == "whole":
            return math.isfinite(sent) and sent == math.trunc(sent)
        if self.kind == "sign":
            return sent in (-1.0, 0.0, 1.0)
        return sent in (0.0, 1.0)


_EXACT = ParamRule("exact")


@dataclass(frozen=True)
class CommandStorage:
    """Storage of one MAV_CMD: its four parameter rules and whether it carries a position."""

    name: str
    params: tuple[ParamRule, ParamRule, ParamRule, ParamRule] = (_EXACT, _EXACT, _EXACT, _EXACT)
    has_position: bool = True


@dataclass(frozen=True)
class AutopilotStorage:
    """One autopilot's storage table.

    ``frame_of`` maps a sent frame to the frame it is read back as (missing: unchanged);
    ``frameless_frame`` is the frame read back for a command without a position (None: as sent);
    ``alt_quantum_m`` is the altitude resolution (truncated toward zero; 0: float32);
    ``skip_seq0`` when seq 0 is the autopilot's own home, overwritten on upload.
    """

    name: str
    commands: dict[int, CommandStorage]
    frame_of: dict[int, int] = field(default_factory=dict)
    frameless_frame: int | None = None
    alt_quantum_m: float = 0.0
    alt_tolerance_m: float = 0.01
    skip_seq0: bool = False
    default: CommandStorage = CommandStorage("other")

    def command(self, cmd: int) -> CommandStorage:
        return self.commands.get(cmd, self.default)

    def stored(self, item: MissionItem) -> MissionItem:
        """The item as this autopilot will hold it (and read it back)."""
        spec = self.command(item.command)
        frame = self.frame_of.get(item.frame, item.frame)
        if not spec.has_position and self.frameless_frame is not None:
            frame = self.frameless_frame
        z = float(item.z)
        if self.alt_quantum_m > 0 and math.isfinite(z):
            z = math.trunc(round(z / self.alt_quantum_m, 6)) * self.alt_quantum_m
        p = [rule.stored(v) for rule, v in zip(spec.params, (item.param1, item.param2, item.param3, item.param4),
                                                strict=True)]
        return replace(item, frame=frame, z=z, param1=p[0], param2=p[1], param3=p[2], param4=p[3])

    def difference(self, sent: MissionItem, got: MissionItem) -> str:
        """'' when the read-back ``got`` means what ``sent`` meant on this autopilot, else the first difference."""
        want = self.stored(sent)
        checks: list[tuple[str, object, object, bool]] = [
            ("seq", want.seq, got.seq, want.seq == got.seq),
            ("command", want.command, got.command, want.command == got.command),
            ("frame", sent.frame, got.frame, want.frame == self.frame_of.get(got.frame, got.frame)
             or not self.command(sent.command).has_position and self.frameless_frame is None),
            ("x", sent.x, got.x, int(want.x) == int(got.x)),
            ("y", sent.y, got.y, int(want.y) == int(got.y)),
            ("z", sent.z, got.z, _same_alt(want.z, got.z, self.alt_tolerance_m)),
            ("autocontinue", sent.autocontinue, got.autocontinue, bool(want.autocontinue) == bool(got.autocontinue)),
        ]
        for name in ("param1", "param2", "param3", "param4"):
            a, b = getattr(want, name), float(np.float32(getattr(got, name)))
            checks.append((name, getattr(sent, name), getattr(got, name), _same_float(a, b)))
        for name, a, b, ok in checks:
            if not ok:
                note = f" ({self.name} stores {getattr(want, name)!r})" if getattr(want, name) != a else ""
                return f"item {sent.seq}: {name} sent {a!r}, read back {b!r}{note}"
        return ""

    def not_honoured(self, item: MissionItem) -> list[str]:
        """Parameters of ``item`` that this autopilot drops or rewrites in meaning."""
        spec = self.command(item.command)
        out = []
        for k, (rule, v) in enumerate(zip(spec.params, (item.param1, item.param2, item.param3, item.param4),
                                          strict=True)):
            if not rule.honours(float(v)):
                what = rule.meaning or f"param{k + 1}"
                out.append(f"item {item.seq} {spec.name} param{k + 1} ({what}) = {v:g} is stored as "
                           f"{rule.stored(float(v)):g} by {self.name}")
        return out


def _same_float(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b


def _same_alt(want: float, got: float, tol: float) -> bool:
    """Within ``tol`` metres (plus float32 rounding); ``tol`` 0: the same float32."""
    a, b = float(np.float32(want)), float(np.float32(got))
    if tol == 0 or not (math.isfinite(a) and math.isfinite(b)):
        return _same_float(a, b)
    return abs(a - b) <= tol + 1e-6 * max(1.0, abs(a))


_F = ParamRule("fixed")

# ArduCopter (AP_Mission, 15-byte commands); rows checked against mission_roundtrip.json.
ARDUPILOT = AutopilotStorage(
    name="ArduPilot",
    frame_of={5: 0, 6: 3, 11: 10},
    frameless_frame=0,
    alt_quantum_m=0.01,
    skip_seq0=True,
    commands={
        MAV_CMD_NAV_WAYPOINT: CommandStorage("NAV_WAYPOINT", (
            ParamRule("whole", "hold time s"), ParamRule("fixed", "acceptance radius m"),
            ParamRule("fixed", "pass radius m"), ParamRule("fixed", "yaw deg"))),
        MAV_CMD_NAV_LOITER_UNLIM: CommandStorage("NAV_LOITER_UNLIM", (
            _F, _F, ParamRule("whole", "loiter radius m (sign: direction)"), _F)),
        MAV_CMD_NAV_LOITER_TIME: CommandStorage("NAV_LOITER_TIME", (
            ParamRule("whole", "loiter time s"), _F, ParamRule("sign", "loiter direction"),
            ParamRule("flag", "x-track from exit"))),
        MAV_CMD_NAV_LAND: CommandStorage("NAV_LAND", (
            ParamRule("whole", "abort altitude m"), _F, _F, ParamRule("fixed", "yaw (not stored)", 1.0))),
        MAV_CMD_NAV_TAKEOFF: CommandStorage("NAV_TAKEOFF", (_F, _F, _F, _F)),
        MAV_CMD_NAV_RETURN_TO_LAUNCH: CommandStorage("NAV_RETURN_TO_LAUNCH", (_F, _F, _F, _F), has_position=False),
        MAV_CMD_DO_CHANGE_SPEED: CommandStorage("DO_CHANGE_SPEED", (
            ParamRule("whole", "speed type"), ParamRule("exact", "speed m/s"), ParamRule("whole", "throttle %"),
            _F), has_position=False),
        MAV_CMD_DO_WINCH: CommandStorage("DO_WINCH", (
            ParamRule("whole", "winch number"), ParamRule("whole", "action"), ParamRule("exact", "release length m"),
            ParamRule("exact", "release rate m/s")), has_position=False),
    },
)

# PX4 (mission items kept as floats; read back in the *_INT frames over MISSION_ITEM_INT).
PX4 = AutopilotStorage(
    name="PX4",
    frame_of={0: 5, 3: 6, 10: 11},
    commands={
        MAV_CMD_DO_CHANGE_SPEED: CommandStorage("DO_CHANGE_SPEED", has_position=False),
        MAV_CMD_DO_WINCH: CommandStorage("DO_WINCH", has_position=False),
    },
)

# An autopilot that stores the bytes it receives (MAVSDK's MissionRawServer, the generic case).
EXACT = AutopilotStorage(name="exact", commands={}, alt_tolerance_m=0.0)


def storage_for(flavour: str) -> AutopilotStorage:
    """The storage table for an autopilot flavour ("ardupilot" | "px4" | anything else: exact)."""
    return {"ardupilot": ARDUPILOT, "px4": PX4}.get(flavour, EXACT)
