"""``sam`` / ``sam2`` backends: Segment Anything proposals, flow or SAM 2 video propagation.

* ``sam``: proposals at keyframes from the automatic mask generator of ``segment-anything``;
  propagation between frames by the classical backend's optical flow (forward–backward checked).
* ``sam2``: proposals from SAM 2's automatic mask generator and propagation by the SAM 2 *video
  predictor* (:mod:`~perception.segmentation.sam2_propagation`), one model serving both.

Keyframe discovery, Mask-NMS, stable ids and terrain classes are the shared ones
(:mod:`~perception.segmentation.discovery`), so only keyframes pay for proposals.  Models come
from ``SegmentationConfig.checkpoint`` — never downloaded — or, for tests, are small random ones
(model type ``"tiny"`` with ``allow_random=True``).  The packages need torchvision and are an
optional extra (see ``perception/segmentation/SAM.md``); nothing here imports them until a
backend is built.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from perception.config import SegmentationConfig
from perception.errors import InputError
from perception.segmentation.classical import (
    ClassicalBackend,
    ClassicalParams,
    instance_class_probs,
    working_images,
)
from perception.segmentation.discovery import discover
from perception.segmentation.masks import Proposals
from perception.segmentation.result import SegmentationResult
from perception.segmentation.sam2_propagation import Sam2VideoPropagator
from perception.segmentation.sam_models import (
    TINY,
    build_sam2_video_model,
    build_sam_model,
    infer_model_type,
    sam_available,
)
from perception.segmentation.terrain_classifier import TerrainClassifier
from perception.types import Frame, Reconstruction

__all__ = ["SamProposer", "SamBackend", "Sam2Backend", "sam_available", "build_sam_generator", "TINY"]

#: SAM 2 model config used when the checkpoint's file name does not name one.
_SAM2_DEFAULT_MODEL = "configs/sam2.1/sam2.1_hiera_t.yaml"


def _sam2_generator(model: Any, **generator_kw: Any) -> Any:
    from sam2.automatic_mask_generator import SAM2AutomaticMaskGenerator

    gen = SAM2AutomaticMaskGenerator(model, **generator_kw)
    # The image predictor hard-codes the backbone feature sizes of a 1024² model; derive them.
    s = int(model.image_size)
    gen.predictor._bb_feat_sizes = [(s // 4, s // 4), (s // 8, s // 8), (s // 16, s // 16)]
    return gen


def build_sam_generator(kind: str, checkpoint: Path | None, model_type: str | None = None,
                        allow_random: bool = False, device: str | None = None, **generator_kw: Any) -> Any:
    """An automatic mask generator of ``kind`` (sam | sam2) from a local ``checkpoint``.

    ``model_type``: segment-anything registry key (vit_b | vit_l | vit_h), a SAM 2 config name
    (e.g. ``configs/sam2.1/sam2.1_hiera_t.yaml``), or ``"tiny"`` (random, tests); by default it
    is read from the checkpoint's file name.  ``generator_kw`` go to the package's generator.
    """
    if kind == "sam":
        mt = model_type or infer_model_type("sam", checkpoint, "vit_b")
        model = build_sam_model(checkpoint, mt, allow_random, device)  # checks the package first
        from segment_anything import SamAutomaticMaskGenerator

        return SamAutomaticMaskGenerator(model, **generator_kw)
    if kind == "sam2":
        mt = model_type or infer_model_type("sam2", checkpoint, _SAM2_DEFAULT_MODEL)
        return _sam2_generator(build_sam2_video_model(checkpoint, mt, allow_random, device), **generator_kw)
    raise InputError(f"build_sam_generator: kind must be sam or sam2, got {kind!r}")


class SamProposer:
    """Callable proposer: generator masks → :class:`Proposals` scored by predicted IoU × stability."""

    def __init__(self, generator: Any) -> None:
        self.generator = generator

    def __call__(self, image: np.ndarray) -> Proposals:
        anns = self.generator.generate(image)
        h, w = image.shape[:2]
        if not anns:
            return Proposals(np.zeros((0, h, w), bool), np.zeros(0))
        masks = np.stack([np.asarray(a["segmentation"], bool) for a in anns])
        if masks.shape[1:] != (h, w):
            raise InputError(f"SAM returned masks of {masks.shape[1:]} for an image of {(h, w)}")
        scores = np.array([float(a.get("predicted_iou", 1.0)) * float(a.get("stability_score", 1.0)) for a in anns])
        return Proposals(masks, np.nan_to_num(scores, nan=0.0, posinf=1.0, neginf=0.0))


def _with_proposer(params: ClassicalParams | None, proposer: SamProposer) -> ClassicalParams:
    base = params or ClassicalParams()
    return ClassicalParams(base.working_scale, proposer, base.flow_preset, base.fb_max_err_px,  # type: ignore[arg-type]
                           max_working_px=base.max_working_px)


class SamBackend(ClassicalBackend):
    """Discovery with SAM automatic-mask-generator proposals and optical-flow propagation."""

    name = "sam"

    def __init__(self, config: SegmentationConfig, params: ClassicalParams | None = None,
                 classifier: TerrainClassifier | None = None, generator: Any = None,
                 allow_random: bool = False, model_type: str | None = None) -> None:
        gen = generator or build_sam_generator("sam", config.checkpoint, model_type, allow_random)
        super().__init__(config, _with_proposer(params, SamProposer(gen)), classifier)


class Sam2Backend(ClassicalBackend):
    """Discovery with SAM 2 proposals and SAM 2 video-predictor propagation.

    ``predictor`` is a SAM 2 video predictor; ``generator`` (default: SAM 2's automatic mask
    generator over the same model) makes the keyframe proposals.
    """

    name = "sam2"

    def __init__(self, config: SegmentationConfig, params: ClassicalParams | None = None,
                 classifier: TerrainClassifier | None = None, predictor: Any = None, generator: Any = None,
                 allow_random: bool = False, model_type: str | None = None, **generator_kw: Any) -> None:
        if predictor is None:
            mt = model_type or infer_model_type("sam2", config.checkpoint, _SAM2_DEFAULT_MODEL)
            predictor = build_sam2_video_model(config.checkpoint, mt, allow_random)
        self.predictor = predictor
        gen = generator or _sam2_generator(predictor, **generator_kw)
        super().__init__(config, _with_proposer(params, SamProposer(gen)), classifier)
        self.last_prompts = 0

    def segment(self, frames: Sequence[Frame], progress: Callable[[float], None] | None = None,
                recon: Reconstruction | None = None, cache_dir: Path | None = None) -> SegmentationResult:
        """Segment ``frames`` (all one size); ``recon`` is not needed by this backend, nor
        ``cache_dir`` (its propagation is SAM 2's, not the cached optical flow)."""
        p = self.params
        small, indices = working_images(frames, p)
        with Sam2VideoPropagator(self.predictor, small) as prop:
            disc = discover(small, p.proposer, prop, self.discovery_params(), progress, len(small))
            self.last_prompts = prop.prompts
        probs = instance_class_probs(disc, small, self.classifier)
        return SegmentationResult(
            np.ascontiguousarray(disc.layers[:, 0]), np.ascontiguousarray(disc.layers[:, 1]), probs, disc.keyframes,
            disc.uncovered_ratio, np.array(indices, np.int64), self.name,
        )
