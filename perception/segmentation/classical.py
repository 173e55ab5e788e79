"""The ``classical`` segmentation backend: CPU only, no downloaded weights.

Frames are processed at ``working_scale`` of their size, but at most ``max_working_px`` pixels
(:meth:`ClassicalParams.scale_for`): graph-based colour regions
(:mod:`~perception.segmentation.proposals`) are the proposals, DIS optical flow with
forward–backward consistency (:mod:`~perception.segmentation.flow`) carries the instances from
frame to frame, and :mod:`~perception.segmentation.discovery` decides keyframes and new
instances.  Each instance's class probabilities are the pixel-weighted mean of the terrain
classifier's output over the keyframes where it is visible.  When a metric reconstruction is
given, the classifier also sees each region's height above the local ground
(:mod:`~perception.segmentation.height_cues`).  Maps are returned at the working resolution.

Memory and time per frame are bounded by ``max_working_px``, whatever the frames' size: the
working images, the label layers (N, 2, h, w) int32 and one keyframe's proposal masks
(M, h, w) bool are all at the working resolution; height cues are cached for keyframes only.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from perception.config import SegmentationConfig
from perception.errors import InputError
from perception.segmentation.discovery import Discovery, DiscoveryParams, Proposer, discover
from perception.segmentation.flow import ChainedFlowPropagator
from perception.segmentation.flow_cache import FlowMapCache
from perception.segmentation.height_cues import HeightCueParams, HeightCues, recon_height_cues
from perception.segmentation.masks import Proposals
from perception.segmentation.proposals import RegionProposer
from perception.segmentation.result import N_CLASSES, SegmentationResult
from perception.segmentation.terrain_classifier import TerrainClassifier, load_classifier
from perception.threads import single_kernel_threads
from perception.types import Frame, Reconstruction

__all__ = ["ClassicalParams", "ClassicalBackend", "working_image", "working_images", "instance_class_probs"]

log = logging.getLogger("dropzone.segmentation")


@dataclass(frozen=True)
class ClassicalParams:
    """Tuning of the classical backend (not paper parameters, so not in the config file)."""

    working_scale: float = 0.5
    proposer: Proposer = field(default_factory=RegionProposer)
    flow_preset: str = "medium"
    fb_max_err_px: float = 1.0
    height: HeightCueParams = field(default_factory=HeightCueParams)
    #: class maps give unexplained pixels this close (processed pixels) to an instance its class
    fill_radius_px: float = 16.0
    #: upper bound on the working image's pixels (320 x 240): bounds time and memory per frame
    max_working_px: int = 320 * 240

    def __post_init__(self) -> None:
        if not 0.05 <= self.working_scale <= 1.0:
            raise InputError(f"classical segmentation: working_scale must be in [0.05, 1], got {self.working_scale}")
        if self.max_working_px < 64:
            raise InputError(f"classical segmentation: max_working_px must be >= 64, got {self.max_working_px}")
        if self.fill_radius_px < 0:
            raise InputError(f"classical segmentation: fill_radius_px must be >= 0, got {self.fill_radius_px}")

    def scale_for(self, height: int, width: int) -> float:
        """Working scale of (height, width) frames: ``working_scale``, lowered to fit ``max_working_px``."""
        return min(self.working_scale, (self.max_working_px / float(height * width)) ** 0.5)


def working_image(image: np.ndarray, scale: float) -> np.ndarray:
    """``image`` (H, W, 3) uint8 resized by ``scale`` (area interpolation)."""
    if scale == 1.0:
        return np.ascontiguousarray(image)
    H, W = image.shape[:2]
    size = (max(8, round(W * scale)), max(8, round(H * scale)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def working_images(frames: Sequence[Frame], params: ClassicalParams) -> tuple[list[np.ndarray], list[int]]:
    """Each frame at the working resolution and its bundle index, in one pass over ``frames``
    (a lazy sequence decodes each frame once; only the working images are kept).  No frames
    or mixed sizes are an :class:`InputError`."""
    if len(frames) == 0:
        raise InputError("segmentation: no frames")
    small: list[np.ndarray] = []
    indices: list[int] = []
    size: tuple[int, int] | None = None
    for f in frames:
        H, W = f.image.shape[:2]
        if size is None:
            size = (H, W)
        elif (H, W) != size:
            raise InputError(f"segmentation: frame {f.index} is {W}x{H}, the first frame {size[1]}x{size[0]}")
        small.append(working_image(f.image, params.scale_for(H, W)))
        indices.append(f.index)
    return small, indices


def instance_class_probs(disc: Discovery, images: Sequence[np.ndarray], classifier: TerrainClassifier,
                         cues: Callable[[int], HeightCues | None] | None = None) -> np.ndarray:
    """(M, C) class probabilities per instance: pixel-weighted mean over the keyframes showing it.

    ``images`` are the processed-resolution frames discovery saw; ``cues(t)`` gives frame
    position t's height cues (or None).
    """
    m = disc.n_instances
    acc = np.zeros((m, N_CLASSES), np.float64)
    weight = np.zeros(m, np.float64)
    for t in disc.keyframes:
        c = cues(int(t)) if cues is not None else None
        for layer in disc.layers[t]:
            if not (layer >= 0).any():
                continue
            ids, probs, counts = classifier.classify_regions(images[t], layer, c)
            acc[ids] += probs * counts[:, None]
            weight[ids] += counts
    out = np.zeros((m, N_CLASSES), np.float32)
    seen = weight > 0
    out[seen] = acc[seen] / weight[seen, None]
    out[~seen, 0] = 1.0  # never classified: unknown
    return out


class ClassicalBackend:
    """``segment`` for the registry; ``classifier`` defaults to the configured/shipped weights."""

    name = "classical"

    def __init__(self, config: SegmentationConfig, params: ClassicalParams | None = None,
                 classifier: TerrainClassifier | None = None) -> None:
        self.config = config
        self.params = params or ClassicalParams()
        self.classifier = classifier or load_classifier(config.terrain_model)

    def discovery_params(self) -> DiscoveryParams:
        c = self.config
        return DiscoveryParams(c.keyframe_delta, c.nms_iou, c.covered_drop)

    def segment(self, frames: Sequence[Frame], progress: Callable[[float], None] | None = None,
                recon: Reconstruction | None = None, cache_dir: Path | None = None) -> SegmentationResult:
        """Segment ``frames`` (all one size); a metric ``recon`` (matched by frame index) adds
        height cues to the classifier, frames it lacks are classified by colour alone.  Flow maps
        are read from and added to ``cache_dir`` when given (:mod:`~perception.segmentation.flow_cache`).
        Every numerical kernel (OpenCV, OpenBLAS, torch) runs on one thread (:mod:`perception.threads`)."""
        with single_kernel_threads():
            return self._segment(frames, progress, recon, cache_dir)

    def _segment(self, frames: Sequence[Frame], progress: Callable[[float], None] | None,
                 recon: Reconstruction | None, cache_dir: Path | None) -> SegmentationResult:
        p = self.params
        small, indices = working_images(frames, p)
        hw = small[0].shape[:2]
        min_conf = self.config.min_depth_conf
        cache: dict[int, HeightCues | None] = {}

        def cues(t: int) -> HeightCues | None:
            if t not in cache:
                cache[t] = recon_height_cues(recon, indices[t], hw, p.height, min_conf)
            return cache[t]

        propose_at = None
        if isinstance(p.proposer, RegionProposer) and recon is not None:
            rp = p.proposer

            def propose_at(t: int, image: np.ndarray) -> Proposals:
                c = cues(t)
                return rp(image, None if c is None else c.above)

        flows = None if cache_dir is None else FlowMapCache(cache_dir, p.flow_preset, p.fb_max_err_px)
        prop = ChainedFlowPropagator(p.flow_preset, p.fb_max_err_px, flows)
        disc = discover(small, p.proposer, prop, self.discovery_params(), progress, len(small), propose_at)
        if flows is not None:
            log.info("segmentation flow maps: %d from the cache, %d computed", flows.hits, flows.misses)
        probs = instance_class_probs(disc, small, self.classifier, cues)
        return SegmentationResult(
            np.ascontiguousarray(disc.layers[:, 0]), np.ascontiguousarray(disc.layers[:, 1]), probs, disc.keyframes,
            disc.uncovered_ratio, np.array(indices, np.int64), self.name, p.fill_radius_px,
        )
