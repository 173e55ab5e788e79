"""Terrain class of each instance: a small torch MLP over region descriptors.

The model maps a :func:`perception.segmentation.descriptors.region_descriptors` vector to
probabilities over the DESIGN.md classes (ids 0..10).  Inputs are standardised with the
training set's mean/std, stored in the checkpoint with the weights.  Training (CPU, seconds)
uses regions of the classical proposals of labelled frames, each labelled with its majority
ground-truth class; see :func:`train_from_bundles`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from perception.errors import InputError
from perception.segmentation.descriptors import N_FEATURES, drop_height, region_descriptors
from perception.segmentation.height_cues import HeightCues
from perception.segmentation.result import N_CLASSES

__all__ = [
    "DEFAULT_WEIGHTS",
    "TerrainClassifier",
    "TrainReport",
    "load_classifier",
    "training_samples",
    "fit_classifier",
]

log = logging.getLogger("dropzone.segmentation")

#: Shipped weights, made by ``dropzone train-terrain`` (see ``weights/README.md``).
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "terrain_default.pt"
_HIDDEN = 128


def _mlp(n_in: int, hidden: int) -> nn.Module:
    return nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                         nn.Linear(hidden, N_CLASSES))


@dataclass
class TerrainClassifier:
    """A trained model with its input standardisation (``mean``/``std`` (F,))."""

    model: nn.Module
    mean: np.ndarray
    std: np.ndarray

    def predict_proba(self, feats: np.ndarray) -> np.ndarray:
        """Class probabilities (K, C) float32 of descriptors (K, F)."""
        feats = np.asarray(feats, np.float32)
        if feats.ndim != 2 or feats.shape[1] != len(self.mean):
            raise InputError(f"terrain classifier expects (K, {len(self.mean)}) descriptors, got {feats.shape}")
        if len(feats) == 0:
            return np.zeros((0, N_CLASSES), np.float32)
        x = torch.from_numpy((feats - self.mean) / self.std)
        self.model.eval()
        with torch.no_grad():
            return torch.softmax(self.model(x), dim=1).numpy().astype(np.float32)

    def classify_regions(self, image: np.ndarray, labels: np.ndarray, cues: HeightCues | None = None
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ids (K,), probabilities (K, C) and pixel counts (K,) of the regions of ``labels`` (h, w);
        ``cues`` are the frame's height cues (None without a metric reconstruction)."""
        ids, feats = region_descriptors(image, labels, cues)
        counts = np.bincount(np.searchsorted(ids, labels[labels >= 0]), minlength=len(ids))
        return ids, self.predict_proba(feats), counts

    def save(self, path: str | Path, meta: dict | None = None) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        state = {k: v.to(torch.float32) for k, v in self.model.state_dict().items()}
        tmp = path.with_name(path.name + ".tmp")
        torch.save({"format": "dropzone-terrain-mlp-1", "n_features": len(self.mean), "hidden": _HIDDEN,
                    "state_dict": state, "mean": torch.from_numpy(self.mean), "std": torch.from_numpy(self.std),
                    "meta": meta or {}}, tmp)
        tmp.replace(path)
        return path


def load_classifier(path: str | Path | None = None) -> TerrainClassifier:
    """The classifier stored at ``path`` (default: the shipped weights)."""
    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    if not path.is_file():
        raise InputError(f"terrain model {path}: missing (train one with `dropzone train-terrain`)")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises a variety of types for corrupt files
        raise InputError(f"terrain model {path}: unreadable: {exc}") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != "dropzone-terrain-mlp-1":
        raise InputError(f"terrain model {path}: not a dropzone terrain classifier")
    if ckpt["n_features"] != N_FEATURES:
        raise InputError(f"terrain model {path}: made for {ckpt['n_features']} features, descriptors have {N_FEATURES}")
    model = _mlp(N_FEATURES, int(ckpt["hidden"]))
    model.load_state_dict(ckpt["state_dict"])
    return TerrainClassifier(model, ckpt["mean"].numpy().astype(np.float32), ckpt["std"].numpy().astype(np.float32))


def training_samples(image: np.ndarray, regions: np.ndarray, gt: np.ndarray, min_purity: float = 0.6,
                     cues: HeightCues | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Descriptors (K, F), majority class (K,) and pixel counts (K,) of the regions of one frame.

    ``regions`` (h, w) region ids, ``gt`` (h, w) ground-truth class ids at the same resolution.
    Regions whose majority class is unknown (0) or holds less than ``min_purity`` are skipped.
    ``cues`` are the frame's height cues (from ground-truth depth and poses when training).
    """
    ids, feats = region_descriptors(image, regions, cues)
    if len(ids) == 0:
        return feats, np.zeros(0, np.int64), np.zeros(0, np.int64)
    r = np.searchsorted(ids, regions.reshape(-1))
    hist = np.bincount(r * N_CLASSES + gt.reshape(-1).astype(np.int64), minlength=len(ids) * N_CLASSES)
    hist = hist.reshape(len(ids), N_CLASSES)
    cls = hist.argmax(1)
    cnt = hist.sum(1)
    ok = (cls != 0) & (hist.max(1) >= min_purity * cnt)
    return feats[ok], cls[ok], cnt[ok]


@dataclass(frozen=True)
class TrainReport:
    """What :func:`fit_classifier` did: samples, per-class counts, train accuracy, seconds."""

    samples: int
    class_counts: dict[int, int]
    train_accuracy: float
    seconds: float


def fit_classifier(feats: np.ndarray, labels: np.ndarray, epochs: int = 300, seed: int = 0,
                   lr: float = 3e-3, height_dropout: bool = True) -> tuple[TerrainClassifier, TrainReport]:
    """Train the MLP on descriptors (K, F) and class ids (K,) (full-batch AdamW, class-balanced loss).

    With ``height_dropout`` every sample that has height cues is also given without them
    (:func:`~perception.segmentation.descriptors.drop_height`), so the model classifies frames
    with and without a metric reconstruction.
    """
    if len(feats) == 0:
        raise InputError("train-terrain: no labelled regions to train on")
    if feats.shape[1] != N_FEATURES:
        raise InputError(f"train-terrain: descriptors have {feats.shape[1]} features, expected {N_FEATURES}")
    t0 = time.perf_counter()
    if height_dropout:
        has = feats[:, -1] > 0
        feats = np.concatenate([feats, drop_height(feats[has])])
        labels = np.concatenate([labels, labels[has]])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a 64-wide MLP gains nothing from threads; they only contend
    try:
        return _fit(feats, labels, epochs, seed, lr, t0)
    finally:
        torch.set_num_threads(threads)


def _fit(feats: np.ndarray, labels: np.ndarray, epochs: int, seed: int, lr: float, t0: float
         ) -> tuple[TerrainClassifier, TrainReport]:
    torch.manual_seed(seed)
    mean = feats.mean(0).astype(np.float32)
    std = np.maximum(feats.std(0), 1e-6).astype(np.float32)
    x = torch.from_numpy(((feats - mean) / std).astype(np.float32))
    y = torch.from_numpy(labels.astype(np.int64))
    counts = np.bincount(labels, minlength=N_CLASSES).astype(np.float64)
    w = np.where(counts > 0, 1.0 / np.sqrt(np.maximum(counts, 1)), 0.0)
    w = w / w[counts > 0].mean()
    model = _mlp(N_FEATURES, _HIDDEN)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    loss_fn = nn.CrossEntropyLoss(weight=torch.tensor(w, dtype=torch.float32))
    for _ in range(epochs):
        opt.zero_grad()
        loss = loss_fn(model(x), y)
        loss.backward()
        opt.step()
    clf = TerrainClassifier(model, mean, std)
    acc = float((clf.predict_proba(feats).argmax(1) == labels).mean())
    rep = TrainReport(len(labels), {int(c): int(n) for c, n in enumerate(counts) if n}, acc, time.perf_counter() - t0)
    log.info("terrain classifier: %d regions, train accuracy %.3f, %.1f s", rep.samples, acc, rep.seconds)
    return clf, rep
