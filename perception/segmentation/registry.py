"""Segmentation backends by name; a backend's module is imported only when it is asked for.

``segment(frames, config)`` is what the pipeline calls.  Optional heavy dependencies
(segment-anything, SAM 2, torchvision) are imported by their backend module alone.
"""

from __future__ import annotations

import importlib
import logging
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from perception.config import SegmentationConfig
from perception.errors import ConfigError, InputError, SegmentationFailed
from perception.segmentation.result import SegmentationResult
from perception.types import Frame, Reconstruction

__all__ = ["BACKENDS", "segment", "get_backend"]

log = logging.getLogger("dropzone.segmentation")

#: name -> "module:class"; the class takes the config and has ``segment(frames, progress, recon, cache_dir)``.
BACKENDS: dict[str, str] = {
    "classical": "perception.segmentation.classical:ClassicalBackend",
    "sam": "perception.segmentation.sam_backend:SamBackend",
    "sam2": "perception.segmentation.sam_backend:Sam2Backend",
}


def get_backend(config: SegmentationConfig):  # noqa: ANN201 - a backend object, by duck type
    """The backend object named by ``config.backend``."""
    spec = BACKENDS.get(config.backend)
    if spec is None:
        raise ConfigError(f"segmentation.backend {config.backend!r} unknown; choose from {', '.join(BACKENDS)}")
    module, cls = spec.split(":")
    return getattr(importlib.import_module(module), cls)(config)


def segment(
    frames: Sequence[Frame],
    config: SegmentationConfig | None = None,
    progress: Callable[[float], None] | None = None,
    recon: Reconstruction | None = None,
    cache_dir: Path | None = None,
) -> SegmentationResult:
    """Temporally consistent instances and terrain classes of ``frames`` (in capture order);
    ``cache_dir`` keeps per-frame work a backend can reuse (the flow maps, also the live worker's)."""
    config = config or SegmentationConfig()
    if len(frames) == 0:
        raise InputError("segmentation: no frames to segment")
    backend = get_backend(config)
    t0 = time.perf_counter()
    result = backend.segment(frames, progress=progress, recon=recon, cache_dir=cache_dir)
    if result.n_instances == 0:
        raise SegmentationFailed(f"segmentation ({config.backend}): no instance in {len(frames)} frames")
    log.info("segmentation %s: %d frames, %d keyframes, %d instances, %.2f s", config.backend, len(frames),
             len(result.keyframes), result.n_instances, time.perf_counter() - t0)
    return result
