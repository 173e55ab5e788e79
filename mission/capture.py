"""Frame sources behind one async-iterator interface, and the survey recorder.

``open_source(spec)`` parses a camera SOURCE (DESIGN.md): a device index (``0``), a video file,
an ``rtsp://``/``http://`` URI or a GStreamer pipeline (contains ``!``) — read by OpenCV
``VideoCapture`` in a thread — or ``dir:PATH``, a folder where images appear over time (only
files renamed into place are read: names starting with ``.`` or ending ``.tmp`` are skipped).
Other schemes can be added with :func:`register_source` (the simulated vehicle's renderer).
Every frame is stamped on the companion clock (``time.monotonic()``).

:class:`SurveyRecorder` pulls frames for a survey, pairs each with odometry from the
:class:`~mission.odometry_buffer.OdometryBuffer` and writes both incrementally through
:class:`perception.bundle.BundleWriter`, so a crash loses at most the frame being written:
odometry is flushed to ``odometry.csv`` before each frame is listed in ``frames.csv``, so the
bundle on disk reads (:func:`perception.bundle.read_bundle`) after a SIGKILL at any point.

Faults the recorder absorbs (counted in :class:`CaptureResult`, capture goes on): unreadable or
truncated files (the source's ``skipped``), blank frames (black, covered lens, stuck sensor:
pixel standard deviation below ``min_contrast``), frames that do not fit the bundle (another
size, time not after the previous frame).  Faults that stop the capture (``stopped``): the
survey duration or frame count reached, the source ending, the link lost, odometry silent for
``odometry_timeout_s`` ("odometry lost"), or a caller's ``should_stop`` reason (an autopilot
reboot).  A failed write (disk full, read-only medium) raises :class:`CaptureStorageError`
after closing the bundle, which keeps every frame committed so far.  Frames waiting for
odometry are held in memory, at most ``max_pending`` of them (the oldest are dropped first).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import threading
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from mission.odometry_buffer import OdometryBuffer
from perception.bundle import IMAGE_SUFFIXES, BundleWriter, SurveyMeta, load_image
from perception.errors import DropzoneError, InputError, LinkError
from perception.types import CameraModel

__all__ = [
    "CapturedFrame",
    "FrameSource",
    "DirectorySource",
    "VideoCaptureSource",
    "open_source",
    "register_source",
    "CaptureResult",
    "CaptureStorageError",
    "SurveyRecorder",
    "frame_contrast",
]

log = logging.getLogger("dropzone.capture")


@dataclass(frozen=True)
class CapturedFrame:
    """One frame: ``image`` (H, W, 3) uint8 RGB, ``t`` companion monotonic seconds."""

    image: np.ndarray
    t: float
    name: str = ""


class FrameSource(Protocol):
    """``async with source: async for frame in source.frames(): ...``."""

    skipped: int

    async def __aenter__(self) -> FrameSource: ...

    async def __aexit__(self, *exc: object) -> None: ...

    def frames(self) -> AsyncIterator[CapturedFrame]: ...


class DirectorySource:
    """Images appearing in ``path`` over time, in name order; each read once.

    A file's time is its modification time mapped onto the monotonic clock (writers rename
    a finished file into place, so mtime is when it was completed).  Undecodable or truncated
    files are skipped and counted in ``skipped``.  Files present before the source opened are
    ignored unless ``include_existing``.
    """

    def __init__(self, path: str | Path, poll_s: float = 0.02, include_existing: bool = False) -> None:
        self.path = Path(path)
        self.poll_s = poll_s
        self.include_existing = include_existing
        self.skipped = 0
        self._seen: set[str] = set()

    async def __aenter__(self) -> DirectorySource:
        if not self.path.is_dir():
            raise InputError(f"camera source dir:{self.path}: not a directory")
        if not self.include_existing:
            self._seen = set(self._listing())
        return self

    async def __aexit__(self, *exc: object) -> None:
        return None

    def mark_seen(self) -> None:
        """Ignore every file present now (a new survey starts from here)."""
        self._seen |= set(self._listing())

    def _listing(self) -> list[str]:
        try:
            names = os.listdir(self.path)
        except OSError as exc:
            raise InputError(f"camera source dir:{self.path}: {exc.strerror}") from exc
        return sorted(n for n in names if not n.startswith(".") and not n.endswith(".tmp")
                      and Path(n).suffix.lower() in IMAGE_SUFFIXES)

    def _read(self, name: str) -> CapturedFrame | None:
        p = self.path / name
        try:
            mtime_wall = p.stat().st_mtime
            image = load_image(p)
        except (OSError, InputError) as exc:
            log.warning("skipping frame %s: %s", p, exc)
            self.skipped += 1
            return None
        now_mono, now_wall = time.monotonic(), time.time()
        t = now_mono - max(0.0, now_wall - mtime_wall)
        return CapturedFrame(image, t, name)

    async def frames(self) -> AsyncIterator[CapturedFrame]:
        loop = asyncio.get_running_loop()
        while True:
            new = [n for n in self._listing() if n not in self._seen]
            for name in new:
                self._seen.add(name)
                frame = await loop.run_in_executor(None, self._read, name)
                if frame is not None:
                    yield frame
            if not new:
                await asyncio.sleep(self.poll_s)


class VideoCaptureSource:
    """OpenCV ``VideoCapture`` (device index, file, RTSP or GStreamer) read in its own thread.

    The newest frame wins: a slow consumer gets the latest image, not a backlog.  A file source
    ends at its last frame.
    """

    def __init__(self, spec: str | int, api: int | None = None) -> None:
        self.spec = spec
        self.api = api
        self.skipped = 0
        self._cap: cv2.VideoCapture | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._queue: asyncio.Queue[CapturedFrame | None] = asyncio.Queue(maxsize=2)
        self._loop: asyncio.AbstractEventLoop | None = None

    async def __aenter__(self) -> VideoCaptureSource:
        self._loop = asyncio.get_running_loop()
        cap = await self._loop.run_in_executor(None, self._open)
        if not cap.isOpened():
            raise InputError(f"camera source {self.spec!r}: OpenCV cannot open it")
        self._cap = cap
        self._thread = threading.Thread(target=self._pump, name=f"camera {self.spec}", daemon=True)
        self._thread.start()
        return self

    def _open(self) -> cv2.VideoCapture:
        if self.api is None:
            return cv2.VideoCapture(self.spec)
        return cv2.VideoCapture(self.spec, self.api)

    def _put(self, item: CapturedFrame | None) -> None:
        if self._queue.full():
            self._queue.get_nowait()
        self._queue.put_nowait(item)

    def _pump(self) -> None:
        assert self._cap is not None and self._loop is not None
        while not self._stop.is_set():
            ok, bgr = self._cap.read()
            t = time.monotonic()
            if not ok:
                self._loop.call_soon_threadsafe(self._put, None)
                return
            if bgr is None or bgr.ndim != 3:
                self.skipped += 1
                continue
            frame = CapturedFrame(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), t)
            self._loop.call_soon_threadsafe(self._put, frame)

    async def __aexit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            await asyncio.get_running_loop().run_in_executor(None, self._thread.join, 2.0)
        if self._cap is not None:
            self._cap.release()

    async def frames(self) -> AsyncIterator[CapturedFrame]:
        while True:
            item = await self._queue.get()
            if item is None:
                return
            yield item


_REGISTRY: dict[str, Callable[[str], FrameSource]] = {}


def register_source(scheme: str, factory: Callable[[str], FrameSource]) -> None:
    """Make ``scheme:REST`` camera specs open ``factory(REST)``."""
    _REGISTRY[scheme] = factory


def open_source(spec: str) -> FrameSource:
    """The frame source named by a camera SOURCE string (see module docstring)."""
    spec = str(spec).strip()
    if not spec:
        raise InputError("empty camera source")
    if spec.isdigit():
        return VideoCaptureSource(int(spec))
    scheme, sep, rest = spec.partition(":")
    if sep and scheme == "dir":
        return DirectorySource(rest)
    if sep and scheme in _REGISTRY:
        return _REGISTRY[scheme](rest)
    if "!" in spec:
        return VideoCaptureSource(spec, cv2.CAP_GSTREAMER)
    if "://" not in spec and not Path(spec).exists():
        raise InputError(f"camera source {spec!r}: no such file, device index or URI")
    return VideoCaptureSource(spec)


class CaptureStorageError(DropzoneError):
    """The survey bundle could not be written (disk full, read-only or vanished medium)."""


def frame_contrast(image: np.ndarray) -> float:
    """Standard deviation of the pixel values (grey levels) on a 4x subsampled grid."""
    return float(np.asarray(image[::4, ::4], dtype=np.float32).std())


@dataclass(frozen=True)
class CaptureResult:
    """What a survey capture wrote: ``frames`` kept, ``skipped`` (no odometry / corrupt), why it stopped.

    ``skipped_source``: unreadable/truncated files; ``skipped_blank``: black or featureless
    frames; ``skipped_invalid``: frames the bundle refused (size change, time going backwards);
    ``dropped_pending``: frames dropped because too many were waiting for odometry.
    """

    bundle_dir: Path
    frames: int
    skipped_no_odometry: int
    skipped_source: int
    odometry_samples: int
    duration_s: float
    stopped: str
    skipped_blank: int = 0
    skipped_invalid: int = 0
    dropped_pending: int = 0
    #: companion monotonic time of the last frame kept (None when none was)
    last_frame_t: float | None = None


class SurveyRecorder:
    """Writes one survey bundle from a frame source and the odometry buffer.

    A frame is committed once odometry *after* its time has arrived (so it can be
    interpolated, and the bundle on disk is always valid); a frame whose bracketing samples
    are more than ``max_gap_s`` apart or span a jump is skipped.  ``link_ok`` is polled: when
    the link is lost capture stops with ``stopped="link lost"``; ``should_stop`` likewise, its
    non-empty return value becoming ``stopped``.
    """

    def __init__(self, source: FrameSource, odometry: OdometryBuffer, bundle_dir: Path,
                 meta: SurveyMeta, camera: CameraModel | None = None, image_format: str = "png",
                 link_ok: Callable[[], bool] = lambda: True, odometry_wait_s: float = 1.0, *,
                 should_stop: Callable[[], str] = lambda: "", odometry_timeout_s: float = 2.0,
                 max_pending: int = 32, min_contrast: float = 3.0) -> None:
        self.source = source
        self.odometry = odometry
        self.bundle_dir = Path(bundle_dir)
        self.meta = meta
        self.camera = camera
        self.image_format = image_format
        self.link_ok = link_ok
        self.odometry_wait_s = odometry_wait_s
        self.should_stop = should_stop
        self.odometry_timeout_s = odometry_timeout_s
        self.max_pending = max(1, int(max_pending))
        self.min_contrast = min_contrast
        self.writer: BundleWriter | None = None
        self._last_odom_t = -np.inf
        self._last_frame_t = -np.inf
        self.skipped_no_odometry = 0
        self.skipped_blank = 0
        self.skipped_invalid = 0
        self.dropped_pending = 0
        self.odometry_samples = 0
        self.committed = 0

    def _writer_for(self, image: np.ndarray) -> BundleWriter:
        if self.writer is None:
            h, w = image.shape[:2]
            cam = self.camera or CameraModel(w, h, 0.8 * w, 0.8 * w, (w - 1) / 2, (h - 1) / 2)
            if (cam.width, cam.height) != (w, h):
                cam = cam.scaled(w, h)
            self.writer = BundleWriter(self.bundle_dir, cam, self.meta, self.image_format)
        return self.writer

    def _write(self, frame: CapturedFrame, samples: list) -> None:
        """Disk part of a commit (runs in a worker thread; touches no shared state but the writer).

        Odometry is flushed before the frame is listed, so ``frames.csv`` never names a frame
        that ``odometry.csv`` on disk does not cover (the bundle reads after a crash).
        """
        writer = self._writer_for(frame.image)
        for s in samples:
            try:
                writer.add_odometry(s.t, s.pos_enu_m, s.quat_wxyz, s.vel_enu_m_s)
            except InputError as exc:  # one bad sample (NaN, repeated stamp) must not cost the frame
                log.debug("odometry sample dropped: %s", exc)
        writer.flush()
        writer.add_frame(frame.image, frame.t)

    async def _commit(self, frame: CapturedFrame) -> bool:
        q = self.odometry.at(frame.t)  # buffer reads stay on the event loop
        if not q.ok:
            self.skipped_no_odometry += 1
            log.info("frame %s skipped: odometry gap %.2f s%s", frame.name, q.gap_s, " (jump)" if q.jump else "")
            return False
        if frame_contrast(frame.image) < self.min_contrast:
            self.skipped_blank += 1
            log.info("frame %s skipped: blank (contrast below %.1f)", frame.name, self.min_contrast)
            return False
        if self.writer is not None and (frame.image.shape[:2] != (self.writer.camera.height, self.writer.camera.width)
                                        or frame.t <= self._last_frame_t):
            self.skipped_invalid += 1
            log.info("frame %s skipped: size %s or time %.3f does not fit the bundle", frame.name,
                     frame.image.shape[:2], frame.t)
            return False
        first = self._last_odom_t == -np.inf
        since = frame.t - 1.0 if first else self._last_odom_t  # first frame: a little odometry before it
        samples = self.odometry.since(since)
        try:
            await asyncio.get_running_loop().run_in_executor(None, self._write, frame, samples)
        except OSError as exc:
            raise CaptureStorageError(
                f"survey bundle {self.bundle_dir}: cannot write frame {self.committed} "
                f"({exc.strerror or exc}{f', errno {exc.errno}' if exc.errno else ''}); "
                f"{self.committed} frames kept on disk") from exc
        except InputError as exc:  # the writer refused it: skip, keep capturing
            self.skipped_invalid += 1
            log.info("frame %s skipped: %s", frame.name, exc)
            return False
        if samples:
            self._last_odom_t = samples[-1].t
            self.odometry_samples += len(samples)
        self._last_frame_t = frame.t
        self.committed += 1
        return True

    def _odometry_silent(self, t0: float, now: float) -> bool:
        """True when no odometry sample has arrived for ``odometry_timeout_s`` (or since ``t0``)."""
        latest = self.odometry.latest
        last = latest.t if latest is not None else -np.inf
        return now - max(last, t0) > self.odometry_timeout_s

    def _covered(self, t: float) -> bool:
        span = self.odometry.span
        return span is not None and span[0] <= t <= span[1] and len(self.odometry) >= 2

    async def record(self, duration_s: float, max_frames: int = 0,
                     progress: Callable[[float, str], None] | None = None) -> CaptureResult:
        """Capture for ``duration_s`` seconds or ``max_frames`` committed frames (0 = no limit)."""
        t0 = time.monotonic()
        deadline = t0 + duration_s
        pending: list[CapturedFrame] = []
        committed = 0
        stopped = "duration"
        frames = self.source.frames()

        async def next_frame() -> CapturedFrame | None:
            try:
                return await anext(frames)
            except StopAsyncIteration:
                return None

        getter: asyncio.Task | None = None
        try:
            while True:
                now = time.monotonic()
                if now >= deadline:
                    break
                if not self.link_ok():
                    stopped = "link lost"
                    break
                reason = self.should_stop()
                if reason:
                    stopped = reason
                    break
                if self._odometry_silent(t0, now):
                    stopped = "odometry lost"
                    log.warning("capture stopped: no odometry for %.1f s", self.odometry_timeout_s)
                    break
                if getter is None:
                    getter = asyncio.ensure_future(next_frame())
                done, _ = await asyncio.wait({getter}, timeout=min(0.1, deadline - now))
                if getter in done:
                    frame = getter.result()
                    getter = None
                    if frame is None:
                        stopped = "source ended"
                        break
                    if frame.t < t0:
                        continue
                    pending.append(frame)
                    if len(pending) > self.max_pending:
                        pending.pop(0)
                        self.dropped_pending += 1
                committed += await self._flush_pending(pending)
                if progress is not None:
                    frac = (time.monotonic() - t0) / duration_s
                    if max_frames:
                        frac = max(frac, committed / max_frames)
                    progress(min(frac, 1.0), f"{committed} frames")
                if max_frames and committed >= max_frames:
                    stopped = "max frames"
                    break
            # Give odometry a moment to cover the last frames (unless the link is gone).
            wait_end = time.monotonic() + (self.odometry_wait_s if stopped in ("duration", "max frames",
                                                                              "source ended") else 0.0)
            while pending and time.monotonic() < wait_end and (not max_frames or committed < max_frames):
                committed += await self._flush_pending(pending)
                if pending:
                    await asyncio.sleep(0.05)
        finally:
            if getter is not None:
                getter.cancel()
                with contextlib.suppress(asyncio.CancelledError, StopAsyncIteration):
                    await getter
            with contextlib.suppress(Exception):
                await frames.aclose()
            if self.writer is not None:
                try:
                    self.writer.close()
                except OSError as exc:  # disk full: what was flushed before stays valid on disk
                    log.warning("closing bundle %s: %s", self.bundle_dir, exc)
        self.skipped_no_odometry += len(pending)
        return CaptureResult(self.bundle_dir, committed, self.skipped_no_odometry,
                             getattr(self.source, "skipped", 0), self.odometry_samples, time.monotonic() - t0, stopped,
                             self.skipped_blank, self.skipped_invalid, self.dropped_pending,
                             self._last_frame_t if self.committed else None)

    async def _flush_pending(self, pending: list[CapturedFrame]) -> int:
        n = 0
        while pending:
            f = pending[0]
            span = self.odometry.span
            if span is not None and f.t < span[0]:
                pending.pop(0)  # older than any odometry held: cannot be placed
                self.skipped_no_odometry += 1
                continue
            if not self._covered(f.t):
                break
            pending.pop(0)
            n += int(await self._commit(f))
        return n


def require_frames(result: CaptureResult, min_frames: int) -> None:
    """LinkError/InputError when a capture kept fewer than ``min_frames`` frames."""
    if result.frames >= min_frames:
        return
    msg = (f"capture kept {result.frames} frames (need {min_frames}; {result.skipped_no_odometry} without "
           f"odometry, {result.skipped_source} unreadable, {result.skipped_blank} blank, "
           f"{result.skipped_invalid} invalid), stopped: {result.stopped}")
    if result.stopped == "link lost":
        raise LinkError(msg)
    raise InputError(msg)


__all__ += ["require_frames"]
