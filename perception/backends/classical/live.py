"""The classical backend's per-frame work, done as frames arrive (the daemon's live worker).

:class:`LiveMatcher` takes the survey's frames one at a time, in capture order: it extracts each
frame's features and verifies it against the earlier frames it will be paired with — the gaps of
:func:`~.features.pair_gaps` (window and strides), which depend on the gap only, so they are known
before the survey's length is — and stores both in the :class:`~.cache.ReconstructionCache` that
:func:`~.backend.reconstruct_classical` reads.  It computes exactly what the batch run would
(:func:`~.backend.frame_features`, :func:`~.backend.pair_geometry`), so the result is the same
with or without it.  A survey of at most ``all_pairs_up_to`` frames matches every pair: the pairs
beyond the gaps are left to the batch run.

Memory: the features of the last ``max(gaps)`` frames (16 at the defaults, ~1.3 MB each at 2000
features and 640x480), whatever the survey's length.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

from perception.backends.classical.backend import (
    ClassicalParams,
    FrameFeatures,
    frame_features,
    open_cache,
    pair_geometry,
    working_camera,
)
from perception.backends.classical.cache import ReconstructionCache
from perception.backends.classical.features import pair_gaps
from perception.config import ReconstructionConfig
from perception.types import CameraModel, Frame

__all__ = ["LiveMatcher", "LiveStep"]


@dataclass(frozen=True)
class LiveStep:
    """What one :meth:`LiveMatcher.add` did: the frame's position, its feature count, pairs verified of tried."""

    position: int
    features: int
    pairs_tried: int
    pairs_verified: int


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
                verified += pair_geometry(j - g, j, prev, ff, self.K, self.params, self.cache) is not None
        self._recent[j] = ff
        while self._recent and next(iter(self._recent)) < j - self.gaps[-1]:
            self._recent.popitem(last=False)
        return LiveStep(j, len(ff[2]), tried, verified)
