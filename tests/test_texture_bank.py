"""Texture bank: crops cut from the photos at run time, held-out photos kept apart, scenes
repainted without touching geometry or labels, camera randomisation."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from mission.sim.synth.scene import make_scene
from mission.sim.texture_bank.bank import CROPS_JSON, load_bank
from mission.sim.texture_bank.retexture import retexture
from mission.sim.texture_bank.sensor import randomise_frame
from perception.errors import InputError


def test_the_shipped_labels_keep_test_photos_out_of_training() -> None:
    crops = json.loads(CROPS_JSON.read_text())["crops"]
    photos = {s: {(c["set"], c["frame"]) for c in crops if c["split"] == s} for s in ("train", "test")}
    assert photos["train"] and photos["test"] and not photos["train"] & photos["test"]
    train_classes = {c["class"] for c in crops if c["split"] == "train"}
    assert train_classes >= {1, 2, 3, 5, 6, 7, 8, 9, 10}


def _fake_data(tmp_path: Path) -> tuple[Path, Path]:
    img = np.zeros((100, 120, 3), np.uint8)
    img[10:40, 20:60] = (200, 10, 10)  # red in RGB
    frames = tmp_path / "setA" / "frames"
    frames.mkdir(parents=True)
    cv2.imwrite(str(frames / "000003.jpg"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 100])
    doc = {"sources": {"setA": {"gsd_m": 0.05}}, "crops": [
        {"set": "setA", "frame": 3, "class": 3, "rect": [20, 10, 40, 30], "split": "train"},
        {"set": "setA", "frame": 3, "class": 1, "rect": [0, 50, 50, 50], "split": "test"}]}
    path = tmp_path / "crops.json"
    path.write_text(json.dumps(doc))
    return tmp_path, path


def test_crops_are_cut_from_the_photos_in_rgb(tmp_path: Path) -> None:
    root, crops = _fake_data(tmp_path)
    bank = load_bank(root, "train", crops)
    assert bank.classes == (3,)
    crop = bank.crops[3][0]
    assert crop.rgb.shape == (30, 40, 3) and crop.gsd_m == 0.05
    assert crop.rgb[..., 0].mean() > 180 and crop.rgb[..., 2].mean() < 40
    assert load_bank(root, "test", crops).classes == (1,)


def test_missing_photos_and_bad_splits_are_clear_errors(tmp_path: Path) -> None:
    _, crops = _fake_data(tmp_path)
    with pytest.raises(InputError, match="missing or unreadable"):
        load_bank(tmp_path / "nowhere", "train", crops)
    with pytest.raises(InputError, match="split"):
        load_bank(tmp_path, "val", crops)  # type: ignore[arg-type]


def test_retexture_repaints_bank_classes_only(tmp_path: Path) -> None:
    root, crops = _fake_data(tmp_path)
    bank = load_bank(root, "train", crops)
    scene = make_scene("field", 3, (40.0, 40.0), 0.2)
    new = retexture(scene, bank, np.random.default_rng(0))
    assert new.height is scene.height and new.class_id is scene.class_id
    grass = scene.class_id == 3
    assert grass.any() and (~grass).any()
    assert new.albedo[grass][:, 0].mean() > 150  # painted from the red crop
    np.testing.assert_array_equal(new.albedo[~grass], scene.albedo[~grass])


def test_randomise_frame_is_deterministic_per_seed_and_keeps_shape() -> None:
    img = np.full((48, 64, 3), 120, np.uint8)
    a = randomise_frame(img, np.random.default_rng(1))
    b = randomise_frame(img, np.random.default_rng(1))
    c = randomise_frame(img, np.random.default_rng(2))
    assert a.shape == img.shape and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)
    assert np.abs(a.astype(int) - c.astype(int)).mean() > 1.0


def test_bank_samples_give_each_class_regions_without_height_cues(tmp_path: Path) -> None:
    from mission.sim.texture_bank.patches import bank_samples
    from perception.segmentation.descriptors import N_FEATURES

    root, crops = _fake_data(tmp_path)
    s = bank_samples(load_bank(root, "train", crops), per_class=15, seed=1)
    feats, labels = s.feats, s.labels
    assert s.patches.shape[:2] == (len(labels), 3) and s.patches.dtype == np.uint8
    assert feats.shape[1] == N_FEATURES and len(labels) >= 15
    assert set(labels.tolist()) == {3}
    assert np.all(feats[:, -1] == 0)  # coverage flag: no height cues
