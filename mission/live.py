"""Process while capturing: the daemon's live worker (:func:`live_survey`, in the worker process) and
the daemon's side of it (:func:`collect`).

:func:`live_survey` is started with the capture.  Until ``go`` is set (the capture has ended) it
watches the bundle being written (``frames.csv`` lists a frame only once its image and the
odometry covering it are on disk, see :class:`mission.capture.SurveyRecorder`) and hands each new
frame to :class:`perception.backends.classical.live.LiveMatcher`, which stores features,
verified pairs, registration checkpoints and their depth maps in ``OUT/cache/``, and to
:class:`perception.segmentation.flow_cache.LiveFlow`, which stores the segmentation's optical flow
from the frame before — the cache :func:`mission.pipeline.run_survey` reads.  Then it runs
:func:`~mission.pipeline.run_survey` itself, in the same warm process: the daemon starts it ahead of the survey as
:func:`live_standby`, which imports OpenCV, torch and CasADi and then waits for its survey.
``dropzone survey`` runs the same ``run_survey`` with an empty cache: the result is the same,
only later.

The live part can only save time, never change a result: it reads committed frames, writes
cache entries atomically, and whatever it did not get to (it fell behind, a frame would not
read, it raised) the batch run computes.  A failure is logged and reported in
``report.json["live"]``; the daemon falls back to a fresh batch worker when this process dies.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from perception.config import Config

__all__ = ["live_survey", "live_standby", "collect", "CACHE_DIRNAME", "LIVE_BACKENDS"]

log = logging.getLogger("dropzone.live")

#: The cache folder inside a survey's output folder.
CACHE_DIRNAME = "cache"
#: Reconstruction backends with per-frame work to do while capturing.
LIVE_BACKENDS = ("classical",)


class _Watcher:
    """New rows of a bundle's ``frames.csv`` (frames are decoded one at a time, when processed)."""

    def __init__(self, bundle_dir: Path) -> None:
        self.root = Path(bundle_dir)
        self.listed = 0
        self.camera: Any = None
        self._mtime = 0.0

    def new_records(self) -> list[Any]:
        from perception.bundle import read_camera, read_frames_csv
        from perception.errors import InputError

        csv = self.root / "frames.csv"
        try:
            mtime = csv.stat().st_mtime_ns
        except FileNotFoundError:
            return []
        if mtime == self._mtime:
            return []
        self._mtime = mtime
        try:
            rows = read_frames_csv(csv)
        except InputError as exc:  # not a listing yet (or a bad one: the batch run reports it)
            log.debug("frames.csv not readable yet: %s", exc)
            return []
        if self.camera is None:
            self.camera = read_camera(self.root / "camera.json")
        new, self.listed = rows[self.listed:], len(rows)
        return new

    def load(self, rec: Any) -> Any:
        from perception.bundle import load_image
        from perception.types import Frame

        path = self.root / rec.file
        return Frame(rec.index, rec.t, load_image(path, (self.camera.width, self.camera.height)), path)


def _warm_imports() -> None:
    """Import what the stages need before they run (torch alone takes seconds)."""
    import mission.pipeline  # noqa: F401
    import perception.backends.classical.live  # noqa: F401
    import perception.segmentation.classical  # noqa: F401
    import planner.landing  # noqa: F401


def live_standby(progress: Callable[[str, float], None] | None = None, go: Any = None, jobs: Any = None,
                 poll_s: float = 0.05) -> Any:
    """A worker started ahead of a survey: imports what the pipeline needs, then waits for its job
    ``(bundle_dir, out_dir, config, oracle, survey_kwargs)`` on ``jobs`` and runs :func:`live_survey`.

    So the capture's seconds go to frames, not to starting Python and importing OpenCV, torch and
    CasADi (several seconds of CPU; the whole of a 12 s capture on a loaded machine).
    """
    if jobs is None:
        raise ValueError("live_standby needs the jobs queue")  # a programming error
    _warm_imports()
    bundle_dir, out_dir, config, oracle, survey_kwargs = jobs.get()
    return live_survey(bundle_dir, out_dir, config, oracle, progress=progress, go=go, poll_s=poll_s, **survey_kwargs)


def _watch(bundle_dir: Path, out_dir: Path, config: Config, go: Any, status: dict[str, Any], poll_s: float,
           oracle: str | None = None) -> None:
    """Feed new frames to the live matcher (and the segmentation's flow, unless its backend has none
    or an oracle replaces it) until ``go`` is set; ``status`` counts what was done."""
    from perception.backends.classical.live import LiveMatcher
    from perception.segmentation.flow_cache import FLOWS_DIRNAME, LiveFlow

    watcher = _Watcher(bundle_dir)
    matcher: LiveMatcher | None = None
    flow = None
    if config.segmentation.backend in LiveFlow.BACKENDS and oracle not in ("semantics", "all"):
        flow = LiveFlow(out_dir / CACHE_DIRNAME / FLOWS_DIRNAME, config.segmentation)
    warm = False
    while not go.is_set():
        records = watcher.new_records()
        if not records:
            if not warm and status["frames"]:  # idle, frames first: import what the batch stages need
                _warm_imports()
                warm = True
                continue
            go.wait(poll_s)
            continue
        for rec in records:
            if go.is_set():
                break  # the batch run takes the rest, on every core
            frame = watcher.load(rec)
            if matcher is None:
                matcher = LiveMatcher(watcher.camera, out_dir / CACHE_DIRNAME, config.reconstruction)
            t0 = time.perf_counter()
            step = matcher.add(frame)
            status["frames"] += 1
            status["pairs"] += step.pairs_tried
            status["checkpoints"] += step.checkpoint_registered is not None
            if flow is not None:
                status["flows"] += flow.add(frame)
            status["busy_s"] = round(status["busy_s"] + time.perf_counter() - t0, 3)
    watcher.new_records()
    status["behind"] = watcher.listed - status["frames"]


def live_survey(bundle_dir: str | Path, out_dir: str | Path, config: Config, oracle: str | None = None,
                progress: Callable[[str, float], None] | None = None, go: Any = None,
                poll_s: float = 0.05, **survey_kwargs: Any) -> Any:
    """Per-frame work while ``go`` (a multiprocessing Event) is unset, then :func:`run_survey`.

    Returns the :class:`~mission.pipeline.SurveyResult`; ``report["live"]`` says what the live
    part did (``frames``, ``pairs``, registration ``checkpoints``, segmentation ``flows`` (maps
    between consecutive frames), ``busy_s``, ``behind`` at the end of capture, ``capture_cpu_s``
    this process's CPU seconds until then, ``error``).
    """
    from mission.pipeline import run_survey

    bundle_dir, out_dir = Path(bundle_dir), Path(out_dir)
    status: dict[str, Any] = {"mode": "live", "frames": 0, "pairs": 0, "checkpoints": 0, "flows": 0, "busy_s": 0.0,
                              "behind": 0}
    if go is None:
        raise ValueError("live_survey needs the go event")  # a programming error, not bad input
    if config.reconstruction.backend not in LIVE_BACKENDS or oracle in ("geometry", "all"):
        status["mode"] = f"batch (no per-frame work for reconstruction {config.reconstruction.backend!r}" \
                         f"{' / oracle ' + oracle if oracle else ''})"
        go.wait()
    else:
        try:
            _watch(bundle_dir, out_dir, config, go, status, poll_s, oracle)
        except Exception as exc:  # noqa: BLE001 - the batch run computes what the live part did not
            log.warning("live worker stopped after %d frames: %s: %s; the batch run does the rest",
                        status["frames"], type(exc).__name__, exc, exc_info=True)
            status["error"] = f"{type(exc).__name__}: {exc}"
            status["mode"] = "batch after live failure"
            go.wait()
    status["capture_cpu_s"] = round(time.process_time(), 2)  # this process's CPU until the capture ended
    return run_survey(bundle_dir, out_dir, config, oracle=oracle, progress=progress,  # type: ignore[arg-type]
                      live=status, **survey_kwargs)


async def collect(live: Any, pipeline: Callable[..., Any], args: tuple, kwargs: dict[str, Any], *,
                  on_progress: Callable[[str, float], None] | None = None, stage_budget_s: float = 300.0,
                  ) -> tuple[Any, dict[str, Any]]:
    """Parent side: release the live worker (a :class:`mission.worker.Worker` running
    :func:`live_survey` with ``args``/``kwargs``, or None) and return ``(result, live report)``.

    When it is gone (crashed, killed, out of memory) or dies before its result, ``pipeline(*args,
    **kwargs, live=...)`` runs in a fresh batch worker over the bundle on disk — every committed
    frame is there, and the cache entries it left are whole files (atomic writes), so the result
    is the one a batch run gives.  The live report then says ``mode: batch`` and why.
    """
    from mission.worker import WorkerCrashed, run_in_worker

    reason = "live processing off"
    if live is not None and not live.alive:
        reason = f"live worker exited with code {live.exitcode} during the capture"
    elif live is not None:
        live.release()
        try:
            result = await live.result(on_progress, stage_budget_s)
        except WorkerCrashed as exc:
            reason = f"live worker failed: {exc}"
        else:
            return result, dict(result.report.get("live") or {})
    if live is not None:
        await live.close()
        log.warning("%s: processing the bundle in a fresh batch worker", reason)
    report = {"mode": "batch", "reason": reason}
    result = await run_in_worker(pipeline, args, {**kwargs, "live": report}, on_progress=on_progress,
                                 stage_budget_s=stage_budget_s)
    return result, report
