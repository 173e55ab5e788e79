"""Height cues of the classical backend: top-hats from depth + pose, height-aware proposals and
descriptors, seam filling of class maps, and the backend using a metric reconstruction."""

from __future__ import annotations

import numpy as np
import pytest

from perception.config import SegmentationConfig
from perception.errors import InputError
from perception.segmentation.classical import ClassicalBackend, ClassicalParams
from perception.segmentation.descriptors import N_COLOUR_FEATURES, N_FEATURES, drop_height, region_descriptors
from perception.segmentation.height_cues import HeightCueParams, height_cues, recon_height_cues
from perception.segmentation.masks import fill_unexplained
from perception.segmentation.proposals import RegionProposer, region_labels
from perception.segmentation.result import N_CLASSES, SegmentationResult
from perception.segmentation.terrain_classifier import fit_classifier
from perception.types import Frame, Reconstruction

H, W, F, ALT = 96, 128, 100.0, 20.0


def _nadir() -> tuple[np.ndarray, np.ndarray]:
    """K (3, 3) and T_wc (4, 4) of a camera ALT m above z = 0 looking straight down."""
    K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # x east, y south, z down
    T[2, 3] = ALT
    return K, T


def _depth(box_h: float = 2.0, pit_d: float = 1.0) -> np.ndarray:
    """Flat ground with a box (rows 30-50, cols 40-70) ``box_h`` m tall and a 6x6 px pit."""
    d = np.full((H, W), ALT, np.float32)
    d[30:50, 40:70] = ALT - box_h
    d[70:76, 100:106] = ALT + pit_d
    return d


def test_height_cues_box_pit_and_invalid() -> None:
    K, T = _nadir()
    d = _depth()
    d[0:4, 0:4] = 0  # no depth
    c = height_cues(d, K, T, (H, W), HeightCueParams(ground_window_m=8.0, pit_window_m=2.0, coarse_px=2))
    assert c.above.shape == (H, W) and c.valid.dtype == bool
    assert np.median(c.above[33:47, 43:67]) == pytest.approx(2.0, abs=0.1)
    assert np.median(c.above[5:25, 5:35]) == pytest.approx(0.0, abs=0.05)
    assert np.max(c.below[71:75, 101:105]) == pytest.approx(1.0, abs=0.3)
    assert np.median(c.below[33:47, 43:67]) < 0.05  # a box is not a pit
    assert not c.valid[1, 1] and c.valid[50, 20]
    assert c.above[1, 1] == 0.0
    with pytest.raises(InputError, match="T_wc"):
        height_cues(d, K, T[:3], (H, W))
    with pytest.raises(InputError, match="windows"):
        HeightCueParams(ground_window_m=0.0)


def test_recon_height_cues_needs_metric_registered_frame() -> None:
    K, T = _nadir()
    d = _depth()[None].repeat(2, 0)
    kw = dict(T_wc=T[None].repeat(2, 0), K=K[None].repeat(2, 0), depth=d, depth_conf=np.ones_like(d),
              frame_indices=np.array([5, 6]), registered=np.array([True, False]), backend="t")
    metric = Reconstruction(**kw, metric=True)
    assert recon_height_cues(metric, 5, (48, 64)) is not None
    assert recon_height_cues(metric, 6, (48, 64)) is None  # unregistered
    assert recon_height_cues(metric, 7, (48, 64)) is None  # not in the reconstruction
    assert recon_height_cues(Reconstruction(**kw, metric=False), 5, (48, 64)) is None
    assert recon_height_cues(None, 5, (48, 64)) is None
    low = Reconstruction(**{**kw, "depth_conf": np.full_like(d, 0.2)}, metric=True)
    assert not recon_height_cues(low, 5, (48, 64), min_conf=0.5).valid.any()


def test_descriptors_carry_height_and_drop_height() -> None:
    K, T = _nadir()
    c = height_cues(_depth(), K, T, (H, W), HeightCueParams(ground_window_m=8.0, coarse_px=2))
    img = np.full((H, W, 3), 90, np.uint8)
    lab = np.zeros((H, W), np.int32)
    lab[30:50, 40:70] = 1
    ids, f = region_descriptors(img, lab, c)
    assert ids.tolist() == [0, 1] and f.shape == (2, N_FEATURES)
    g = f[:, N_COLOUR_FEATURES:]
    assert g[1, 0] > 1.5 and g[0, 0] < 0.2  # mean height above ground
    assert g[1, 3] > 0.9 and g[0, 3] < 0.1  # share above 1 m
    assert g[:, -1] == pytest.approx([1.0, 1.0])  # depth everywhere
    _, plain = region_descriptors(img, lab)
    assert np.all(plain[:, N_COLOUR_FEATURES:] == 0)
    assert np.allclose(plain[:, :N_COLOUR_FEATURES], f[:, :N_COLOUR_FEATURES])
    assert np.array_equal(drop_height(f), plain)
    with pytest.raises(InputError, match="height cues"):
        region_descriptors(img[:50], lab[:50], c)


def test_height_separates_same_colour_regions() -> None:
    """A box of the ground's colour is one region by colour, its own region with height."""
    rng = np.random.default_rng(0)
    img = np.clip(rng.normal(100, 3, (H, W, 3)), 0, 255).astype(np.uint8)
    K, T = _nadir()
    c = height_cues(_depth(pit_d=0.0), K, T, (H, W), HeightCueParams(ground_window_m=8.0, coarse_px=2))
    plain = region_labels(img, 100.0, 0.8, 60, 6.0)
    tall = region_labels(img, 100.0, 0.8, 60, 6.0, c.above)
    box = np.zeros((H, W), bool)
    box[32:48, 42:68] = True
    assert len(np.unique(plain[box])) == 1 and plain[box][0] == plain[10, 10]
    mode = np.bincount(tall[box]).argmax()
    assert np.mean(tall[box] == mode) > 0.9 and mode != tall[10, 10]
    with pytest.raises(InputError, match="height map"):
        region_labels(img, 100.0, 0.8, 60, 6.0, c.above[:10])


def test_fill_unexplained_closes_seams_only() -> None:
    lab = np.full((20, 40), -1, np.int32)
    lab[:, :10] = 1
    lab[:, 12:20] = 2  # a 2-px seam at cols 10-11; cols 20.. unexplained
    out = fill_unexplained(lab, 3)
    assert (out[:, 10:12] >= 1).all() and (out[:, 20:23] == 2).all()
    assert (out[:, 24:] == -1).all() and np.array_equal(out[lab >= 0], lab[lab >= 0])
    assert np.array_equal(fill_unexplained(lab, 0), lab)
    assert (fill_unexplained(np.full((4, 4), -1, np.int32), 5) == -1).all()
    with pytest.raises(InputError, match="radius"):
        fill_unexplained(lab, -1)


def test_result_fills_class_maps_not_instance_maps() -> None:
    inst = np.full((1, 10, 10), -1, np.int32)
    inst[0, :, :4] = 0
    inst[0, :, 5:] = 1
    probs = np.zeros((2, N_CLASSES), np.float32)
    probs[0, 3] = probs[1, 7] = 1.0
    args = (inst, np.full_like(inst, -1), probs, np.array([0]), np.zeros(1), np.array([0]), "t")
    plain = SegmentationResult(*args)
    filled = SegmentationResult(*args, class_fill_px=1.5)
    assert (plain.class_map(0)[:, 4] == 0).all()
    assert set(filled.class_map(0)[:, 4].tolist()) <= {3, 7} and (filled.class_map(0)[:, 4] > 0).all()
    assert np.allclose(filled.class_prob_map(0).sum(-1), 1.0)
    assert (filled.instance_maps[0][:, 4] == -1).all()
    with pytest.raises(InputError, match="class_fill_px"):
        SegmentationResult(*args, class_fill_px=-1.0)


def test_backend_uses_metric_reconstruction() -> None:
    """With a metric reconstruction a same-colour box gets its own instance and the classifier,
    trained where only height separates the classes, labels it apart from the ground."""
    rng = np.random.default_rng(1)
    img = np.clip(rng.normal(100, 3, (H, W, 3)), 0, 255).astype(np.uint8)
    _, colour = region_descriptors(img, np.zeros((H, W), np.int32))  # what this image looks like
    labels = np.repeat([3, 9], 100)
    feats = (colour + rng.normal(0, 0.05, (200, N_FEATURES))).astype(np.float32)
    feats[:, N_COLOUR_FEATURES] = np.where(labels == 9, 2.0, 0.0) + rng.normal(0, 0.1, 200)
    feats[:, -1] = 1.0
    clf, rep = fit_classifier(feats, labels, epochs=300, lr=1e-2)
    assert rep.samples == 400  # every sample again without its height cues
    frames = [Frame(i, float(i), img.copy()) for i in range(3)]
    K, T = _nadir()
    d = _depth(pit_d=0.0)[None].repeat(3, 0)
    recon = Reconstruction(T[None].repeat(3, 0), K[None].repeat(3, 0), d, np.ones_like(d), np.arange(3),
                           np.ones(3, bool), "t", metric=True)
    params = ClassicalParams(working_scale=1.0, proposer=RegionProposer(),
                             height=HeightCueParams(ground_window_m=8.0, coarse_px=2))
    be = ClassicalBackend(SegmentationConfig(), params, classifier=clf)
    with_h = be.segment(frames, recon=recon).class_map(1)
    without = be.segment(frames).class_map(1)
    assert np.mean(with_h[34:46, 44:66] == 9) > 0.9 and np.mean(with_h[5:25, 5:30] == 3) > 0.9
    assert len(np.unique(without[5:90, 5:120])) == 1  # by colour alone it is all one region
