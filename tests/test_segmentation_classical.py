"""Classical backend: flow propagation, id stability under camera motion, classifier, registry."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from perception.config import SegmentationConfig
from perception.errors import ConfigError, InputError
from perception.segmentation.classical import ClassicalBackend, ClassicalParams
from perception.segmentation.descriptors import N_FEATURES, region_descriptors
from perception.segmentation.flow import ChainedFlowPropagator, FlowPropagator
from perception.segmentation.proposals import RegionProposer
from perception.segmentation.registry import segment
from perception.segmentation.result import N_CLASSES
from perception.segmentation.terrain_classifier import DEFAULT_WEIGHTS, fit_classifier, load_classifier
from perception.types import Frame


def _canvas(h: int = 160, w: int = 260, seed: int = 0) -> np.ndarray:
    """Piecewise-coloured textured scene: blobs of distinct colours plus fine noise."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.float32)
    img[:] = (60, 140, 60)
    for _ in range(9):
        cy, cx, r = rng.integers(0, h), rng.integers(0, w), rng.integers(12, 30)
        cv2.circle(img, (int(cx), int(cy)), int(r), tuple(float(v) for v in rng.integers(20, 235, 3)), -1)
    img += rng.normal(0, 6, img.shape)
    return np.clip(cv2.GaussianBlur(img, (3, 3), 0), 0, 255).astype(np.uint8)


def _frames(canvas: np.ndarray, n: int, step: int, h: int = 96, w: int = 128) -> list[Frame]:
    return [Frame(i, float(i), np.ascontiguousarray(canvas[20:20 + h, 10 + i * step:10 + i * step + w])) for i in range(n)]


@pytest.fixture(scope="module")
def tiny_classifier():
    rng = np.random.default_rng(0)
    feats = rng.normal(size=(300, N_FEATURES)).astype(np.float32)
    labels = np.repeat([1, 3, 5], 100)
    feats[:, :4] += labels[:, None] * 4.0
    clf, _ = fit_classifier(feats, labels, epochs=400, lr=1e-2)
    return clf


def test_flow_propagation_follows_a_shift() -> None:
    img = _canvas()[:96, :128]
    shifted = np.roll(img, 4, axis=1)
    lab = np.tile((np.arange(128) // 16).astype(np.int32), (96, 1))[None].repeat(2, 0)
    for prop in (FlowPropagator(), ChainedFlowPropagator()):
        out = prop.propagate(img, shifted, lab)
        inner = out[0][10:-10, 20:-20]
        expect = np.roll(lab[0], 4, axis=1)[10:-10, 20:-20]
        assert np.mean(inner == expect) > 0.97
        assert (out[0][:, :2] == -1).all()  # content that entered from the left is unexplained
    with pytest.raises(InputError, match="preset"):
        FlowPropagator("slowest")


def test_ids_stable_under_camera_motion(tiny_classifier) -> None:
    canvas = _canvas()
    frames = _frames(canvas, 8, 3)
    be = ClassicalBackend(SegmentationConfig(keyframe_delta=0.2),
                          ClassicalParams(working_scale=1.0, proposer=RegionProposer(scale=200, min_size=40)),
                          classifier=tiny_classifier)
    res = be.segment(frames)
    assert res.instance_maps.shape == (8, 96, 128) and res.instance_maps.dtype == np.int32
    assert res.keyframes[0] == 0 and len(res.keyframes) < 8
    # the crop moves 3 px right per frame, so canvas content at column c of frame 0 is at
    # column c - 3t in frame t: its id should not change
    for t in range(1, 8):
        a = res.instance_maps[0][:, 30:90]
        b = res.instance_maps[t][:, 30 - 3 * t:90 - 3 * t]
        valid = (a >= 0) & (b >= 0)
        assert valid.mean() > 0.9
        assert np.mean(a[valid] == b[valid]) > 0.95, t
    probs = res.class_prob_map(3)
    assert probs.shape == (96, 128, N_CLASSES)
    assert np.allclose(probs.sum(-1), 1.0, atol=1e-5)
    assert res.class_maps().shape == (8, 96, 128)


def test_working_resolution_is_bounded_whatever_the_frame_size(tiny_classifier) -> None:
    p = ClassicalParams()
    assert p.scale_for(480, 640) == 0.5  # 320 x 240: the working scale itself
    assert p.scale_for(960, 1280) == pytest.approx(0.25)  # capped at max_working_px
    assert p.scale_for(3000, 4000) * 4000 == pytest.approx(320)
    frames = _frames(_canvas(), 3, 3)
    be = ClassicalBackend(SegmentationConfig(), ClassicalParams(working_scale=1.0, max_working_px=48 * 64,
                                                                proposer=RegionProposer(scale=200, min_size=20)),
                          classifier=tiny_classifier)
    res = be.segment(frames)
    assert res.instance_maps.shape == (3, 48, 64) and res.class_maps().shape == (3, 48, 64)
    with pytest.raises(InputError, match="max_working_px"):
        ClassicalParams(max_working_px=10)


def test_backend_rejects_mixed_sizes(tiny_classifier) -> None:
    be = ClassicalBackend(SegmentationConfig(), classifier=tiny_classifier)
    frames = [Frame(0, 0.0, np.zeros((32, 32, 3), np.uint8)), Frame(1, 1.0, np.zeros((32, 40, 3), np.uint8))]
    with pytest.raises(InputError, match="first frame"):
        be.segment(frames)
    with pytest.raises(InputError, match="no frames"):
        be.segment([])


def test_all_unknown_uniform_frames_are_safe(tiny_classifier) -> None:
    """A featureless sequence gives one instance covering everything, probabilities summing to 1."""
    frames = [Frame(i, float(i), np.full((32, 48, 3), 128, np.uint8)) for i in range(3)]
    res = ClassicalBackend(SegmentationConfig(), ClassicalParams(working_scale=1.0),
                           classifier=tiny_classifier).segment(frames)
    assert res.n_instances >= 1
    assert np.isfinite(res.instance_class_prob).all()
    assert np.allclose(res.instance_class_prob.sum(1), 1.0, atol=1e-5)


def test_registry_unknown_backend_and_lazy_sam() -> None:
    with pytest.raises(ConfigError, match="unknown"):
        segment([Frame(0, 0.0, np.zeros((8, 8, 3), np.uint8))], SegmentationConfig(backend="nope"))
    with pytest.raises(InputError, match="no frames"):
        segment([], SegmentationConfig())


def test_descriptors_shape_and_values() -> None:
    img = np.zeros((20, 20, 3), np.uint8)
    img[:, 10:] = 255
    lab = np.zeros((20, 20), np.int32)
    lab[:, 10:] = 4
    lab[0, 0] = -1
    ids, f = region_descriptors(img, lab)
    assert ids.tolist() == [0, 4] and f.shape == (2, N_FEATURES)
    assert f[0, 0] == pytest.approx(0.0, abs=1e-3) and f[1, 0] == pytest.approx(100.0, abs=0.5)  # Lab L
    with pytest.raises(InputError, match="does not match"):
        region_descriptors(img, lab[:10])


def test_classifier_learns_save_load_roundtrip(tmp_path: Path, tiny_classifier) -> None:
    rng = np.random.default_rng(1)
    feats = rng.normal(size=(30, N_FEATURES)).astype(np.float32)
    labels = np.repeat([1, 3, 5], 10)
    feats[:, :4] += labels[:, None] * 4.0
    p = tiny_classifier.predict_proba(feats)
    assert p.shape == (30, N_CLASSES) and np.mean(p.argmax(1) == labels) > 0.9
    path = tiny_classifier.save(tmp_path / "m.pt", {"note": "test"})
    again = load_classifier(path)
    assert np.allclose(again.predict_proba(feats), p, atol=1e-6)
    (tmp_path / "bad.pt").write_bytes(b"not a model")
    with pytest.raises(InputError, match="unreadable"):
        load_classifier(tmp_path / "bad.pt")
    torch.save({"format": "other"}, tmp_path / "other.pt")
    with pytest.raises(InputError, match="not a dropzone"):
        load_classifier(tmp_path / "other.pt")
    with pytest.raises(InputError, match="missing"):
        load_classifier(tmp_path / "none.pt")
    with pytest.raises(InputError, match="no labelled regions"):
        fit_classifier(np.zeros((0, N_FEATURES), np.float32), np.zeros(0, np.int64))


def test_shipped_weights_load_and_are_small() -> None:
    assert DEFAULT_WEIGHTS.is_file() and DEFAULT_WEIGHTS.stat().st_size < 2_000_000
    clf = load_classifier()
    img = np.random.default_rng(0).integers(0, 255, (40, 60, 3), dtype=np.uint8)
    lab = np.zeros((40, 60), np.int32)
    lab[:, 30:] = 5
    ids, p, counts = clf.classify_regions(img, lab)
    assert ids.tolist() == [0, 5] and counts.tolist() == [1200, 1200]
    assert p.shape == (2, N_CLASSES) and np.allclose(p.sum(1), 1, atol=1e-5)
