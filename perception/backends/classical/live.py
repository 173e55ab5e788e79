"""The classical backend's per-frame work, done as frames arrive (the daemon's live worker).

:class:`LiveMatcher` takes the survey's frames one at a time, in capture order: it extracts each
frame's features and verifies it against the earlier frames it will be paired with — the gaps of
:func:`~.features.pair_gaps` (window and strides), which depend on the gap only, so they are known
before the survey's length is — and stores both in the :class:`~.cache.ReconstructionCache` that
:func:`~.backend.reconstruct_classical` reads.  It computes exactly what the batch run would
(:func:`~.backend.frame_features`, :func:`~.backend.pair_geometry`), so the result is the same
with or without it.  A survey of at most ``all_pairs_up_to`` frames matches every pair: the pairs
beyond the gaps are left to the batch run.  When the frame count reaches a checkpoint size (4, 7,
12, 21, ...) it registers the frames so far (:func:`~.backend.prefix_checkpoint`), so that after the
last frame registration only adds the frames since the last checkpoint; each checkpoint also
sweeps the depth of the frames it can (:func:`~.checkpoints.depth_due`).

Memory: the features of the last ``max(gaps)`` frames (16 at the defaults, ~1.3 MB each at 2000
features and 640x480), and every frame's keypoint pixels, verified matches and dense-size grey
image (~16 kB, ~8 x 20 kB and ~77 kB per frame at 640x480) for the checkpoints.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from perception.backends.classical.backend import (
    ClassicalParams,
    FrameFeatures,
    frame_features,
    open_cache,
    pair_geometry,
    prefix_checkpoint,
    prefix_depths,
    working_camera,
)
from perception.backends.classical.cache import ReconstructionCache
from perception.backends.classical.checkpoints import PrefixInputs
from perception.backends.classical.features import pair_gaps
from perception.backends.classical.frame_depth import dense_camera, dense_gray
from perception.backends.classical.pair_geometry import PairGeometry
from perception.backends.classical.registration import RegistrationStart, ba_counts
from perception.config import ReconstructionConfig
from perception.threads import single_kernel_threads
from perception.types import CameraModel, Frame

__all__ = ["LiveMatcher", "LiveStep"]


@dataclass(frozen=True)
class LiveStep:
    """What one :meth:`LiveMatcher.add` did: the frame's position, its feature count, pairs verified
    of tried, and the frames registered by the checkpoint it made (None: no checkpoint at this frame)."""

    position: int
    features: int
    pairs_tried: int
    pairs_verified: int
    checkpoint_registered: int | None = None


class LiveMatcher:
    """Features and pair verification of frames in capture order, into a cache folder."""

    def __init__(self, camera: CameraModel, cache_dir, config: ReconstructionConfig | None = None,  # noqa: ANN001
                 params: ClassicalParams | None = None) -> None:
        self.camera = camera
        self.config = config or ReconstructionConfig.model_validate({})
        self.params = params or ClassicalParams()
        self.cache: ReconstructionCache = open_cache(cache_dir, camera, self.config, self.params)
        self.K = working_camera(camera, self.config).K
        self.gaps = sorted(pair_gaps(self.params.window, self.params.strides))
        self._recent: OrderedDict[int, FrameFeatures] = OrderedDict()  # position -> features
        cam_w = working_camera(camera, self.config)
        self._size = (cam_w.width, cam_w.height)
        self._dense_size = dense_camera(self.K, self._size, self.params.dense_scale)[1]
        self._grays: list[np.ndarray] = []  # every frame's dense-size grey image, for the checkpoints' sweeps
        self._xy: list[np.ndarray] = []
        self._digests: list[str] = []
        self._pairs: list[PairGeometry] = []
        self._checkpoint: RegistrationStart | None = None
        self.frames = 0

    def add(self, frame: Frame) -> LiveStep:
        """Process the next frame of the survey (position = frames added so far)."""
        j = self.frames
        ff = frame_features(frame, self.camera, self.config, self.params, self.cache)
        self.frames += 1
        usable = len(ff[2]) >= self.params.min_features
        tried = verified = 0
        if usable:
            for g in self.gaps:
                prev = self._recent.get(j - g)
                if prev is None or len(prev[2]) < self.params.min_features:
                    continue
                tried += 1
                pg = pair_geometry(j - g, j, prev, ff, self.K, self.params, self.cache)
                if pg is not None:
                    verified += 1
                    self._pairs.append(pg)
        self._recent[j] = ff
        self._xy.append(ff[2].xy)
        self._grays.append(dense_gray(ff[2].gray, self._dense_size))
        self._digests.append(ff[1])
        while self._recent and next(iter(self._recent)) < j - self.gaps[-1]:
            self._recent.popitem(last=False)
        return LiveStep(j, len(ff[2]), tried, verified, self._register_if_due())

    def _register_if_due(self) -> int | None:
        """Make the checkpoint of the frames so far when their count is a checkpoint size."""
        m = self.frames
        if m not in ba_counts(m):
            return None
        inputs = PrefixInputs(self._xy, self._digests, self._pairs)
        with single_kernel_threads():  # as in the batch run, so that both compute the same numbers
            self._checkpoint = cp = prefix_checkpoint(m, inputs, self.K, self.params, self._checkpoint, self.cache)
            if cp is not None:  # one thread: the capture and the link keep the other core
                prefix_depths(cp, inputs, self._grays, self.K, self._size, self.params, self.cache, threads=1)
        return 0 if cp is None else int(cp.registered.sum())
