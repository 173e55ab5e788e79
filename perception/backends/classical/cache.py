"""On-disk cache of the classical backend's per-frame and per-pair work.

The live worker (``mission/live.py``) extracts features and verifies pairs while the survey is
being captured and stores them here; the batch run (:func:`reconstruct_classical`) looks each one
up before computing it, and stores what it computes, so both run one code path and a survey
re-run into the same output folder reuses the work too.

Entries are keyed by the frame's bundle index *and* a digest of its pixels (a re-captured or
edited frame never hits a stale entry), under a folder named by a digest of every setting the
result depends on (working size and intrinsics, feature count, ratio, verification thresholds,
the OpenCV version and :data:`CACHE_VERSION`).  Files are written atomically; an unreadable or
inconsistent entry is a miss, never an error.  Raw SIFT descriptors are stored as uint8 (OpenCV's
are whole numbers), so a hit gives the same arrays a computation gives, bit for bit.

Disk: per frame its keypoints, raw descriptors and working grey image (~0.5 MB at 2000 features
and 640x480), per verified pair its inlier matches (~20 kB), per registration checkpoint
(:mod:`~.checkpoints`) its poses (~100 B per frame) and the depth maps it swept (~0.5 MB per frame
at 320x240 dense maps).
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np

from perception import atomic
from perception.backends.classical.features import Features, root_sift
from perception.backends.classical.frame_depth import FrameDepth
from perception.backends.classical.pair_geometry import PairGeometry
from perception.backends.classical.registration import RegistrationStart

__all__ = ["CACHE_VERSION", "CacheStats", "ReconstructionCache", "frame_digest"]

log = logging.getLogger("perception.backends.classical")

T = TypeVar("T")

CACHE_VERSION = 1


def frame_digest(image: np.ndarray) -> str:
    """16 hex digits of SHA-1 over an image's shape, dtype and pixels."""
    h = hashlib.sha1(f"{image.shape}{image.dtype}".encode())
    h.update(np.ascontiguousarray(image).data)
    return h.hexdigest()[:16]


@dataclass
class CacheStats:
    """Hits and misses of one run, for the report."""

    feature_hits: int = 0
    feature_misses: int = 0
    pair_hits: int = 0
    pair_misses: int = 0
    checkpoint_hits: int = 0
    checkpoint_misses: int = 0
    depth_hits: int = 0
    depth_misses: int = 0
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def count(self, name: str) -> None:
        with self._lock:
            setattr(self, name, getattr(self, name) + 1)

    def to_report(self) -> dict[str, int]:
        return {"feature_hits": self.feature_hits, "feature_misses": self.feature_misses,
                "pair_hits": self.pair_hits, "pair_misses": self.pair_misses,
                "checkpoint_hits": self.checkpoint_hits, "checkpoint_misses": self.checkpoint_misses,
                "depth_hits": self.depth_hits, "depth_misses": self.depth_misses}


class ReconstructionCache:
    """Features, pair geometry, registration checkpoints and their depth maps of one survey under
    ``root/<settings digest>/``."""

    def __init__(self, root: Path, settings: dict[str, object]) -> None:
        key = hashlib.sha1(json.dumps({"version": CACHE_VERSION, "opencv": cv2.__version__, **settings},
                                      sort_keys=True, default=str).encode()).hexdigest()[:12]
        self.dir = Path(root) / key
        self.stats = CacheStats()

    def _get(self, path: Path, kind: str, parse: Callable[[Any], T], consistent: Callable[[T], bool],
             ) -> tuple[bool, T | None]:
        """``(found, entry)`` of one entry file: one written with ``ok=False`` (computed, nothing to
        keep) is ``(True, None)``; a missing, unreadable or inconsistent one is a miss, never an error."""
        if not path.exists():
            self.stats.count(f"{kind}_misses")
            return False, None
        try:
            with np.load(path, allow_pickle=False) as z:
                if "ok" in z.files and not bool(z["ok"]):
                    self.stats.count(f"{kind}_hits")
                    return True, None
                value = parse(z)
        except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
            log.warning("%s cache %s unreadable (%s): recomputing", kind, path, exc)
            self.stats.count(f"{kind}_misses")
            return False, None
        if not consistent(value):
            log.warning("%s cache %s inconsistent: recomputing", kind, path)
            self.stats.count(f"{kind}_misses")
            return False, None
        self.stats.count(f"{kind}_hits")
        return True, value

    # ------------------------------------------------------------ features

    def _feature_path(self, index: int, digest: str) -> Path:
        return self.dir / "features" / f"{index:06d}-{digest}.npz"

    def get_features(self, index: int, digest: str, gray_shape: tuple[int, int]) -> Features | None:
        """The cached features of frame ``index`` with pixels ``digest``, or None."""
        _, ft = self._get(self._feature_path(index, digest), "feature",
                          lambda z: Features(z["xy"], root_sift(z["sift"]), z["gray"], z["sift"]),
                          lambda f: f.xy.ndim == 2 and f.xy.shape[1] == 2 and f.sift.shape == (len(f.xy), 128)
                          and f.gray.shape == gray_shape)
        return ft

    def put_features(self, index: int, digest: str, ft: Features) -> None:
        raw = ft.sift
        exact = raw.size == 0 or (raw.min() >= 0 and raw.max() <= 255 and np.array_equal(raw, np.round(raw)))
        atomic.write_npz(self._feature_path(index, digest), False, xy=ft.xy,
                         sift=raw.astype(np.uint8) if exact else raw.astype(np.float32), gray=ft.gray)

    # ------------------------------------------------------------ pairs

    def _pair_path(self, a: tuple[int, str], b: tuple[int, str]) -> Path:
        return self.dir / "pairs" / f"{a[0]:06d}-{b[0]:06d}-{a[1]}-{b[1]}.npz"

    def get_pair(self, a: tuple[int, str], b: tuple[int, str], pos: tuple[int, int],
                 n_features: tuple[int, int]) -> tuple[bool, PairGeometry | None]:
        """``(found, geometry)`` of frames ``a`` and ``b`` (bundle index, digest); ``geometry`` None
        when the pair was computed and did not verify.  ``pos`` are the positions the caller numbers
        the frames by (PairGeometry.i/j), ``n_features`` their feature counts (a bound check)."""

        def consistent(g: PairGeometry) -> bool:
            m = g.matches
            return m.ndim == 2 and m.shape[1] == 2 and (not len(m) or (m.min() >= 0 and m[:, 0].max() < n_features[0]
                                                                       and m[:, 1].max() < n_features[1]))

        return self._get(self._pair_path(a, b), "pair", lambda z: PairGeometry(
            pos[0], pos[1], z["matches"].astype(np.int64), str(z["model"]), z["R"], z["t"], float(z["gric_E"]),
            float(z["gric_H"]), float(z["angle"])), consistent)

    def put_pair(self, a: tuple[int, str], b: tuple[int, str], g: PairGeometry | None) -> None:
        path = self._pair_path(a, b)
        if g is None:
            atomic.write_npz(path, False, ok=np.bool_(False))
            return
        atomic.write_npz(path, False, ok=np.bool_(True), matches=g.matches.astype(np.int32), model=np.str_(g.model),
                         R=g.R, t=g.t, gric_E=g.gric_E, gric_H=g.gric_H, angle=g.median_angle_deg)

    # ------------------------------------------------------------ registration checkpoints

    def _checkpoint_path(self, m: int, key: str) -> Path:
        return self.dir / "checkpoints" / f"{m:06d}-{key}.npz"

    def get_checkpoint(self, m: int, key: str) -> tuple[bool, RegistrationStart | None]:
        """``(found, checkpoint)`` of the first ``m`` frames (``key``: :func:`~.checkpoints.checkpoint_key`);
        ``checkpoint`` None when it was computed and fewer than 3 frames registered."""
        return self._get(self._checkpoint_path(m, key), "checkpoint", lambda z: RegistrationStart(
            m, z["R"], z["t"], z["registered"].astype(bool), float(z["focal_factor"])),
            lambda cp: cp.R.shape == (m, 3, 3) and cp.t.shape == (m, 3) and cp.registered.shape == (m,))

    def put_checkpoint(self, m: int, key: str, cp: RegistrationStart | None) -> None:
        path = self._checkpoint_path(m, key)
        if cp is None:
            atomic.write_npz(path, False, ok=np.bool_(False))
            return
        atomic.write_npz(path, False, ok=np.bool_(True), R=cp.R, t=cp.t, registered=cp.registered,
                         focal_factor=np.float64(cp.focal_factor))

    # ------------------------------------------------------------ depth swept at a checkpoint

    def _depth_path(self, m: int, key: str, r: int) -> Path:
        return self.dir / "depth" / f"{m:06d}-{key}-{r:06d}.npz"

    def get_depth(self, m: int, key: str, r: int, shape: tuple[int, int]) -> tuple[bool, FrameDepth | None]:
        """``(found, depth)`` of frame position ``r`` swept at the checkpoint of ``m`` frames (``key``
        as for :meth:`get_checkpoint`); ``depth`` None when the sweep had too little to work with."""
        return self._get(self._depth_path(m, key, r), "depth", lambda z: FrameDepth(
            z["depth"], z["score"], z["margin"], z["textured"], tuple(int(c) for c in z["neighbours"])),
            lambda fd: all(a.shape == shape for a in (fd.depth, fd.score, fd.margin, fd.textured))
            and all(0 <= c < m for c in fd.neighbours))

    def put_depth(self, m: int, key: str, r: int, fd: FrameDepth | None) -> None:
        path = self._depth_path(m, key, r)
        if fd is None:
            atomic.write_npz(path, False, ok=np.bool_(False))
            return
        atomic.write_npz(path, False, ok=np.bool_(True), depth=fd.depth, score=fd.score, margin=fd.margin,
                         textured=fd.textured, neighbours=np.asarray(fd.neighbours, np.int64))
