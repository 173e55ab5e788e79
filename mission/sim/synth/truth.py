"""Ground-truth traversability of a synthetic scene and byte-deterministic ``terrain.npz``.

A cell is traversable when its class is paved/soil/grass, the local plane fitted over
``window_m`` is at most ``slope_max_deg`` steep, the height residual about that plane has a std
of at most ``roughness_max_m``, and it lies at least ``clearance_min_m`` from any obstacle class
or height step larger than ``step_m`` (paper's criteria: flat, smooth, obstacle-free support).
"""

from __future__ import annotations

import io
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy import ndimage

from mission.sim.synth.scene import SynthScene
from perception import atomic
from perception.errors import InputError

__all__ = [
    "TraversabilityCriteria",
    "TruthLayers",
    "traversability_truth",
    "downsample_truth",
    "write_npz_deterministic",
]


@dataclass(frozen=True)
class TraversabilityCriteria:
    """Thresholds of the ground-truth traversable mask (metres, degrees, class ids)."""

    classes: tuple[int, ...] = (1, 2, 3)
    slope_max_deg: float = 15.0
    roughness_max_m: float = 0.05
    window_m: float = 1.0
    clearance_min_m: float = 0.5
    step_m: float = 0.25
    obstacle_classes: tuple[int, ...] = (5, 6, 7, 8, 9, 10)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["classes"] = list(self.classes)
        d["obstacle_classes"] = list(self.obstacle_classes)
        return d


@dataclass(frozen=True)
class TruthLayers:
    """Ground-truth layers (rows, cols) on a grid at ``x0, y0, res``: height (m, float32), class
    (uint8), traversable (bool), slope (deg), roughness (m), clearance (m), ortho RGB (rows, cols, 3)."""

    x0: float
    y0: float
    res: float
    height: np.ndarray
    class_id: np.ndarray
    traversable: np.ndarray
    slope_deg: np.ndarray
    roughness_m: np.ndarray
    clearance_m: np.ndarray
    ortho: np.ndarray


def _plane_fit(h: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares plane over each k x k window: gradients gx, gy (per cell) and residual std."""
    r = k // 2
    off = np.arange(-r, r + 1, dtype=np.float64)
    ox, oy = np.meshgrid(off, off)
    sxx = float((ox * ox).sum())
    h64 = h.astype(np.float64)
    kw = dict(mode="nearest")
    mean = ndimage.uniform_filter(h64, k, **kw)
    gx = ndimage.correlate(h64, ox / sxx, **kw)
    gy = ndimage.correlate(h64, oy / sxx, **kw)
    m2 = ndimage.uniform_filter(h64 * h64, k, **kw)
    # residual variance = var(h) - variance explained by the plane
    var = m2 - mean * mean - (gx * gx + gy * gy) * sxx / (k * k)
    return gx, gy, np.sqrt(np.clip(var, 0, None))


def traversability_truth(scene: SynthScene, criteria: TraversabilityCriteria | None = None) -> TruthLayers:
    """The criteria applied on the scene's own grid (full resolution)."""
    cr = criteria or TraversabilityCriteria()
    res = scene.res
    k = max(3, int(round(cr.window_m / res)) | 1)
    gx, gy, rough = _plane_fit(scene.height, k)
    slope = np.degrees(np.arctan(np.hypot(gx, gy) / res))
    h = scene.height
    step = np.zeros(h.shape, bool)
    dx = np.abs(np.diff(h, axis=1)) > cr.step_m
    dy = np.abs(np.diff(h, axis=0)) > cr.step_m
    step[:, 1:] |= dx
    step[:, :-1] |= dx
    step[1:, :] |= dy
    step[:-1, :] |= dy
    occupied = np.isin(scene.class_id, cr.obstacle_classes) | step
    clearance = ndimage.distance_transform_edt(~occupied) * res if occupied.any() else np.full(h.shape, np.inf)
    trav = (
        np.isin(scene.class_id, cr.classes)
        & (slope <= cr.slope_max_deg)
        & (rough <= cr.roughness_max_m)
        & (clearance >= cr.clearance_min_m)
    )
    return TruthLayers(
        scene.x0,
        scene.y0,
        res,
        h.astype(np.float32),
        scene.class_id,
        trav,
        slope.astype(np.float32),
        rough.astype(np.float32),
        clearance.astype(np.float32),
        scene.radiance,
    )


def downsample_truth(t: TruthLayers, res: float, classes: tuple[int, ...] = (1, 2, 3)) -> TruthLayers:
    """Resample to a coarser grid with the same origin: area-average height, slope, roughness and
    ortho; class by the cell-centre sample; traversable where most of the cell is and the cell's
    class is one of ``classes``; min clearance."""
    if res < t.res - 1e-9:
        raise InputError(f"ground-truth resolution {res} m is finer than the scene's {t.res} m")
    rows, cols = t.height.shape
    f = res / t.res
    out_r, out_c = int(np.floor(rows / f)), int(np.floor(cols / f))
    size = (out_c, out_r)

    def area(a: np.ndarray) -> np.ndarray:
        a = a[: int(round(out_r * f)) or rows, : int(round(out_c * f)) or cols]
        return cv2.resize(a, size, interpolation=cv2.INTER_AREA)

    ci = np.minimum(((np.arange(out_r) + 0.5) * f).astype(int), rows - 1)
    cj = np.minimum(((np.arange(out_c) + 0.5) * f).astype(int), cols - 1)
    clear = np.minimum(t.clearance_m, np.float32(1e6))
    clear_min = -cv2.dilate(-clear, np.ones((int(np.ceil(f)), int(np.ceil(f))), np.uint8))
    cls = t.class_id[np.ix_(ci, cj)]
    trav = (area(t.traversable.astype(np.float32)) > 0.5) & np.isin(cls, classes)
    return TruthLayers(
        t.x0,
        t.y0,
        float(res),
        area(t.height),
        cls,
        trav,
        area(t.slope_deg),
        area(t.roughness_m),
        clear_min[np.ix_(ci, cj)],
        area(t.ortho),
    )


def write_npz_deterministic(path: str | Path, /, **arrays: np.ndarray | np.generic | float) -> Path:
    """Atomically write an ``.npz`` (deflated) whose bytes depend only on the arrays.

    ``numpy.savez`` stamps each member with the wall-clock time, so two identical saves differ;
    here every member carries a fixed 1980-01-01 timestamp.  Readable by ``numpy.load``.
    """
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(arrays):
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asarray(arrays[name]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, member.getvalue(), compresslevel=6)
    data = buf.getvalue()
    return atomic.write_bytes(path, data)
