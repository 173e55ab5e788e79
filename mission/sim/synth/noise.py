"""Procedural noise fields for the synthetic terrain (deterministic per numpy ``Generator``).

Every field is float32 on a ``(rows, cols)`` grid.  Noise is value noise: a coarse random lattice
upsampled bicubically (OpenCV, deterministic), summed over octaves.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["value_noise", "fbm", "speckle", "smoothstep", "blob_mask"]


def value_noise(rng: np.random.Generator, shape: tuple[int, int], period_px: float) -> np.ndarray:
    """Smooth noise (rows, cols) of zero mean, roughly unit std, with features ``period_px`` cells wide."""
    rows, cols = shape
    period_px = max(float(period_px), 1.0)
    gr, gc = int(np.ceil(rows / period_px)) + 3, int(np.ceil(cols / period_px)) + 3
    lattice = rng.standard_normal((gr, gc)).astype(np.float32)
    if period_px <= 1.0:
        return lattice[:rows, :cols].copy()
    up = cv2.resize(lattice, (int(round(gc * period_px)), int(round(gr * period_px))), interpolation=cv2.INTER_CUBIC)
    r0, c0 = int(period_px), int(period_px)
    return np.ascontiguousarray(up[r0 : r0 + rows, c0 : c0 + cols])


def fbm(
    rng: np.random.Generator, shape: tuple[int, int], period_px: float, octaves: int = 4, gain: float = 0.5
) -> np.ndarray:
    """Fractal (multi-octave) noise: ``octaves`` layers halving the period, amplitudes times ``gain``."""
    out = np.zeros(shape, np.float32)
    amp, total = 1.0, 0.0
    for k in range(octaves):
        out += amp * value_noise(rng, shape, period_px / 2**k)
        total += amp * amp
        amp *= gain
    return out / np.float32(np.sqrt(total))


def speckle(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Per-cell white noise in [-1, 1] (the finest texture detail, good for feature matching)."""
    return rng.uniform(-1.0, 1.0, shape).astype(np.float32)


def smoothstep(edge0: float, edge1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - edge0) / (edge1 - edge0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def blob_mask(
    rng: np.random.Generator, dx: np.ndarray, dy: np.ndarray, rx: float, ry: float, angle: float, wobble: float = 0.3
) -> np.ndarray:
    """Irregular elliptical region: True inside. ``dx, dy`` are offsets (m) from the blob centre."""
    c, s = np.cos(angle), np.sin(angle)
    u = (c * dx + s * dy) / rx
    v = (-s * dx + c * dy) / ry
    r = np.sqrt(u * u + v * v)
    theta = np.arctan2(v, u)
    k = rng.integers(2, 5)
    phases = rng.uniform(0, 2 * np.pi, 3)
    amps = rng.uniform(0.3, 1.0, 3) * wobble / 2
    edge = 1.0 + sum(a * np.sin((k + i) * theta + p) for i, (a, p) in enumerate(zip(amps, phases, strict=True)))
    return r < edge
