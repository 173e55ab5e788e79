"""Run the survey pipeline in a spawned worker process, with a time budget per stage.

Perception and planning are CPU-heavy; in a separate process they cannot starve the event loop
that keeps heartbeats, telemetry and commands flowing.  A plain ``multiprocessing`` process
(spawn context) is used rather than a ``ProcessPoolExecutor`` because a pool cannot stop a task
that is already running: a stage that exceeds its budget here terminates the process.

The worker calls ``fn(*args, progress=cb, **kwargs)``; ``cb(stage, fraction)`` messages come
back over a queue and the parent tracks how long the current stage has been running.

On Linux the worker asks the kernel to SIGKILL it when its parent dies (``PR_SET_PDEATHSIG``):
a daemon killed with SIGKILL leaves no orphaned pipeline behind to write half a plan.
"""

from __future__ import annotations

import asyncio
import ctypes
import logging
import multiprocessing as mp
import os
import pickle
import queue as queue_mod
import signal
import sys
import time
import traceback
from collections.abc import Callable
from typing import Any

from perception.errors import DropzoneError

__all__ = ["StageBudgetExceeded", "Worker", "WorkerCrashed", "run_in_worker"]

log = logging.getLogger("dropzone.worker")


class StageBudgetExceeded(DropzoneError):
    """A processing stage ran past ``MissionConfig.stage_budget_s`` and was stopped."""


class WorkerCrashed(DropzoneError):
    """The worker process died or raised something that is not a DropzoneError."""


def _die_with_parent(parent_pid: int) -> None:
    """SIGKILL this process when its parent exits (Linux); a no-op elsewhere."""
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)


def _entry(q: Any, fn: Callable[..., Any], args: tuple, kwargs: dict, parent_pid: int | None = None) -> None:
    if parent_pid is not None:
        _die_with_parent(parent_pid)

    def progress(stage: str, fraction: float) -> None:
        q.put(("progress", str(stage), float(fraction)))

    try:
        q.put(("result", fn(*args, progress=progress, **kwargs)))
    except BaseException as exc:  # noqa: BLE001 - everything is reported to the parent
        tb = traceback.format_exc()
        try:
            pickle.dumps(exc)
            q.put(("error", exc, tb))
        except Exception:  # noqa: BLE001
            q.put(("error", WorkerCrashed(f"{type(exc).__name__}: {exc}"), tb))


def _get(q: Any, timeout_s: float) -> Any:
    try:
        return q.get(timeout=timeout_s)
    except queue_mod.Empty:
        return None


class Worker:
    """One spawned process running ``fn(*args, progress=..., **kwargs)``.

    With ``gated`` the function also gets ``go=`` (a multiprocessing Event) that :meth:`release`
    sets, with ``jobs`` a ``jobs=`` queue that :meth:`send` feeds: the daemon starts a standby
    worker ahead of a survey (it imports what the pipeline needs), sends it the survey when the
    capture starts (it does per-frame work until released, see :mod:`mission.live`) and releases
    it when the capture has ended.  Stage budgets count from
    :meth:`result` on, so the capture's length never counts against one.
    """

    def __init__(self, fn: Callable[..., Any], args: tuple = (), kwargs: dict | None = None, *,
                 gated: bool = False, jobs: bool = False) -> None:
        self._ctx = mp.get_context("spawn")
        self._q = self._ctx.Queue()
        kw = dict(kwargs or {})
        self._go = self._ctx.Event() if gated else None
        if self._go is not None:
            kw["go"] = self._go
        self._jobs = self._ctx.Queue() if jobs else None
        if self._jobs is not None:
            kw["jobs"] = self._jobs
        self._proc = self._ctx.Process(target=_entry, args=(self._q, fn, args, kw, os.getpid()),
                                       name="dropzone-worker", daemon=True)

    async def start(self) -> Worker:
        await asyncio.get_running_loop().run_in_executor(None, self._proc.start)
        return self

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    @property
    def exitcode(self) -> int | None:
        return self._proc.exitcode

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    def send(self, job: Any) -> None:
        """Hand a started ``jobs`` worker its job (``jobs.get()`` in the function returns it)."""
        if self._jobs is None:
            raise ValueError("this worker takes no jobs")  # a programming error
        self._jobs.put(job)

    def release(self) -> None:
        """Set the ``go`` event of a gated worker (a no-op otherwise)."""
        if self._go is not None:
            self._go.set()

    async def result(self, on_progress: Callable[[str, float], None] | None = None,
                     stage_budget_s: float = 300.0, poll_s: float = 0.1) -> Any:
        """The function's result or its exception (see :func:`run_in_worker`); closes the worker."""
        q, proc = self._q, self._proc
        loop = asyncio.get_running_loop()
        stage, stage_t0 = "start", time.monotonic()
        dead_polls = 0
        try:
            while True:
                item = await loop.run_in_executor(None, _get, q, poll_s)
                now = time.monotonic()
                if item is None:
                    if not proc.is_alive():
                        dead_polls += 1  # drain what the process may have queued before exiting
                        if dead_polls > 3:
                            raise WorkerCrashed(f"worker process exited with code {proc.exitcode} "
                                                f"during stage {stage!r}")
                    if now - stage_t0 > stage_budget_s:
                        raise StageBudgetExceeded(f"stage {stage!r} exceeded its budget of {stage_budget_s:g} s")
                    continue
                kind = item[0]
                if kind == "progress":
                    _, name, frac = item
                    if name != stage:
                        stage, stage_t0 = name, now
                    elif now - stage_t0 > stage_budget_s:
                        raise StageBudgetExceeded(f"stage {stage!r} exceeded its budget of {stage_budget_s:g} s")
                    if on_progress is not None:
                        on_progress(name, frac)
                elif kind == "result":
                    return item[1]
                else:
                    _, exc, tb = item
                    if not isinstance(exc, DropzoneError):
                        log.error("worker raised:\n%s", tb)
                        raise WorkerCrashed(f"{type(exc).__name__}: {exc}") from exc
                    raise exc
        finally:
            await self.close()

    async def close(self) -> None:
        """Stop the process (terminate, then kill) and close its queue; safe to call twice."""
        proc = self._proc
        if proc.pid is not None:
            if proc.is_alive():
                proc.terminate()
            await asyncio.get_running_loop().run_in_executor(None, proc.join, 2.0)
            if proc.is_alive():
                proc.kill()
        self._q.close()
        if self._jobs is not None:
            self._jobs.close()


async def run_in_worker(
    fn: Callable[..., Any],
    args: tuple = (),
    kwargs: dict | None = None,
    *,
    on_progress: Callable[[str, float], None] | None = None,
    stage_budget_s: float = 300.0,
    poll_s: float = 0.1,
) -> Any:
    """``fn(*args, progress=..., **kwargs)`` in a spawned process; its result or its exception.

    :class:`StageBudgetExceeded` when one stage (the time between progress reports naming a new
    stage, the first one starting at launch) runs longer than ``stage_budget_s``;
    :class:`WorkerCrashed` when the process dies without a result.  Cancelling the awaiting
    task terminates the process.
    """
    worker = Worker(fn, args, kwargs)
    try:
        await worker.start()
    except BaseException:
        await worker.close()
        raise
    return await worker.result(on_progress, stage_budget_s, poll_s)
