"""Terrain class of each instance: a small torch model over region descriptors and image patches.

Two forms share one interface (:meth:`TerrainClassifier.classify_regions`):

* ``mlp``: an MLP, or the mean of several (:class:`MlpEnsemble`), over a
  :func:`~perception.segmentation.descriptors.region_descriptors` vector — the shipped form;
* ``cnn``: a small CNN over ``n_patches`` RGB patches cut inside the region
  (:func:`~perception.segmentation.descriptors.region_patches`, at the processed resolution)
  whose pooled features join the same descriptor (so the height cues) in the MLP head; a
  region's probabilities are the mean over its patches.  On the held-out rendered scenes it is
  on a par with the MLP, on brighton_beach's real frames worse, at twice the cost
  (``weights/README.md``), so it is an option of ``train-terrain``, not the default.

Descriptors are standardised with the training set's mean/std, stored in the checkpoint with the
weights.  Training (CPU, minutes) uses regions of the classical proposals of labelled frames, each
labelled with its majority ground-truth class (:mod:`~perception.segmentation.training`).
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
from perception.segmentation.descriptors import (
    LEGACY_COLUMNS,
    N_FEATURES,
    drop_height,
    region_descriptors,
    region_patches,
)
from perception.segmentation.height_cues import HeightCues
from perception.segmentation.result import N_CLASSES

__all__ = [
    "DEFAULT_WEIGHTS",
    "PatchSpec",
    "Samples",
    "TerrainClassifier",
    "TrainReport",
    "load_classifier",
    "training_samples",
    "fit_classifier",
    "fit_patch_classifier",
]

log = logging.getLogger("dropzone.segmentation")

#: Shipped weights, made by ``dropzone train-terrain`` (see ``weights/README.md``).
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "terrain_default.pt"
_HIDDEN = 128
_FORMATS = ("dropzone-terrain-mlp-1", "dropzone-terrain-cnn-1")


@dataclass(frozen=True)
class PatchSpec:
    """Patches per region and their side (processed pixels) of the ``cnn`` form."""

    n_patches: int = 3
    size_px: int = 32

    def __post_init__(self) -> None:
        if self.n_patches < 1 or not 8 <= self.size_px <= 128:
            raise InputError(f"terrain patches: n_patches >= 1 and size_px in 8..128 expected, got {self}")


def _mlp(n_in: int, hidden: int) -> nn.Module:
    return nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                         nn.Linear(hidden, N_CLASSES))


class MlpEnsemble(nn.Module):
    """Log of the mean class probabilities of several MLPs trained from different seeds: on
    photos no training set holds, one MLP's answer moves with its seed; the mean moves less."""

    def __init__(self, n_in: int, hidden: int, members: int) -> None:
        super().__init__()
        self.members = nn.ModuleList(_mlp(n_in, hidden) for _ in range(members))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        p = torch.stack([torch.softmax(m(x), dim=1) for m in self.members]).mean(0)
        return torch.log(p.clamp_min(1e-12))


def _mlp_model(n_in: int, hidden: int, members: int) -> nn.Module:
    return _mlp(n_in, hidden) if members == 1 else MlpEnsemble(n_in, hidden, members)


class PatchNet(nn.Module):
    """Logits (N, C) of descriptors (N, F) standardised and patches (N, 3, S, S) in [-2, 2]:
    three 3x3 conv layers (16, 32, 32 channels, 2x2 max-pooling between), global mean pooling,
    then the MLP head over the pooled features and the descriptor."""

    WIDTH = 32

    def __init__(self, n_desc: int, hidden: int) -> None:
        super().__init__()
        w = self.WIDTH
        self.conv = nn.Sequential(
            nn.Conv2d(3, 16, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2),
            nn.Conv2d(16, 32, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2),
            nn.Conv2d(32, w, 3, padding=1), nn.ReLU(), nn.AdaptiveAvgPool2d(1), nn.Flatten())
        self.head = _mlp(n_desc + w, hidden)

    def forward(self, desc: torch.Tensor, patches: torch.Tensor) -> torch.Tensor:
        return self.head(torch.cat([desc, self.conv(patches)], 1))


def _patch_tensor(patches: np.ndarray) -> torch.Tensor:
    """(N, S, S, 3) uint8 -> (N, 3, S, S) float32 in [-2, 2]."""
    x = torch.from_numpy(np.ascontiguousarray(patches)).permute(0, 3, 1, 2).to(torch.float32)
    return x / 63.75 - 2.0


@dataclass(frozen=True, eq=False)
class Samples:
    """Labelled training regions: descriptors ``feats`` (K, F) float32, class ids ``labels`` (K,)
    int64, RGB ``patches`` (K, P, S, S, 3) uint8 cut inside each region."""

    feats: np.ndarray
    labels: np.ndarray
    patches: np.ndarray

    @staticmethod
    def concat(parts: list[Samples]) -> Samples:
        if not parts:
            raise InputError("train-terrain: no samples")
        return Samples(np.concatenate([p.feats for p in parts]), np.concatenate([p.labels for p in parts]),
                       np.concatenate([p.patches for p in parts]))


@dataclass
class TerrainClassifier:
    """A trained model with its input standardisation (``mean``/``std`` (F,)); ``patches`` is set
    for the ``cnn`` form (``model`` a :class:`PatchNet`), None for the ``mlp`` form; ``columns``
    (F,) are the descriptor columns a model made for an older descriptor reads (None: all)."""

    model: nn.Module
    mean: np.ndarray
    std: np.ndarray
    patches: PatchSpec | None = None
    columns: np.ndarray | None = None

    def predict_proba(self, feats: np.ndarray, patches: np.ndarray | None = None) -> np.ndarray:
        """Class probabilities (K, C) float32 of descriptors (K, F) and, for the ``cnn`` form,
        patches (K, P, S, S, 3) uint8 (the mean over the P patches)."""
        feats = np.asarray(feats, np.float32)
        if self.columns is not None and feats.ndim == 2 and feats.shape[1] == N_FEATURES:
            feats = feats[:, self.columns]
        if feats.ndim != 2 or feats.shape[1] != len(self.mean):
            raise InputError(f"terrain classifier expects (K, {len(self.mean)}) descriptors, got {feats.shape}")
        if len(feats) == 0:
            return np.zeros((0, N_CLASSES), np.float32)
        x = torch.from_numpy((feats - self.mean) / self.std)
        self.model.eval()
        if self.patches is None:
            with torch.no_grad():
                return torch.softmax(self.model(x), dim=1).numpy().astype(np.float32)
        s = self.patches.size_px
        if patches is None or patches.ndim != 5 or patches.shape[0] != len(feats) or patches.shape[2:] != (s, s, 3):
            raise InputError(f"terrain classifier expects ({len(feats)}, P, {s}, {s}, 3) patches, got "
                             f"{None if patches is None else patches.shape}")
        k, p = patches.shape[:2]
        with torch.no_grad():
            logits = self.model(x.repeat_interleave(p, 0), _patch_tensor(patches.reshape(k * p, s, s, 3)))
            prob = torch.softmax(logits, dim=1).reshape(k, p, -1).mean(1)
        return prob.numpy().astype(np.float32)

    def classify_regions(self, image: np.ndarray, labels: np.ndarray, cues: HeightCues | None = None
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ids (K,), probabilities (K, C) and pixel counts (K,) of the regions of ``labels`` (h, w);
        ``cues`` are the frame's height cues (None without a metric reconstruction)."""
        ids, feats = region_descriptors(image, labels, cues)
        counts = np.bincount(np.searchsorted(ids, labels[labels >= 0]), minlength=len(ids))
        patches = None
        if self.patches is not None:
            patches = region_patches(image, labels, ids, self.patches.n_patches, self.patches.size_px)
        return ids, self.predict_proba(feats, patches), counts

    def save(self, path: str | Path, meta: dict | None = None) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        state = {k: v.to(torch.float32) for k, v in self.model.state_dict().items()}
        tmp = path.with_name(path.name + ".tmp")
        ps = self.patches
        members = len(self.model.members) if isinstance(self.model, MlpEnsemble) else 1
        torch.save({"format": _FORMATS[ps is not None], "n_features": len(self.mean), "hidden": _HIDDEN,
                    "members": members,
                    "n_patches": 0 if ps is None else ps.n_patches, "patch_px": 0 if ps is None else ps.size_px,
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
    if not isinstance(ckpt, dict) or ckpt.get("format") not in _FORMATS:
        raise InputError(f"terrain model {path}: not a dropzone terrain classifier")
    n_in, columns = int(ckpt["n_features"]), None
    if n_in == len(LEGACY_COLUMNS) and ckpt["format"] == _FORMATS[0]:
        columns = LEGACY_COLUMNS
    elif n_in != N_FEATURES:
        raise InputError(f"terrain model {path}: made for {n_in} features, descriptors have {N_FEATURES}")
    spec = None
    model: nn.Module
    if ckpt["format"] == _FORMATS[1]:
        spec = PatchSpec(int(ckpt["n_patches"]), int(ckpt["patch_px"]))
        model = PatchNet(n_in, int(ckpt["hidden"]))
    else:
        members = int(ckpt.get("members", 1))
        if members < 1:
            raise InputError(f"terrain model {path}: {members} ensemble members")
        model = _mlp_model(n_in, int(ckpt["hidden"]), members)
    try:
        model.load_state_dict(ckpt["state_dict"])
    except RuntimeError as exc:
        raise InputError(f"terrain model {path}: weights do not fit its {ckpt['format']} network: {exc}") from exc
    return TerrainClassifier(model, ckpt["mean"].numpy().astype(np.float32), ckpt["std"].numpy().astype(np.float32),
                             spec, columns)


def training_samples(image: np.ndarray, regions: np.ndarray, gt: np.ndarray, min_purity: float = 0.6,
                     cues: HeightCues | None = None, patches: PatchSpec | None = None,
                     rng: np.random.Generator | None = None) -> Samples:
    """Descriptors, majority class and patches of the labelled regions of one frame.

    ``regions`` (h, w) region ids, ``gt`` (h, w) ground-truth class ids at the same resolution.
    Regions whose majority class is unknown (0) or holds less than ``min_purity`` are skipped.
    ``cues`` are the frame's height cues (from ground-truth depth and poses when training);
    ``patches`` (default :class:`PatchSpec`) are centred at random inside the region with ``rng``.
    """
    spec = patches or PatchSpec()
    ids, feats = region_descriptors(image, regions, cues)
    if len(ids) == 0:
        return Samples(feats, np.zeros(0, np.int64), np.zeros((0, spec.n_patches, spec.size_px, spec.size_px, 3),
                                                              np.uint8))
    r = np.searchsorted(ids, regions.reshape(-1))
    hist = np.bincount(r * N_CLASSES + gt.reshape(-1).astype(np.int64), minlength=len(ids) * N_CLASSES)
    hist = hist.reshape(len(ids), N_CLASSES)
    cls = hist.argmax(1)
    cnt = hist.sum(1)
    ok = (cls != 0) & (hist.max(1) >= min_purity * cnt)
    pats = region_patches(image, regions, ids[ok], spec.n_patches, spec.size_px, rng)
    return Samples(feats[ok], cls[ok].astype(np.int64), pats)


@dataclass(frozen=True)
class TrainReport:
    """What :func:`fit_classifier` did: samples, per-class counts, train accuracy, seconds."""

    samples: int
    class_counts: dict[int, int]
    train_accuracy: float
    seconds: float


def _class_weights(labels: np.ndarray) -> tuple[np.ndarray, torch.Tensor]:
    """Per-class counts (C,) and loss weights (C,) proportional to 1/sqrt(count), mean 1 over present classes."""
    counts = np.bincount(labels, minlength=N_CLASSES).astype(np.float64)
    w = np.where(counts > 0, 1.0 / np.sqrt(np.maximum(counts, 1)), 0.0)
    w = w / w[counts > 0].mean()
    return counts, torch.tensor(w, dtype=torch.float32)


def _check(feats: np.ndarray, labels: np.ndarray) -> None:
    if len(feats) == 0:
        raise InputError("train-terrain: no labelled regions to train on")
    if feats.shape[1] != N_FEATURES:
        raise InputError(f"train-terrain: descriptors have {feats.shape[1]} features, expected {N_FEATURES}")
    if len(labels) != len(feats):
        raise InputError(f"train-terrain: {len(feats)} descriptors but {len(labels)} labels")


def fit_classifier(feats: np.ndarray, labels: np.ndarray, epochs: int = 300, seed: int = 0,
                   lr: float = 3e-3, height_dropout: bool = True, members: int = 1
                   ) -> tuple[TerrainClassifier, TrainReport]:
    """Train the ``mlp`` form on descriptors (K, F) and class ids (K,) (full-batch AdamW,
    class-balanced loss); ``members`` > 1 trains that many from seeds ``seed``, ``seed + 1``, ...
    and averages their probabilities (:class:`MlpEnsemble`).

    With ``height_dropout`` every sample that has height cues is also given without them
    (:func:`~perception.segmentation.descriptors.drop_height`), so the model classifies frames
    with and without a metric reconstruction.
    """
    _check(feats, labels)
    t0 = time.perf_counter()
    if height_dropout:
        has = feats[:, -1] > 0
        feats = np.concatenate([feats, drop_height(feats[has])])
        labels = np.concatenate([labels, labels[has]])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a 128-wide MLP gains nothing from threads; they only contend
    try:
        if members < 1:
            raise InputError(f"train-terrain: members must be >= 1, got {members}")
        return _fit(feats, labels, epochs, seed, lr, t0, members)
    finally:
        torch.set_num_threads(threads)


def _fit(feats: np.ndarray, labels: np.ndarray, epochs: int, seed: int, lr: float, t0: float, members: int
         ) -> tuple[TerrainClassifier, TrainReport]:
    mean = feats.mean(0).astype(np.float32)
    std = np.maximum(feats.std(0), 1e-6).astype(np.float32)
    x = torch.from_numpy(((feats - mean) / std).astype(np.float32))
    y = torch.from_numpy(labels.astype(np.int64))
    counts, w = _class_weights(labels)
    loss_fn = nn.CrossEntropyLoss(weight=w)
    nets = []
    for k in range(members):
        torch.manual_seed(seed + k)
        net = _mlp(N_FEATURES, _HIDDEN)
        opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
        for _ in range(epochs):
            opt.zero_grad()
            loss = loss_fn(net(x), y)
            loss.backward()
            opt.step()
        nets.append(net)
    model: nn.Module = nets[0]
    if members > 1:
        model = MlpEnsemble(N_FEATURES, _HIDDEN, members)
        model.members = nn.ModuleList(nets)
    clf = TerrainClassifier(model, mean, std)
    acc = float((clf.predict_proba(feats).argmax(1) == labels).mean())
    rep = TrainReport(len(labels), {int(c): int(n) for c, n in enumerate(counts) if n}, acc, time.perf_counter() - t0)
    log.info("terrain classifier: %d regions, train accuracy %.3f, %.1f s", rep.samples, acc, rep.seconds)
    return clf, rep


def fit_patch_classifier(samples: Samples, epochs: int = 20, seed: int = 0, lr: float = 2e-3, batch: int = 256,
                         threads: int = 2) -> tuple[TerrainClassifier, TrainReport]:
    """Train the ``cnn`` form (mini-batch AdamW with a cosine schedule, class-balanced loss).

    Every epoch each region is shown with one of its patches, at random, rotated by a random
    multiple of 90 degrees and mirrored at random; a region with height cues is shown without
    them half of the time (as :func:`fit_classifier`'s ``height_dropout``).
    """
    feats, labels, patches = samples.feats, samples.labels, samples.patches
    _check(feats, labels)
    if patches.ndim != 5 or len(patches) != len(feats) or patches.shape[2] != patches.shape[3]:
        raise InputError(f"train-terrain: patches (K, P, S, S, 3) expected, got {patches.shape}")
    t0 = time.perf_counter()
    old_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        torch.manual_seed(seed)
        rng = np.random.default_rng(seed)
        mean = feats.mean(0).astype(np.float32)
        std = np.maximum(feats.std(0), 1e-6).astype(np.float32)
        x_full = torch.from_numpy(((feats - mean) / std).astype(np.float32))
        x_drop = torch.from_numpy(((drop_height(feats) - mean) / std).astype(np.float32))
        has = torch.from_numpy(feats[:, -1] > 0)
        y = torch.from_numpy(labels.astype(np.int64))
        counts, w = _class_weights(labels)
        k, p, s = len(feats), patches.shape[1], patches.shape[2]
        model = PatchNet(N_FEATURES, _HIDDEN)
        opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
        steps = epochs * ((k + batch - 1) // batch)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=max(steps, 1), pct_start=0.15)
        loss_fn = nn.CrossEntropyLoss(weight=w)
        model.train()
        for ep in range(epochs):
            order = rng.permutation(k)
            which = rng.integers(p, size=k)
            drop = torch.from_numpy(rng.random(k) < 0.5) & has
            total = 0.0
            for b in range(0, k, batch):
                idx = order[b:b + batch]
                xb = torch.where(drop[idx, None], x_drop[idx], x_full[idx])
                pb = _patch_tensor(patches[idx, which[idx]])
                pb = torch.rot90(pb, int(rng.integers(4)), (2, 3))
                if rng.random() < 0.5:
                    pb = pb.flip(3)
                opt.zero_grad()
                loss = loss_fn(model(xb, pb), y[idx])
                loss.backward()
                opt.step()
                sched.step()
                total += float(loss.detach()) * len(idx)
            log.info("terrain cnn: epoch %d/%d loss %.3f (%.0f s)", ep + 1, epochs, total / k, time.perf_counter() - t0)
        clf = TerrainClassifier(model, mean, std, PatchSpec(p, s))
        pred = np.concatenate([clf.predict_proba(feats[i:i + 2048], patches[i:i + 2048]).argmax(1)
                               for i in range(0, k, 2048)])
    finally:
        torch.set_num_threads(old_threads)
    acc = float((pred == labels).mean())
    rep = TrainReport(k, {int(c): int(n) for c, n in enumerate(counts) if n}, acc, time.perf_counter() - t0)
    log.info("terrain cnn: %d regions, train accuracy %.3f, %.1f s", rep.samples, acc, rep.seconds)
    return clf, rep
