"""Atomic file writes: write a temp file in the same folder, fsync, then rename over the target.

A crash at any point leaves either the old file or the new one, never a half-written file.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from perception.errors import InputError

__all__ = ["atomic_write", "write_bytes", "write_text", "write_json", "write_image", "write_npy", "write_npz"]


def atomic_write(path: str | Path, writer: Callable[[Path], object]) -> Path:
    """Call ``writer(tmp_path)`` and rename the result onto ``path`` (same directory).

    The writer's return value (e.g. the byte count of ``Path.write_text``) is ignored.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        writer(tmp_path)
        with open(tmp_path, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise
    return path


def write_bytes(path: str | Path, data: bytes) -> Path:
    return atomic_write(path, lambda p: p.write_bytes(data))


def write_text(path: str | Path, text: str) -> Path:
    return atomic_write(path, lambda p: p.write_text(text))


def write_json(path: str | Path, obj: Any) -> Path:
    return write_text(path, json.dumps(obj, indent=2, allow_nan=False) + "\n")


def write_image(path: str | Path, image_rgb: np.ndarray) -> Path:
    """Write an RGB (H, W, 3) or single-channel (H, W) uint8 image; format from the suffix."""
    path = Path(path)
    img = image_rgb if image_rgb.ndim == 2 else cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(path.suffix, img)
    if not ok:
        raise InputError(f"{path}: OpenCV cannot encode an image as {path.suffix}")
    return write_bytes(path, buf.tobytes())


def write_npy(path: str | Path, array: np.ndarray) -> Path:
    def _w(p: Path) -> None:
        with open(p, "wb") as fh:
            np.save(fh, array)

    return atomic_write(path, _w)


def write_npz(path: str | Path, compressed: bool = True, /, **arrays: np.ndarray | np.generic | float) -> Path:
    """Write ``arrays`` (scalars become 0-d arrays) to one ``.npz`` that ``numpy.load`` reads.

    ``path`` and ``compressed`` are positional-only so that any name, even ``compressed``, can be an array.
    Compressed members use zlib level 1: on a 40-frame survey's depth maps 0.40 s of CPU for 8.5 MB
    against numpy's level 6, 0.89 s for 7.9 MB (these files are written while the vehicle waits).
    """

    def _w(p: Path) -> None:
        if not compressed:
            with open(p, "wb") as fh:
                # allow_pickle is passed explicitly: an array named ``allow_pickle`` is then a TypeError rather
                # than a silent flag, and object arrays fail here (our readers load with allow_pickle=False).
                np.savez(fh, allow_pickle=False, **arrays)
            return
        with zipfile.ZipFile(p, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
            for name, value in arrays.items():
                with zf.open(f"{name}.npy", "w", force_zip64=True) as fh:
                    np.lib.format.write_array(fh, np.asanyarray(value), allow_pickle=False)

    return atomic_write(path, _w)
