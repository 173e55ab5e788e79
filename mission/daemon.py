"""The companion daemon: MAVLink commands → survey state machine → capture → worker → upload.

Ground-station protocol (DESIGN.md): ``COMMAND_LONG`` ``MAV_CMD_USER_1`` (31010) addressed to
(our system or 0 = broadcast, component 191 or 0) starts a survey: param1 survey seconds, param2 max frames (0 = no
limit), param7 = 0 plan only, 1 upload the mission, 2 upload, switch to AUTO and start it.
``MAV_CMD_USER_2`` (31011) with param1 = 0 cancels the running survey; with param1 = 1 it rejects a
zone of the last uploaded plan in flight (param2 = its rank, 0 = the zone being approached; see
"In-flight re-decision" below).  Answers: ``COMMAND_ACK`` ACCEPTED
(``result_param2`` = survey id), then IN_PROGRESS with ``progress`` in %, then the final result
(ACCEPTED, FAILED or CANCELLED); a survey already running → TEMPORARILY_REJECTED; a sender
outside ``MissionConfig.gcs_system_ids`` → DENIED.  Stages are narrated with STATUSTEXT.

Who may command: with ``MissionConfig.signing_key_file`` set (see :mod:`mission.signing`) the
link signs everything it sends and a survey/cancel command must carry a valid MAVLink 2
signature with a fresh timestamp; an unsigned, wrongly signed or replayed command is answered
DENIED and logged.  Odometry is taken from the autopilot only (not from whatever else is on
the link).

Crash safety: every survey's bundle folder holds ``state.json`` (:mod:`mission.survey_state`),
rewritten atomically on each transition; at start the daemon repairs and marks surveys a
killed predecessor left active (:attr:`SurveyDaemon.interrupted`) — they are reported failed,
never resumed or uploaded.  An autopilot reboot (``"reboot"`` link event) clears the odometry
buffer and stops a running capture.

In-flight re-decision: after a survey uploaded its mission the daemon keeps the whole DDTO plan
(:attr:`SurveyDaemon.kept`: every branch).  ``reject(rank)`` — the ground station's reject command,
MQTT ``cmd/reject`` or an onboard re-check — strikes a zone; when it is the one being approached the
daemon plans from the latest odometry sample to the next zone: the precomputed branch while the
vehicle is still on the part of its path that branch shares (:func:`planner.replan.branch_from_here`),
else a fresh DDTO solve over the zones left (in the worker process), then uploads and verifies the
new mission (the old one stays when that fails) and switches to AUTO again when the survey was asked
to start it.  MAVLink answers: IN_PROGRESS, then ACCEPTED (``result_param2`` = the new zone's rank)
or FAILED; a refusal (no plan kept, no zone left, unknown rank, the winch item already current) is
DENIED, a survey or re-decision
running TEMPORARILY_REJECTED, each with a STATUSTEXT reason.  Every step is narrated (STATUSTEXT and
:meth:`SurveyDaemon.add_redecision_listener`, which the MQTT bridge publishes on ``status``).

Front ends other than MAVLink (the MQTT bridge) use the same :class:`SurveyDaemon`:
``submit(request)``, ``cancel()``, ``reject(rank)`` and ``machine.add_listener(...)``; pass them as
``front_ends`` (coroutine functions taking the daemon) to run inside the daemon's TaskGroup.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import logging
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from mission.capture import CaptureStorageError, FrameSource, SurveyRecorder, require_frames
from mission.link import LinkEvent, MavlinkLink
from mission.mavlink_env import MAV_RESULT_CANCELLED
from mission.mavlink_env import mavlink2 as mavlink
from mission.mission_items import plan_to_items
from mission.odometry_buffer import OdometryAssembler, OdometryBuffer
from mission.signing import load_signing_key, signature_verdict
from mission.state_machine import SubmitResult, SurveyMachine, SurveyRequest, SurveyState, SurveyStatus
from mission.survey_state import InterruptedSurvey, SurveyStateFile, recover_interrupted
from mission.upload import MissionClient, UploadReport
from mission.worker import Worker, run_in_worker
from perception import atomic
from perception.bundle import SurveyMeta
from perception.config import Config
from perception.errors import DropzoneError, InputError, UploadFailed
from perception.types import CameraModel, MissionPlan, Trajectory, Zone
from planner.replan import branch_from_here, remaining_zones

__all__ = ["SurveyDaemon", "MAV_CMD_SURVEY", "MAV_CMD_SURVEY_CANCEL", "CANCEL_PARAM_REJECT", "KeptPlan",
           "RejectVerdict", "Redecision", "default_pipeline", "request_from_command", "solve_from_here"]

log = logging.getLogger("dropzone.daemon")
#: Extra sends of a survey's final COMMAND_ACK, seconds after the first (lossy links).
FINAL_ACK_REPEATS_S = (0.3, 1.0)

MAV_CMD_SURVEY = mavlink.MAV_CMD_USER_1  # 31010
MAV_CMD_SURVEY_CANCEL = mavlink.MAV_CMD_USER_2  # 31011
#: param1 of MAV_CMD_USER_2 that means "reject a zone" (0 = cancel the survey, as before).
CANCEL_PARAM_REJECT = 1.0
#: Odometry older than this (s) is not "the vehicle's current state" for a re-decision.
MAX_ODOMETRY_AGE_S = 2.0

#: At most one standby live worker is started per this many seconds (s).
STANDBY_MIN_INTERVAL_S = 10.0

#: Pipeline stages that belong to PLANNING (the rest are PROCESSING).
PLANNING_STAGES = ("zones", "ugv", "trajectory", "plan", "mission")

Pipeline = Callable[..., Any]


def default_pipeline(bundle_dir: Path, out_dir: Path, config: Config, oracle: str | None = None,
                     progress: Callable[[str, float], None] | None = None, live: dict[str, Any] | None = None,
                     outputs: bool = True) -> Any:
    """:func:`mission.pipeline.run_survey`, imported in the worker process only."""
    from mission.pipeline import run_survey

    return run_survey(bundle_dir, out_dir, config, oracle=oracle, progress=progress,  # type: ignore[arg-type]
                      live=live, outputs=outputs)


def request_from_command(msg: Any) -> SurveyRequest:
    """SurveyRequest from a MAV_CMD_USER_1 COMMAND_LONG (InputError naming a bad parameter)."""
    frames = msg.param2
    if not (math.isfinite(frames) and frames >= 0 and float(frames).is_integer()):
        raise InputError(f"param2 (max frames) must be a non-negative integer, got {frames}")
    mode = msg.param7
    if mode not in (0.0, 1.0, 2.0):
        raise InputError(f"param7 must be 0 (plan), 1 (upload) or 2 (upload and start), got {mode}")
    return SurveyRequest(float(msg.param1), int(frames), upload=mode >= 1, start=mode == 2, origin="mavlink",
                         requester=f"{msg.get_srcSystem()}/{msg.get_srcComponent()}")


def _mission_plan(traj: Trajectory, zone: Zone, config: Config) -> MissionPlan:
    """The mission flying ``traj`` (from the vehicle's place) to the hover point over ``zone``."""
    from planner.landing import HOVER_HOLD_S
    from planner.waypoints import trajectory_waypoints

    waypoints = trajectory_waypoints(traj, config.planner.waypoint_tolerance_m, hold_s=HOVER_HOLD_S)
    return MissionPlan(waypoints=waypoints, action=config.mission.deploy_action, zone=zone)


def solve_from_here(out_dir: Path, config: Config, pos_enu_m: Any, vel_enu_m_s: Any, zones: list[Zone],
                    progress: Callable[[str, float], None] | None = None) -> Any:
    """A fresh DDTO solve from the vehicle's state to ``zones`` on the survey's map (``OUT/maps.npz``).

    Runs in the worker process (CasADi would hold the event loop); returns a
    :class:`planner.replan.ReplanResult` (``contingency == "hold"`` when no zone can be reached).
    """
    from perception.maps_io import load_maps_npz
    from planner.ddto import DDTOPlanner
    from planner.replan import Replanner

    if progress is not None:
        progress("replan", 0.0)
    tmap = load_maps_npz(Path(out_dir) / "maps.npz")
    planner = DDTOPlanner(config.planner, k_max=len(zones))
    result = Replanner(planner, tmap).replan(pos_enu_m, vel_enu_m_s, zones)
    if progress is not None:
        progress("replan", 1.0)
    return result


class _AfterUpload(UploadFailed):
    """A re-decision failure once the upload was tried: its message says what the autopilot holds."""


@dataclass
class _Requester:
    system_id: int
    component_id: int
    survey_id: int
    params: tuple[float, ...] = ()  # param1..7 of the command that started the survey

    def resent(self, msg: Any, src: int, comp: int) -> bool:
        """True when ``msg`` is a retransmission of that command: same sender, confirmation > 0 and the
        same parameters (a ground station numbers its new commands from 0, but one whose first send
        was lost starts at 1: only the parameters tell a new survey from a retransmission)."""
        return (msg.confirmation > 0 and (self.system_id, self.component_id) == (src, comp)
                and self.params == _command_params(msg))


def _command_params(msg: Any) -> tuple[float, ...]:
    return tuple(float(getattr(msg, f"param{k}")) for k in range(1, 8))


@dataclass
class KeptPlan:
    """The DDTO plan behind the mission on the autopilot, for in-flight re-decision.

    ``flown`` is the index of the branch the uploaded mission follows; ``rejected`` the zone ranks
    struck so far.  Replaced whole by a fresh solve (its branches start at the vehicle's state then).
    """

    survey_id: int
    ddto: Any  # planner.ddto.DDTOPlan
    flown: int
    out_dir: Path
    origin: tuple[float, float, float]
    start: bool
    rejected: set[int] = field(default_factory=set)
    items: int = 0          # items of the mission uploaded for it (its last one is the deployment action)
    action: str = "winch"

    @property
    def zone(self) -> Zone:
        return self.ddto.zones[self.flown]


@dataclass(frozen=True)
class RejectVerdict:
    """The immediate answer to a reject: ``accepted`` (the re-decision runs, or ``done`` already when
    a zone other than the approached one was struck), else ``reason``; ``busy`` marks a refusal
    that a later try may not get."""

    accepted: bool
    rank: int = 0
    reason: str = ""
    busy: bool = False
    done: bool = False


@dataclass(frozen=True)
class Redecision:
    """One narrated step of a re-decision: ``kind`` "rejected" (planning), "switched" (new mission
    verified), "failed" (old mission stays) or "struck" (a zone not being approached).

    ``source`` "branch" (precomputed) or "solve" (fresh); ``elapsed_s`` from the reject to this step.
    """

    kind: str
    text: str
    rejected_rank: int
    zone_rank: int | None
    source: str = ""
    elapsed_s: float = 0.0
    by: str = ""

    @property
    def ok(self) -> bool:
        return self.kind in ("switched", "struck")


class SurveyDaemon:
    """Owns the state machine and runs one survey at a time over ``link`` and ``camera``."""

    def __init__(
        self,
        link: MavlinkLink,
        camera: FrameSource,
        config: Config | None = None,
        *,
        pipeline: Pipeline = default_pipeline,
        camera_model: CameraModel | None = None,
        oracle: str | None = None,
        front_ends: tuple[Callable[[SurveyDaemon], Awaitable[None]], ...] = (),
        progress_period_s: float = 0.5,
    ) -> None:
        self.link = link
        self.camera = camera
        self.config = config or Config()
        self.cfg = self.config.mission
        self.pipeline = pipeline
        self.camera_model = camera_model
        self.oracle = oracle
        self.front_ends = front_ends
        self.progress_period_s = progress_period_s
        cap = self.config.capture
        self.odometry = OdometryBuffer(cap.odometry_buffer_s, cap.max_odometry_gap_s, cap.max_jump_m)
        self.assembler = OdometryAssembler(self.odometry, link.boot_to_companion)
        self.machine = SurveyMachine()
        self.machine.add_listener(self)
        self.last_result: Any = None
        self.last_upload: Any = None
        self._requester: _Requester | None = None
        self._last_final: tuple[_Requester, Callable[[], None]] | None = None
        self._last_progress_ack = 0.0
        self._survey_task: asyncio.Task | None = None
        self._tg: asyncio.TaskGroup | None = None
        self._cancel_reason = ""
        self._state_file: SurveyStateFile | None = None
        self._stop_capture = ""
        self.interrupted: list[InterruptedSurvey] = []
        self.kept: KeptPlan | None = None
        self.last_redecision: Redecision | None = None
        self._redecision_listeners: list[Callable[[Redecision], None]] = []
        self._reject_task: asyncio.Task | None = None
        self._reject_requester: tuple[int, int] | None = None
        self._reject_final: tuple[tuple[int, int], Callable[[], None]] | None = None
        self._mission_current: tuple[int, int] | None = None  # the autopilot's MISSION_CURRENT (seq, total)
        self.refused: dict[str, int] = {}  # reason -> commands refused for it
        self._standby: Worker | None = None  # the next survey's live worker, warming up
        self._standby_started = -math.inf
        self._standby_lock = asyncio.Lock()
        self._commands = link.subscribe({"COMMAND_LONG"}, self._addressed, maxsize=64)
        self.require_signing = self.cfg.signing_key_file is not None
        if self.require_signing:
            key = load_signing_key(self.cfg.signing_key_file)  # ConfigError on an unsafe/malformed file
            link.enable_signing(key)

    # ------------------------------------------------------------------ public API (all front ends)

    def submit(self, request: SurveyRequest) -> SubmitResult:
        """Start a survey (refused with ``reason="busy"`` while one runs)."""
        if self._tg is None:
            return SubmitResult(False, 0, "daemon not running")
        if self._reject_task is not None and not self._reject_task.done():
            return SubmitResult(False, 0, "re-deciding the zone")
        res = self.machine.submit(request)
        if res.accepted:
            self._survey_task = self._tg.create_task(self._run_survey(request, res.survey_id),
                                                     name=f"survey-{res.survey_id}")
        return res

    def cancel(self, reason: str = "cancelled by operator") -> bool:
        """Cancel the running survey; False when none runs."""
        task = self._survey_task
        if task is None or task.done() or not self.machine.busy:
            return False
        self._cancel_reason = reason
        task.cancel()
        return True

    @property
    def mission_current(self) -> tuple[int, int] | None:
        """The autopilot's last MISSION_CURRENT (seq, total) since the last upload, or None."""
        return self._mission_current

    def add_redecision_listener(self, fn: Callable[[Redecision], None]) -> Callable[[], None]:
        """Call ``fn`` with every step of a re-decision; returns the remover."""
        self._redecision_listeners.append(fn)
        return lambda: self._redecision_listeners.remove(fn)

    def reject(self, rank: int = 0, reason: str = "", by: str = "onboard",
               on_done: Callable[[Redecision], None] | None = None) -> RejectVerdict:
        """Reject zone ``rank`` of the kept plan (0 = the one being approached) and re-decide.

        The refusals are immediate (no plan kept, zone unknown or already struck, no zone left,
        no current odometry, busy); an accepted rejection of the approached zone runs as a task
        that ends in ``on_done`` with a "switched" or "failed" :class:`Redecision`.  ``reason``
        and ``by`` (who rejected: "255/190", "mqtt:<id>", "onboard") go into the narration.
        """
        t0 = time.monotonic()
        kept = self.kept
        if self._tg is None:
            return RejectVerdict(False, rank, "daemon not running", busy=True)
        if self.machine.busy:
            return RejectVerdict(False, rank, f"survey {self.machine.status.survey_id} is running", busy=True)
        if self._reject_task is not None and not self._reject_task.done():
            return RejectVerdict(False, rank, "a re-decision is already running", busy=True)
        if kept is None:
            return RejectVerdict(False, rank, "no plan kept: no survey has uploaded a mission")
        if not (isinstance(rank, int) and rank >= 0):
            return RejectVerdict(False, 0, f"zone rank must be a non-negative integer, got {rank!r}")
        current = kept.zone.rank
        rank = rank or current
        ranks = [z.rank for z in kept.ddto.zones]
        if rank in kept.rejected:
            return RejectVerdict(False, rank, f"zone {rank} was already rejected")
        if rank not in ranks:
            return RejectVerdict(False, rank, f"zone {rank} is not in the kept plan (zones {ranks})")
        cur = self._mission_current
        if (rank == current and kept.action == "winch" and kept.items and cur is not None
                and cur[0] >= kept.items - 1 and cur[1] in (0, kept.items)):
            return RejectVerdict(False, rank, f"deployment under way (winch item {cur[0]} current): zone {rank} "
                                 "is not left with the winch out")
        why = f": {reason}" if reason else ""
        if rank != current:  # a zone not being approached: strike it, the mission stays
            kept.rejected.add(rank)
            ev = Redecision("struck", f"zone {rank} rejected by {by}{why}; still to zone {current}", rank, current,
                            elapsed_s=time.monotonic() - t0, by=by)
            self._narrate(ev)
            if on_done is not None:
                on_done(ev)
            return RejectVerdict(True, rank, done=True)
        left = remaining_zones(kept.ddto, kept.rejected | {rank})
        if not left:
            return RejectVerdict(False, rank, f"no branch left: every zone of the plan ({ranks}) rejected")
        state = self.odometry.latest
        if state is None or time.monotonic() - state.t > MAX_ODOMETRY_AGE_S:
            age = "none" if state is None else f"{time.monotonic() - state.t:.1f} s old"
            return RejectVerdict(False, rank, f"no current odometry ({age})")
        self._narrate(Redecision("rejected", f"zone {rank} rejected by {by}{why}; re-deciding", rank, None, by=by))
        self._reject_task = self._tg.create_task(self._redecide(kept, rank, t0, by, on_done),
                                                 name=f"redecide-zone-{rank}")
        return RejectVerdict(True, rank)

    def _narrate(self, ev: Redecision) -> None:
        self.last_redecision = ev
        sev = {"failed": mavlink.MAV_SEVERITY_ERROR, "rejected": mavlink.MAV_SEVERITY_WARNING}.get(
            ev.kind, mavlink.MAV_SEVERITY_NOTICE)
        log.info("re-decision: %s", ev.text)
        self.link.statustext(f"dropzone: {ev.text}", sev)
        for fn in list(self._redecision_listeners):
            try:
                fn(ev)
            except Exception:  # a front end's bug must not stop the re-decision
                log.exception("re-decision listener failed")

    async def _redecide(self, kept: KeptPlan, rank: int, t0: float, by: str,
                        on_done: Callable[[Redecision], None] | None) -> None:
        """Plan from the vehicle's latest state to the next zone, upload + verify, restart AUTO if asked."""
        try:
            ev = await self._switch(kept, rank, t0, by)
        except asyncio.CancelledError:
            ev = Redecision("failed", f"re-decision after zone {rank} stopped (daemon stopping); old mission stays",
                            rank, kept.zone.rank, elapsed_s=time.monotonic() - t0, by=by)
            self._narrate(ev)
            raise
        except Exception as exc:  # noqa: BLE001 - a bug or a refusal, said aloud
            if not isinstance(exc, DropzoneError):
                log.exception("re-decision after zone %d crashed", rank)
            tail = "" if isinstance(exc, _AfterUpload) else "; old mission stays"
            ev = Redecision("failed", f"zone {rank}: {type(exc).__name__}: {exc}{tail}", rank,
                            kept.zone.rank, elapsed_s=time.monotonic() - t0, by=by)
        self._narrate(ev)
        if on_done is not None:
            on_done(ev)

    async def _switch(self, kept: KeptPlan, rank: int, t0: float, by: str) -> Redecision:
        state = self.odometry.latest
        if state is None:
            raise InputError("odometry lost")
        pos, vel = np.asarray(state.pos_enu_m, float), np.asarray(state.vel_enu_m_s, float)
        left = remaining_zones(kept.ddto, kept.rejected | {rank})
        nxt, _ = left[0]
        sw = branch_from_here(kept.ddto, kept.flown, nxt, pos)
        if sw is not None:
            source, ddto, flown, traj = "branch", kept.ddto, sw.index, sw.trajectory
        else:
            res = await run_in_worker(solve_from_here, (kept.out_dir, self.config, pos, vel, [z for _, z in left]),
                                      stage_budget_s=self.cfg.stage_budget_s)
            if res.plan is None:
                raise UploadFailed(f"no trajectory from here to zones {[z.rank for _, z in left]}: {res.reason}")
            source, ddto, flown, traj = "solve", res.plan, 0, res.trajectory
        zone = ddto.zones[flown]
        plan = _mission_plan(traj, zone, self.config)
        items, include_home, flavour = self._items(plan, kept.origin)
        client = MissionClient(self.link, self.cfg.upload_item_timeout_s, self.cfg.upload_retries, "keep")
        report: UploadReport = await client.upload_and_verify(items, skip_home=include_home)
        self.last_upload = report
        if report.ok:
            self._mission_current, kept.items = None, len(items)
        if not report.ok:
            tail = "old mission stays" if report.previous_mission == "kept" else f"mission {report.previous_mission}"
            raise _AfterUpload(f"upload of the mission to zone {zone.rank} failed: {report.error}; {tail}")
        kept.rejected.add(rank)
        if source == "solve":
            kept.ddto = ddto
        kept.flown = flown
        dt = time.monotonic() - t0
        if kept.start:
            try:
                await client.start(flavour)
            except DropzoneError as exc:
                raise _AfterUpload(f"mission to zone {zone.rank} verified, but not started: {exc}") from exc
        how = "precomputed branch" if source == "branch" else "fresh solve"
        return Redecision("switched", f"zone {rank} rejected; mission to zone {zone.rank} ({how}) verified in "
                          f"{dt:.1f} s", rank, zone.rank, source, dt, by)

    def _items(self, plan: MissionPlan, origin: tuple[float, float, float]) -> tuple[list[Any], bool, str]:
        """Mission items for ``plan`` as this autopilot stores them; (items, include_home, flavour)."""
        ap = self.link.autopilot
        flavour = ap.flavour if ap is not None else "generic"
        include_home = flavour == "ardupilot"
        link, cfg = self.link, self.cfg
        items = plan_to_items(plan, origin, home_alt_m=link.home[2] if link.home else None,
                              include_home=include_home, home=link.home, deploy_action=cfg.deploy_action,
                              winch_length_m=cfg.winch_length_m)
        return items, include_home, flavour

    async def run(self) -> None:
        """Recover interrupted surveys, then serve until cancelled."""
        self.interrupted = await asyncio.to_thread(recover_interrupted, Path(self.cfg.survey_dir))
        remove = self.link.add_listener(self._on_link_message)
        remove_events = self.link.add_event_listener(self._on_link_event)
        try:
            async with asyncio.TaskGroup() as tg:
                self._tg = tg
                tg.create_task(self._command_loop(), name="daemon-commands")
                self._start_refill()
                if self.interrupted:
                    tg.create_task(self._report_interrupted(), name="daemon-report-interrupted")
                for fe in self.front_ends:
                    tg.create_task(fe(self), name=f"front-end {getattr(fe, '__name__', fe)}")
        finally:
            self._tg = None
            if self._standby is not None:
                await self._standby.close()
                self._standby = None
            self._commands.close()
            remove()
            remove_events()

    async def _report_interrupted(self) -> None:
        """Tell the ground station, once the autopilot is there, which surveys died with the last daemon."""
        with contextlib.suppress(DropzoneError):
            await self.link.wait_autopilot(60.0)
        for s in self.interrupted:
            self.link.statustext(f"dropzone: survey {s.survey_id} interrupted in {s.state}: {s.frames} frames kept, "
                                 f"reported failed", mavlink.MAV_SEVERITY_WARNING)

    def _on_link_message(self, msg: Any) -> None:
        if self.link.from_autopilot(msg):  # odometry from anyone else on the link is ignored
            self.assembler.handle(msg)
            if msg.get_type() == "MISSION_CURRENT":
                self._mission_current = (int(msg.seq), int(getattr(msg, "total", 0) or 0))

    def _on_link_event(self, ev: LinkEvent) -> None:
        if ev.kind == "reboot":
            log.warning("autopilot rebooted: odometry buffer cleared, time mapping reset")
            self.assembler.reset()
            if self.machine.state is SurveyState.CAPTURING:
                self._stop_capture = "autopilot rebooted"

    # ------------------------------------------------------------------ MAVLink commands

    def _ack(self, sysid: int, compid: int, command: int, result: int, progress: int = 0, param2: int = 0) -> None:
        self.link.send(self.link.mav.command_ack_encode(command, result, progress, param2, sysid, compid))

    def _addressed(self, m: Any) -> bool:
        """Commands addressed to us, by MAVLink's routing rules: target 0 is broadcast.

        A command for our system (or 0) and our component is always answered; a broadcast one
        (component 0) only when it is ours (survey, cancel): other broadcast commands belong to
        the autopilot, and a second ACK from us would confuse the ground station.
        """
        if m.target_system not in (0, self.link.system_id):
            return False
        return m.target_component == self.link.component_id or (
            m.target_component == 0 and m.command in (MAV_CMD_SURVEY, MAV_CMD_SURVEY_CANCEL))

    async def _command_loop(self) -> None:
        # Commands queue from construction on (the link already sends our heartbeat, so a
        # ground station may command us before run() starts): none is left unanswered.
        async for msg in self._commands:
            self._on_command(msg)

    def _refuse(self, src: int, comp: int, cmd: int, reason: str) -> None:
        self.refused[reason] = self.refused.get(reason, 0) + 1
        log.warning("command %d from %d/%d refused: %s", cmd, src, comp, reason)
        self._ack(src, comp, cmd, mavlink.MAV_RESULT_DENIED)

    def _on_command(self, msg: Any) -> None:
        src, comp, cmd = msg.get_srcSystem(), msg.get_srcComponent(), msg.command
        if cmd not in (MAV_CMD_SURVEY, MAV_CMD_SURVEY_CANCEL):
            self._ack(src, comp, cmd, mavlink.MAV_RESULT_UNSUPPORTED)
            return
        if src not in self.cfg.gcs_system_ids:
            self._refuse(src, comp, cmd, "not a configured ground station")
            return
        if self.require_signing:
            verdict = signature_verdict(msg)
            if verdict != "signed":
                self._refuse(src, comp, cmd, verdict if verdict != "bad signature" else
                             "bad signature (wrong key or replayed)")
                return
        if cmd == MAV_CMD_SURVEY_CANCEL and msg.param1 == CANCEL_PARAM_REJECT:
            self._on_reject_command(msg)
            return
        if cmd == MAV_CMD_SURVEY_CANCEL:
            if msg.param1 != 0.0:
                self._ack(src, comp, cmd, mavlink.MAV_RESULT_DENIED)
                self.link.statustext(f"dropzone: param1 {msg.param1:g} of command 31011 is neither 0 (cancel) nor "
                                     "1 (reject zone)", mavlink.MAV_SEVERITY_WARNING)
                return
            ok = self.cancel(f"cancelled by {src}/{comp}")
            self._ack(src, comp, cmd, mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_FAILED)
            return
        r = self._requester
        if self.machine.busy and r is not None and r.resent(msg, src, comp):
            # A retransmission of the command that started this survey (our ACK was lost).
            self._ack(src, comp, cmd, mavlink.MAV_RESULT_ACCEPTED, 0, r.survey_id)
            return
        last = self._last_final
        if not self.machine.busy and last is not None and last[0].resent(msg, src, comp):
            last[1]()  # a retransmission after the survey ended: the final result again
            return
        try:
            request = request_from_command(msg)
        except InputError as exc:
            self._ack(src, comp, cmd, mavlink.MAV_RESULT_DENIED)
            self.link.statustext(f"dropzone: survey refused: {exc}", mavlink.MAV_SEVERITY_WARNING)
            return
        res = self.submit(request)
        if not res.accepted:
            self._ack(src, comp, cmd, mavlink.MAV_RESULT_TEMPORARILY_REJECTED, 0, res.survey_id)
            why = f"busy with survey {res.survey_id}" if res.reason == "busy" else res.reason
            self.link.statustext(f"dropzone: {why}", mavlink.MAV_SEVERITY_WARNING)
            return
        self._requester = _Requester(src, comp, res.survey_id, _command_params(msg))
        self._ack(src, comp, cmd, mavlink.MAV_RESULT_ACCEPTED, 0, res.survey_id)

    def _on_reject_command(self, msg: Any) -> None:
        """MAV_CMD_USER_2 with param1 = 1: reject zone param2 (0 = the one approached)."""
        src, comp, cmd = msg.get_srcSystem(), msg.get_srcComponent(), msg.command
        who = (src, comp)
        if msg.confirmation > 0 and self._reject_requester == who:
            if self._reject_task is not None and not self._reject_task.done():
                self._ack(src, comp, cmd, mavlink.MAV_RESULT_IN_PROGRESS)  # a retransmission: still at it
                return
            if self._reject_final is not None and self._reject_final[0] == who:
                self._reject_final[1]()
                return
        self._reject_requester, self._reject_final = who, None
        rank_f = msg.param2
        if not (math.isfinite(rank_f) and rank_f >= 0 and float(rank_f).is_integer()):
            self._ack(src, comp, cmd, mavlink.MAV_RESULT_DENIED)
            self.link.statustext(f"dropzone: reject refused: param2 (zone rank) must be a non-negative integer, "
                                 f"got {rank_f}", mavlink.MAV_SEVERITY_WARNING)
            return

        def done(ev: Redecision) -> None:
            result = mavlink.MAV_RESULT_ACCEPTED if ev.ok else mavlink.MAV_RESULT_FAILED
            send = functools.partial(self._ack, src, comp, cmd, result, 100, ev.zone_rank or 0)
            self._reject_final = (who, send)
            send()
            with contextlib.suppress(RuntimeError):
                loop = asyncio.get_running_loop()
                for delay_s in FINAL_ACK_REPEATS_S:
                    loop.call_later(delay_s, send)

        verdict = self.reject(int(rank_f), by=f"{src}/{comp}", on_done=done)
        if not verdict.accepted:
            refusal = functools.partial(self._ack, src, comp, cmd, mavlink.MAV_RESULT_TEMPORARILY_REJECTED
                                        if verdict.busy else mavlink.MAV_RESULT_DENIED, 0, verdict.rank)
            self._reject_final = (who, refusal)
            refusal()
            self.link.statustext(f"dropzone: reject refused: {verdict.reason}", mavlink.MAV_SEVERITY_WARNING)
        elif not verdict.done:
            self._ack(src, comp, cmd, mavlink.MAV_RESULT_IN_PROGRESS, 0, verdict.rank)

    # ------------------------------------------------------------------ state machine listener

    def on_status(self, status: SurveyStatus, previous: SurveyState) -> None:
        """Narrate transitions (STATUSTEXT), mark them on disk and report progress to the requester."""
        transition = status.state != previous
        sf = self._state_file
        if transition and sf is not None and sf.survey_id == status.survey_id:
            req = status.request
            sf.write(str(status.state), stage=status.stage, progress=status.progress, message=status.message,
                     error=status.error, request=None if req is None else dict(req.__dict__))
        if transition:
            sev = mavlink.MAV_SEVERITY_ERROR if status.state is SurveyState.FAILED else mavlink.MAV_SEVERITY_INFO
            self.link.statustext(f"dropzone {status.survey_id}: {status.state}: {status.message}", sev)
        r = self._requester
        if r is None or r.survey_id != status.survey_id:
            return
        pct = int(round(100 * status.progress))
        if status.state is SurveyState.DONE:
            self._final_ack(r, mavlink.MAV_RESULT_ACCEPTED, 100)
        elif status.state is SurveyState.FAILED:
            res = MAV_RESULT_CANCELLED if status.error.startswith("cancelled") else mavlink.MAV_RESULT_FAILED
            self._final_ack(r, res, pct)
        else:
            now = time.monotonic()
            if transition or now - self._last_progress_ack >= self.progress_period_s:
                self._last_progress_ack = now
                self._ack(r.system_id, r.component_id, MAV_CMD_SURVEY, mavlink.MAV_RESULT_IN_PROGRESS,
                          min(pct, 99), r.survey_id)

    def _final_ack(self, r: _Requester, result: int, pct: int) -> None:
        """The survey's final COMMAND_ACK, repeated: a single lost packet must not leave the ground
        station waiting for a result that was sent.  A retransmitted command from the same
        requester after the end is answered with it too (see :meth:`_on_command`)."""
        send = functools.partial(self._ack, r.system_id, r.component_id, MAV_CMD_SURVEY, result, pct, r.survey_id)
        self._last_final = (r, send)
        send()
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:
            return
        for delay_s in FINAL_ACK_REPEATS_S:
            loop.call_later(delay_s, send)

    # ------------------------------------------------------------------ the survey

    @property
    def _live_enabled(self) -> bool:
        return self.cfg.live_processing and self.pipeline is default_pipeline

    async def _refill_standby(self) -> None:
        """Start the next survey's live worker now (:func:`mission.live.live_standby`: it imports
        OpenCV, torch and CasADi while nothing is being captured).  A survey starting meanwhile
        waits for this start (the lock) instead of going without."""
        if not self._live_enabled:
            return
        async with self._standby_lock:
            if self._standby is not None:
                if self._standby.alive:
                    return
                dead, self._standby = self._standby, None
                await dead.close()
            now = time.monotonic()
            if now - self._standby_started < STANDBY_MIN_INTERVAL_S:
                return  # surveys failing in a row (no camera) must not spawn a process each
            self._standby_started = now
            from mission.live import live_standby

            worker = Worker(live_standby, (), {}, gated=True, jobs=True)
            try:
                await worker.start()
            except OSError as exc:  # no process could be spawned: the batch worker will say so too
                log.warning("live worker did not start (%s): processing after the capture", exc)
                await worker.close()
                return
            self._standby = worker

    def _start_refill(self) -> None:
        """:meth:`_refill_standby` as a task of the daemon's TaskGroup (none while it shuts down)."""
        if self._tg is None or not self._live_enabled:
            return
        coro = self._refill_standby()
        try:
            self._tg.create_task(coro, name="daemon-live-standby")
        except RuntimeError:  # the TaskGroup is shutting down
            coro.close()

    async def _start_live(self, bundle_dir: Path, out_dir: Path) -> Worker | None:
        """The standby worker, given this survey; None when live processing is off or no worker
        could be started (processing then runs as a batch after the capture)."""
        if not self._live_enabled:
            return None
        if self._standby is not None and not self._standby.alive:
            log.warning("standby live worker exited with code %s; starting another", self._standby.exitcode)
        await self._refill_standby()  # a no-op while the standby is alive
        worker, self._standby = self._standby, None
        if worker is not None:
            worker.send((bundle_dir, out_dir, self.config, self.oracle, {"outputs": False}))
        return worker

    async def _process(self, live: Worker | None, bundle_dir: Path, out_dir: Path,
                       on_progress: Callable[[str, float], None], summary: dict[str, Any]) -> Any:
        """The pipeline's result: from the live worker, released now, or — when it is off, gone or
        dies — from a fresh batch worker over the bundle on disk (:func:`mission.live.collect`)."""
        args, kwargs = (bundle_dir, out_dir, self.config), {"oracle": self.oracle}
        if live is None:  # a custom pipeline (tests, the demo's oracle) need not take ``live``
            summary["live"] = {"mode": "batch", "reason": "live processing off"}
            return await run_in_worker(self.pipeline, args, kwargs, on_progress=on_progress,
                                       stage_budget_s=self.cfg.stage_budget_s)
        from mission.live import collect

        kwargs["outputs"] = False  # the live path's pipeline is run_survey: outputs after the upload
        result, summary["live"] = await collect(live, self.pipeline, args, kwargs, on_progress=on_progress,
                                                stage_budget_s=self.cfg.stage_budget_s)
        if summary["live"].get("mode") == "batch":
            self.link.statustext("dropzone: live worker lost, batch processing", mavlink.MAV_SEVERITY_WARNING)
        return result

    @staticmethod
    def _record_latency(summary: dict[str, Any], out_dir: Path, last_frame_t: float | None, plan_ready: float,
                        uploaded: float) -> None:
        """``last_frame_to_verified_upload_s`` (and the pipeline's share of it, to the plan) in the
        summary and in ``OUT/report.json``; times on the companion's monotonic clock."""
        if last_frame_t is None:
            return
        latency = {"last_frame_to_verified_upload_s": round(uploaded - last_frame_t, 3),
                   "last_frame_to_plan_s": round(plan_ready - last_frame_t, 3),
                   "upload_s": round(uploaded - plan_ready, 3)}
        summary["latency"] = latency
        path = out_dir / "report.json"
        try:
            report = json.loads(path.read_text())
            report["latency"] = latency
            atomic.write_json(path, report)
        except (OSError, ValueError) as exc:  # the mission is up; a report we cannot amend is only logged
            log.warning("could not add the latency to %s: %s", path, exc)

    async def _run_survey(self, request: SurveyRequest, survey_id: int) -> None:
        m = self.machine
        summary: dict[str, Any] = {"survey_id": survey_id}
        t0 = time.monotonic()
        try:
            await self._survey(request, survey_id, summary)
        except asyncio.CancelledError:
            m.fail(self._cancel_reason or "cancelled (daemon stopping)", summary)
            self._cancel_reason = ""
        except DropzoneError as exc:
            log.warning("survey %d failed: %s: %s", survey_id, type(exc).__name__, exc)
            m.fail(f"{type(exc).__name__}: {exc}", summary)
        except OSError as exc:  # the survey folder cannot be written (disk full, read-only)
            log.warning("survey %d failed: storage: %s", survey_id, exc)
            m.fail(f"CaptureStorageError: {exc}", summary)
        except Exception as exc:  # a bug must not take the daemon down
            log.exception("survey %d crashed", survey_id)
            m.fail(f"internal error: {type(exc).__name__}: {exc}", summary)
        finally:
            summary["elapsed_s"] = round(time.monotonic() - t0, 3)

    async def _survey(self, request: SurveyRequest, survey_id: int, summary: dict[str, Any]) -> None:
        m, link, cfg = self.machine, self.link, self.cfg
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S")
        bundle_dir = Path(cfg.survey_dir) / f"{stamp}-{survey_id:04d}"
        out_dir = bundle_dir.with_name(bundle_dir.name + "-out")
        summary.update(bundle=str(bundle_dir), out=str(out_dir))
        try:
            bundle_dir.mkdir(parents=True, exist_ok=False)
        except OSError as exc:
            raise CaptureStorageError(f"cannot create survey folder {bundle_dir}: {exc.strerror or exc}") from exc
        self.kept = None  # a new survey replaces the plan behind the old mission
        self._state_file = SurveyStateFile(bundle_dir, survey_id)
        self._state_file.write("CAPTURING", stage="capture", message="capturing", request=dict(request.__dict__))
        self._stop_capture = ""
        mark = getattr(self.camera, "mark_seen", None)
        if mark is not None:
            mark()
        meta = SurveyMeta(vehicle_id=cfg.vehicle_id, origin=link.origin,
                          notes=f"survey {survey_id} requested by {request.origin} {request.requester}",
                          extra={"odometry_source": self.assembler.source})
        ccfg = self.config.capture
        recorder = SurveyRecorder(self.camera, self.odometry, bundle_dir, meta, self.camera_model,
                                  link_ok=lambda: link.connected, should_stop=lambda: self._stop_capture,
                                  odometry_timeout_s=ccfg.odometry_timeout_s, max_pending=ccfg.max_pending_frames,
                                  min_contrast=ccfg.min_frame_contrast)
        live = await self._start_live(bundle_dir, out_dir)
        try:
            cap = await recorder.record(request.duration_s, request.max_frames,
                                        progress=lambda f, msg: m.progress(f, msg, "capture"))
            summary["capture"] = {"frames": cap.frames, "skipped_no_odometry": cap.skipped_no_odometry,
                                  "skipped_source": cap.skipped_source, "skipped_blank": cap.skipped_blank,
                                  "skipped_invalid": cap.skipped_invalid, "dropped_pending": cap.dropped_pending,
                                  "odometry_samples": cap.odometry_samples,
                                  "duration_s": round(cap.duration_s, 3), "stopped": cap.stopped}
            require_frames(cap, ccfg.min_good_frames)
            if recorder.writer is not None and link.origin is not None and meta.origin is None:
                try:
                    recorder.writer.update_meta(SurveyMeta(**{**meta.__dict__, "origin": link.origin}))
                except OSError as exc:
                    raise CaptureStorageError(f"survey bundle {bundle_dir}: cannot update survey.json: {exc}") from exc
            link.statustext(f"dropzone {survey_id}: captured {cap.frames} frames")

            m.advance(SurveyState.PROCESSING, "processing", "start")

            def on_progress(stage: str, frac: float) -> None:
                if m.state is SurveyState.PROCESSING and stage.startswith(PLANNING_STAGES):
                    m.advance(SurveyState.PLANNING, f"planning: {stage}", stage)
                m.progress(frac, f"{stage} {frac:.0%}", stage)

            result = await self._process(live, bundle_dir, out_dir, on_progress, summary)
        finally:
            if live is not None:
                await live.close()
            self._start_refill()
        plan_ready = time.monotonic()
        try:
            done = await self._deliver(result, request, survey_id, summary, cap, plan_ready)
        finally:
            await self._deferred_outputs(result)
        m.finish(summary, done)

    async def _deferred_outputs(self, result: Any) -> None:
        """The figures and report.html the live worker left for after the upload (in a thread:
        the event loop keeps serving the link); a failure is logged, never the survey's."""
        if not (result.report.get("outputs") or {}).get("deferred"):
            return
        from mission.pipeline import write_survey_outputs

        try:
            await asyncio.to_thread(write_survey_outputs, result, self.config)
        except Exception as exc:  # noqa: BLE001 - the mission is already decided
            log.warning("survey outputs in %s failed: %s: %s", result.out_dir, type(exc).__name__, exc)

    async def _deliver(self, result: Any, request: SurveyRequest, survey_id: int, summary: dict[str, Any],
                       cap: Any, plan_ready: float) -> str:
        """Mission items from the plan, uploaded, verified and (if asked) started; what the survey
        finished with."""
        m, link, cfg = self.machine, self.link, self.cfg
        self.last_result = result
        summary["stopped_after"] = result.stopped_after
        summary["report"] = {k: result.report.get(k) for k in ("selected_zone", "timings_s", "scale")
                             if k in result.report}
        if m.state is SurveyState.PROCESSING:
            m.advance(SurveyState.PLANNING, "planning", "plan")
        if result.plan is None:
            if request.upload:
                raise InputError(f"no mission plan: pipeline stopped after {result.stopped_after!r}")
            return f"no mission: pipeline stopped after {result.stopped_after}"
        origin = result.origin or link.origin
        if origin is None:
            raise InputError("no vehicle origin (GPS_GLOBAL_ORIGIN not received, none in the bundle)")
        items, include_home, flavour = self._items(result.plan, origin)
        summary["mission"] = {"items": len(items), "action": cfg.deploy_action}
        if not request.upload:
            return f"mission of {len(items)} items planned; upload not requested"
        m.advance(SurveyState.UPLOADING, f"uploading {len(items)} items", "upload")
        client = MissionClient(link, cfg.upload_item_timeout_s, cfg.upload_retries, cfg.on_upload_failure)
        report = await client.upload_and_verify(items, skip_home=include_home)
        self.last_upload = report
        summary["upload"] = report.to_dict()
        if not report.ok:
            raise UploadFailed(f"{report.error}; previous mission {report.previous_mission}")
        self._record_latency(summary, Path(result.out_dir), cap.last_frame_t, plan_ready, time.monotonic())
        link.statustext(f"dropzone {survey_id}: mission of {len(items)} items uploaded and verified")
        ddto = getattr(result, "ddto", None)
        if ddto is not None and len(ddto.zones) > 0:
            self._mission_current = None
            self.kept = KeptPlan(survey_id, ddto, 0, Path(result.out_dir), origin, request.start, items=len(items),
                                 action=cfg.deploy_action)
        if request.start:
            await client.start(flavour)
            summary["started"] = True
        return f"mission of {len(items)} items uploaded and verified"

