"""Paint a synthetic scene's classes with real photo textures.

The scene's geometry, class grid and shading stay; each class that the bank holds gets an albedo
tiled from that class's crops (rescaled from the photo's ground sample distance to the scene's
cell, randomly rotated, mirrored, blended between crops and colour-jittered), and each vehicle is
a whole vehicle crop stretched over its footprint.  Classes the bank lacks keep the procedural
texture.  Radiance is the new albedo times the scene's own shading (sun and cast shadows).
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
from scipy import ndimage

from mission.sim.synth.scene import SynthScene
from mission.sim.texture_bank.bank import Crop, TextureBank

__all__ = ["retexture"]

_VEHICLE = 9


def _oriented(crop: Crop, res_m: float, rng: np.random.Generator) -> np.ndarray:
    """The crop (h, w, 3) float32 resampled to ``res_m`` cells (scale jitter x0.7-1.4), rotated and flipped."""
    s = crop.gsd_m / res_m * float(rng.uniform(0.7, 1.4))
    h, w = crop.rgb.shape[:2]
    img = cv2.resize(crop.rgb, (max(4, round(w * s)), max(4, round(h * s))), interpolation=cv2.INTER_AREA)
    img = np.rot90(img, int(rng.integers(4)))
    if rng.random() < 0.5:
        img = img[:, ::-1]
    return img.astype(np.float32)


def _tiled(img: np.ndarray, shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """``img`` repeated with mirror symmetry (so seams match) to cover ``shape``, randomly offset."""
    cell = np.concatenate([img, img[::-1]], 0)
    cell = np.concatenate([cell, cell[:, ::-1]], 1)
    reps = (shape[0] // cell.shape[0] + 2, shape[1] // cell.shape[1] + 2, 1)
    big = np.tile(cell, reps)
    oy, ox = int(rng.integers(cell.shape[0])), int(rng.integers(cell.shape[1]))
    return big[oy:oy + shape[0], ox:ox + shape[1]]


def _blend_mask(shape: tuple[int, int], res_m: float, rng: np.random.Generator) -> np.ndarray:
    """A smooth random field in [0, 1] (rows, cols) with ~5 m features."""
    lo = (max(2, int(shape[0] * res_m / 5)), max(2, int(shape[1] * res_m / 5)))
    field = rng.uniform(0, 1, lo).astype(np.float32)
    return cv2.resize(field, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC).clip(0, 1)


def _class_texture(crops: tuple[Crop, ...], shape: tuple[int, int], res_m: float,
                   rng: np.random.Generator) -> np.ndarray:
    picks = rng.choice(len(crops), size=min(2, len(crops)), replace=False)
    tex = [_tiled(_oriented(crops[int(i)], res_m, rng), shape, rng) for i in picks]
    if len(tex) == 1:
        out = tex[0]
    else:
        m = _blend_mask(shape, res_m, rng)[..., None]
        out = tex[0] * m + tex[1] * (1 - m)
    return out * rng.uniform(0.92, 1.08, 3).astype(np.float32)


def _paste_vehicles(albedo: np.ndarray, cls: np.ndarray, crops: tuple[Crop, ...], rng: np.random.Generator) -> None:
    lab, n = ndimage.label(cls == _VEHICLE)
    for k, sl in enumerate(ndimage.find_objects(lab), start=1):
        if sl is None:
            continue
        h, w = sl[0].stop - sl[0].start, sl[1].stop - sl[1].start
        img = crops[int(rng.integers(len(crops)))].rgb
        if (img.shape[0] > img.shape[1]) != (h > w):
            img = np.rot90(img)
        img = cv2.resize(np.ascontiguousarray(img), (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
        m = lab[sl] == k
        albedo[sl][m] = img[m]


def retexture(scene: SynthScene, bank: TextureBank, rng: np.random.Generator) -> SynthScene:
    """``scene`` with its albedo and radiance painted from ``bank`` (geometry and labels unchanged)."""
    shape = scene.class_id.shape
    albedo = scene.albedo.astype(np.float32)
    for k in bank.classes:
        m = scene.class_id == k
        if not m.any():
            continue
        if k == _VEHICLE:
            _paste_vehicles(albedo, scene.class_id, bank.crops[k], rng)
        else:
            albedo[m] = _class_texture(bank.crops[k], shape, scene.res, rng)[m]
    shade = scene.radiance.astype(np.float32) / np.maximum(scene.albedo.astype(np.float32), 1.0)
    shade = shade.mean(-1, keepdims=True).clip(0, 2)
    albedo8 = np.clip(albedo, 0, 255).astype(np.uint8)
    radiance = np.clip(albedo * shade, 0, 255).astype(np.uint8)
    return replace(scene, albedo=albedo8, radiance=radiance, params={**scene.params, "texture_bank": bank.split})
