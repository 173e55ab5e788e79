"""Ground-truth and pose files: ``poses.csv`` (index + row-major T_wc), depth, labels, terrain.

``OUT/poses.csv`` uses the same format as ``groundtruth/poses.csv`` so evaluation compares like
with like.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from perception import atomic
from perception.bundle import _csv_rows, _float
from perception.errors import InputError

__all__ = [
    "POSE_COLUMNS",
    "write_poses_csv",
    "read_poses_csv",
    "TerrainTruth",
    "read_terrain",
    "write_terrain",
    "read_depth",
    "read_label",
    "read_scene",
    "scene_entrance_xyz",
]

POSE_COLUMNS = ("index",) + tuple(f"T_wc_{r}{c}" for r in range(4) for c in range(4))


def write_poses_csv(path: str | Path, indices: np.ndarray, T_wc: np.ndarray) -> Path:
    """Write camera-to-world poses (N, 4, 4) with their frame indices (N,)."""
    lines = [",".join(POSE_COLUMNS)]
    for i, T in zip(np.asarray(indices), np.asarray(T_wc), strict=True):
        lines.append(f"{int(i)}," + ",".join(f"{v:.12g}" for v in T.reshape(-1)))
    return atomic.write_text(path, "\n".join(lines) + "\n")


def read_poses_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Frame indices (N,) and camera-to-world poses (N, 4, 4) from a ``poses.csv``."""
    path = Path(path)
    idx, poses = [], []
    for line, row in _csv_rows(path, POSE_COLUMNS):
        try:
            idx.append(int(row[0]))
        except ValueError:
            raise InputError(f"{path}:{line}: index {row[0]!r} is not an integer") from None
        poses.append([_float(path, line, POSE_COLUMNS[k + 1], row[k + 1]) for k in range(16)])
    if not poses:
        raise InputError(f"{path}: holds no poses")
    return np.array(idx), np.array(poses).reshape(-1, 4, 4)


@dataclass(frozen=True)
class TerrainTruth:
    """``terrain.npz``: layers (rows, cols) on the DESIGN.md grid (rows along +y) at ``x0, y0, res``."""

    x0: float
    y0: float
    res: float
    height: np.ndarray
    class_id: np.ndarray
    traversable: np.ndarray
    extra: dict[str, np.ndarray]


def read_terrain(path: str | Path) -> TerrainTruth:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: missing")
    try:
        with np.load(path) as d:
            data = {k: d[k] for k in d.files}
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a readable npz: {exc}") from exc
    try:
        return TerrainTruth(
            float(data.pop("x0")), float(data.pop("y0")), float(data.pop("res")),
            data.pop("height"), data.pop("class"), data.pop("traversable").astype(bool), data,
        )
    except KeyError as exc:
        raise InputError(f"{path}: missing layer {exc}") from exc


def write_terrain(path: str | Path, truth: TerrainTruth) -> Path:
    return atomic.write_npz(
        path, x0=np.float64(truth.x0), y0=np.float64(truth.y0), res=np.float64(truth.res),
        height=truth.height, **{"class": truth.class_id}, traversable=truth.traversable, **truth.extra,
    )


def read_depth(path: str | Path) -> np.ndarray:
    try:
        return np.load(Path(path))
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a readable depth map: {exc}") from exc


def read_label(path: str | Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{path}: not a readable label image")
    return img


def read_scene(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: unreadable scene.json: {exc}") from exc


def scene_entrance_xyz(doc: dict[str, Any], path: str | Path = "scene.json") -> np.ndarray | None:
    """The true entrance (3,) world ENU m of a scene.json dict, or ``None`` when it names none.

    DESIGN.md: ``entrance`` is ``{"xyz": [x, y, z], "kind": ...}`` or a bare ``[x, y, z]`` list
    (truth from another generator); a present but malformed entrance is an :class:`InputError`.
    """
    ent = doc.get("entrance") if isinstance(doc, dict) else None
    if ent is None:
        return None
    xyz = ent.get("xyz") if isinstance(ent, dict) else ent
    try:
        a = np.asarray(xyz, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{path}: entrance {ent!r} is not [x, y, z] or {{'xyz': [x, y, z]}}") from None
    if a.shape != (3,) or not np.isfinite(a).all():
        raise InputError(f"{path}: entrance {ent!r} is not [x, y, z] or {{'xyz': [x, y, z]}}")
    return a
