"""Labelled crops of real aerial photos, cut at run time from the shared data sets.

``crops.json`` (committed, hand-labelled) lists rectangles ``[x, y, w, h]`` in pixels of a bundle's
``frames/NNNNNN.jpg`` with a DESIGN.md class id and a split; the photos themselves never enter
the repository.  A split is a set of photos: ``test`` crops come from photos no ``train`` crop uses.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from perception.errors import InputError

__all__ = ["CROPS_JSON", "Crop", "TextureBank", "load_bank"]

CROPS_JSON = Path(__file__).resolve().parent / "crops.json"
Split = Literal["train", "test"]


@dataclass(frozen=True, eq=False)
class Crop:
    """One labelled crop: ``rgb`` (h, w, 3) uint8, its class id and the photo's ground sample distance."""

    rgb: np.ndarray
    class_id: int
    gsd_m: float
    source: str


@dataclass(frozen=True, eq=False)
class TextureBank:
    """Crops by class id; ``classes`` lists the ids that have at least one crop."""

    crops: dict[int, tuple[Crop, ...]]
    split: str

    @property
    def classes(self) -> tuple[int, ...]:
        return tuple(sorted(k for k, v in self.crops.items() if v))


def load_bank(data_root: str | Path, split: Split = "train", crops_json: str | Path = CROPS_JSON) -> TextureBank:
    """Cut the ``split`` crops of ``crops_json`` from the photos under ``data_root`` (``../shared/data``)."""
    if split not in ("train", "test"):
        raise InputError(f"texture bank: split must be train or test, got {split!r}")
    root = Path(data_root)
    try:
        doc = json.loads(Path(crops_json).read_text())
        sources, rows = doc["sources"], doc["crops"]
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(f"texture bank: {crops_json}: unreadable crop list: {exc}") from exc
    out: dict[int, list[Crop]] = {}
    images: dict[tuple[str, int], np.ndarray] = {}
    for row in rows:
        if row["split"] != split:
            continue
        key = (str(row["set"]), int(row["frame"]))
        if key not in images:
            path = root / key[0] / "frames" / f"{key[1]:06d}.jpg"
            bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if bgr is None:
                raise InputError(f"texture bank: photo {path} missing or unreadable (data root {root})")
            images[key] = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        img = images[key]
        x, y, w, h = (int(v) for v in row["rect"])
        x0, y0 = max(x, 0), max(y, 0)
        x1, y1 = min(x + w, img.shape[1]), min(y + h, img.shape[0])
        if x1 - x0 < 8 or y1 - y0 < 8:
            raise InputError(f"texture bank: crop {row} lies outside its {img.shape[1]}x{img.shape[0]} photo")
        cls = int(row["class"])
        if not 1 <= cls <= 10:
            raise InputError(f"texture bank: crop {row}: class id {cls} outside 1..10")
        gsd = float(sources[key[0]]["gsd_m"])
        out.setdefault(cls, []).append(Crop(np.ascontiguousarray(img[y0:y1, x0:x1]), cls, gsd, f"{key[0]}/{key[1]}"))
    if not out:
        raise InputError(f"texture bank: no {split} crops in {crops_json}")
    return TextureBank({k: tuple(v) for k, v in out.items()}, split)
