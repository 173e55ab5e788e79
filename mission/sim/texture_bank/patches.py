"""Classifier samples straight from the bank's crops: many views of every crop, cheaply.

Rendered scenes give regions with height cues but few of the rare classes (water, vehicles,
openings); cutting random windows of the crops at random ground sample distances (2-10 cm at the
classical backend's working scale), passing them through the camera randomisation and splitting
them into the backend's own region proposals gives each class thousands of colour-only samples.
"""

from __future__ import annotations

import cv2
import numpy as np

from mission.sim.texture_bank.bank import TextureBank
from mission.sim.texture_bank.sensor import randomise_frame
from perception.segmentation.classical import ClassicalParams
from perception.segmentation.terrain_classifier import PatchSpec, Samples, training_samples

__all__ = ["bank_samples"]


def _view(rgb: np.ndarray, src_gsd_m: float, working_scale: float, rng: np.random.Generator) -> np.ndarray | None:
    """A random window of ``rgb`` resampled to a random 2-10 cm frame GSD, at working scale."""
    f = src_gsd_m / float(rng.uniform(0.02, 0.10)) * working_scale
    h, w = rgb.shape[:2]
    big = cv2.resize(rgb, (max(1, round(w * f)), max(1, round(h * f))),
                     interpolation=cv2.INTER_AREA if f < 1 else cv2.INTER_LINEAR)
    if min(big.shape[:2]) < 12:
        return None
    side = int(rng.integers(12, max(13, min(96, *big.shape[:2]) + 1)))
    y = int(rng.integers(big.shape[0] - min(side, big.shape[0]) + 1))
    x = int(rng.integers(big.shape[1] - min(side, big.shape[1]) + 1))
    win = np.ascontiguousarray(np.rot90(big[y:y + side, x:x + side], int(rng.integers(4))))
    return randomise_frame(win, rng)


def bank_samples(bank: TextureBank, per_class: int = 400, seed: int = 0,
                 params: ClassicalParams | None = None, patches: PatchSpec | None = None) -> Samples:
    """Descriptors, class ids and patches of about ``per_class`` regions per bank class (no height cues)."""
    params = params or ClassicalParams()
    rng = np.random.default_rng([seed, 21])
    patch_rng = np.random.default_rng([seed, 23])  # the views do not depend on the patches asked for
    parts: list[Samples] = []
    for cls in bank.classes:
        crops = bank.crops[cls]
        got, tries = 0, 0
        while got < per_class and tries < 20 * per_class:
            tries += 1
            crop = crops[int(rng.integers(len(crops)))]
            view = _view(crop.rgb, crop.gsd_m, params.working_scale, rng)
            if view is None:
                continue
            regions = params.proposer.labels(view)
            parts.append(training_samples(view, regions, np.full(regions.shape, cls, np.uint8), patches=patches,
                                          rng=patch_rng))
            got += len(parts[-1].labels)
    return Samples.concat(parts)
