"""Camera randomisation for training frames: white balance, exposure, gamma, blur, noise, JPEG."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["randomise_frame"]


def randomise_frame(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A copy of ``rgb`` (h, w, 3) uint8 as another camera on another day might have taken it."""
    img = rgb.astype(np.float32) / 255.0
    img *= rng.uniform(0.85, 1.15, 3).astype(np.float32) * np.float32(rng.uniform(0.75, 1.25))
    img = np.clip(img, 0, 1) ** np.float32(rng.uniform(0.8, 1.25))
    if rng.random() < 0.6:
        img = cv2.GaussianBlur(img, (0, 0), float(rng.uniform(0.3, 1.3)))
    img = img * 255.0 + rng.normal(0, rng.uniform(0.5, 5.0), img.shape).astype(np.float32)
    out = np.clip(img, 0, 255).astype(np.uint8)
    bgr = cv2.cvtColor(out, cv2.COLOR_RGB2BGR)
    ok, enc = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(35, 96))])
    return cv2.cvtColor(cv2.imdecode(enc, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) if ok else out
