"""Terrain classifier forms: region patches, the patch CNN (fit, save/load), legacy checkpoints."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from perception.errors import InputError
from perception.segmentation.descriptors import LEGACY_COLUMNS, N_FEATURES, region_patches
from perception.segmentation.result import N_CLASSES
from perception.segmentation.terrain_classifier import (
    PatchSpec,
    Samples,
    TerrainClassifier,
    _mlp,
    fit_classifier,
    fit_patch_classifier,
    load_classifier,
    training_samples,
)


def test_region_patches_are_centred_inside_their_region() -> None:
    img = np.zeros((40, 60, 3), np.uint8)
    img[..., 0] = np.arange(60, dtype=np.uint8)[None, :]  # red = column
    img[..., 1] = np.arange(40, dtype=np.uint8)[:, None]  # green = row
    lab = np.full((40, 60), -1, np.int32)
    lab[10:31, 5:26] = 2  # a 21x21 square centred on (20, 15)
    lab[:, 40:] = 7
    p = region_patches(img, lab, np.array([2, 7]), 3, 8)
    assert p.shape == (2, 3, 8, 8, 3) and p.dtype == np.uint8
    assert p[0, 0, 4, 4, 0] == 15 and p[0, 0, 4, 4, 1] == 20  # the square's most interior pixel
    centres = p[:, :, 4, 4, :2].astype(int)
    assert ((centres[0, :, 0] >= 5) & (centres[0, :, 0] <= 25)).all()
    assert (centres[1, :, 0] >= 40).all()
    rnd = region_patches(img, lab, np.array([7]), 4, 8, np.random.default_rng(1))
    assert (rnd[0, :, 4, 4, 0] >= 40).all()
    with pytest.raises(InputError, match="no pixels"):
        region_patches(img, lab, np.array([3]), 1, 8)
    with pytest.raises(InputError):
        region_patches(img, lab[:10], np.array([2]), 1, 8)


def _two_textures(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A frame (48, 64, 3): left half flat grey-green, right half the same mean with stripes."""
    img = np.full((48, 64, 3), 110, np.uint8)
    img[:, 32:] = np.where((np.arange(32) // 2 % 2 == 0)[None, :, None], 70, 150).astype(np.uint8)
    img = np.clip(img + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)
    gt = np.zeros((48, 64), np.uint8)
    gt[:, :32], gt[:, 32:] = 3, 1
    return img, gt


def test_patch_cnn_learns_texture_and_round_trips(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    spec = PatchSpec(2, 16)
    parts = []
    regions = (np.arange(64)[None, :] // 16 + 4 * (np.arange(48)[:, None] // 16)).astype(np.int32)
    for _ in range(15):
        img, gt = _two_textures(rng)
        parts.append(training_samples(img, regions, gt, patches=spec, rng=rng))
    samples = Samples.concat(parts)
    clf, rep = fit_patch_classifier(samples, epochs=12, lr=5e-3, batch=32, threads=1)
    assert rep.train_accuracy > 0.9 and rep.class_counts == {1: 90, 3: 90}
    img, gt = _two_textures(np.random.default_rng(9))
    lab = regions
    ids, p, _ = clf.classify_regions(img, lab)
    assert p.argmax(1).tolist() == [3, 3, 1, 1] * 3
    path = clf.save(tmp_path / "cnn.pt")
    again = load_classifier(path)
    assert again.patches == spec
    np.testing.assert_allclose(again.classify_regions(img, lab)[1], p, atol=1e-6)
    with pytest.raises(InputError, match="patches"):
        again.predict_proba(np.zeros((2, N_FEATURES), np.float32))


def test_a_34_feature_mlp_checkpoint_reads_its_legacy_columns(tmp_path: Path) -> None:
    n = len(LEGACY_COLUMNS)
    model = _mlp(n, 128)
    old = TerrainClassifier(model, np.zeros(n, np.float32), np.ones(n, np.float32))
    path = old.save(tmp_path / "old.pt")
    clf = load_classifier(path)
    feats = np.random.default_rng(2).normal(size=(4, N_FEATURES)).astype(np.float32)
    with torch.no_grad():
        want = torch.softmax(model(torch.from_numpy(feats[:, LEGACY_COLUMNS])), 1).numpy()
    np.testing.assert_allclose(clf.predict_proba(feats), want, atol=1e-6)
    assert clf.predict_proba(feats).shape == (4, N_CLASSES)


def test_an_mlp_ensemble_averages_its_members_and_round_trips(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    feats = rng.normal(size=(200, N_FEATURES)).astype(np.float32)
    labels = np.where(feats[:, 0] > 0, 1, 3)
    one, _ = fit_classifier(feats, labels, epochs=60, lr=1e-2, height_dropout=False)
    ens, rep = fit_classifier(feats, labels, epochs=60, lr=1e-2, height_dropout=False, members=3)
    assert rep.train_accuracy > 0.9
    first = TerrainClassifier(ens.model.members[0], ens.mean, ens.std)
    np.testing.assert_allclose(first.predict_proba(feats), one.predict_proba(feats), atol=1e-5)  # member 0 = seed 0
    members = [TerrainClassifier(m, ens.mean, ens.std).predict_proba(feats) for m in ens.model.members]
    np.testing.assert_allclose(ens.predict_proba(feats), np.mean(members, 0), atol=1e-5)
    again = load_classifier(ens.save(tmp_path / "ens.pt"))
    np.testing.assert_allclose(again.predict_proba(feats), ens.predict_proba(feats), atol=1e-6)
    with pytest.raises(InputError, match="members"):
        fit_classifier(feats, labels, epochs=1, members=0)
