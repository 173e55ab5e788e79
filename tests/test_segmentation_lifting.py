"""Lifting to a semantic cloud (overlap labels, confidence), targets (medoid vs centroid)."""

from __future__ import annotations

import numpy as np
import pytest

from perception.errors import InputError
from perception.segmentation.lifting import COMPOSITE_BASE, composite_id, lift_segmentation, split_composite
from perception.segmentation.result import N_CLASSES, SegmentationResult
from perception.segmentation.targets import (
    OPENING,
    entrance_target,
    find_targets,
    representative_point,
    targets_report,
)
from perception.types import Reconstruction, SemanticCloud


def _recon(depth: np.ndarray, conf: np.ndarray, metric: bool = True) -> Reconstruction:
    n, h, w = depth.shape
    K = np.repeat(np.array([[10.0, 0, (w - 1) / 2], [0, 10.0, (h - 1) / 2], [0, 0, 1]])[None], n, 0)
    T = np.repeat(np.eye(4)[None], n, 0)
    return Reconstruction(T, K, depth, conf, np.arange(n), np.ones(n, bool), "test", metric)


def _seg(prim: np.ndarray, sec: np.ndarray, probs: np.ndarray) -> SegmentationResult:
    n = len(prim)
    return SegmentationResult(prim.astype(np.int32), sec.astype(np.int32), probs.astype(np.float32),
                              np.array([0]), np.zeros(n), np.arange(n), "test")


def _probs() -> np.ndarray:
    p = np.zeros((2, N_CLASSES), np.float32)
    p[0, 3] = 1.0  # instance 0: grass
    p[1, 10] = 0.8  # instance 1: opening, some mass on rock
    p[1, 5] = 0.2
    return p


def test_overlap_pixels_get_composite_label_and_mean_probabilities() -> None:
    h, w = 4, 6
    prim = np.full((1, h, w), -1)
    sec = np.full((1, h, w), -1)
    prim[0, :, :4] = 0
    prim[0, :, 4:] = 1
    sec[0, :, 2:4] = 1  # columns 2-3 covered by both
    depth = np.full((1, h, w), 5.0, np.float32)
    conf = np.full((1, h, w), 0.8, np.float32)
    conf[0, 0, 0] = 0.2
    lifted = lift_segmentation(_recon(depth, conf), _seg(prim, sec, _probs()), voxel_m=0.01, stride=1)
    c = lifted.cloud
    assert len(c) == h * w and lifted.points_in == h * w
    comp = composite_id(np.array([0]), np.array([1]))[0]
    u = np.round((c.xyz[:, 0] / 5.0) * 10 + (w - 1) / 2).astype(int)  # back to the pixel column
    assert (c.instance_id[u < 2] == 0).all() and (c.instance_id[u >= 4] == 1).all()
    both = (u >= 2) & (u < 4)
    assert (c.instance_id[both] == comp).all() and comp >= COMPOSITE_BASE
    assert np.allclose(c.class_prob[both], 0.5 * (_probs()[0] + _probs()[1]))  # both hypotheses keep scores
    assert np.allclose(c.class_prob[u < 2, 3], 1.0)
    a, b = split_composite(np.array([comp]))
    assert (a[0], b[0]) == (0, 1)
    # confidence is the depth confidence
    assert np.isclose(c.confidence.min(), 0.2) and np.isclose(np.median(c.confidence), 0.8)


def test_uncovered_pixels_are_unknown_and_voxels_bound_points() -> None:
    h, w = 10, 10
    prim = np.full((3, h, w), -1)
    prim[:, :5] = 0
    depth = np.full((3, h, w), 5.0, np.float32)
    lifted = lift_segmentation(_recon(depth, np.ones_like(depth)), _seg(prim, np.full_like(prim, -1), _probs()),
                               voxel_m=1.0, stride=1)
    c = lifted.cloud
    assert lifted.points_in == 300 and len(c) < 300  # three identical frames collapse into the same voxels
    assert set(np.unique(c.instance_id).tolist()) <= {-1, 0}
    assert (c.class_id[c.instance_id == -1] == 0).all()


def test_maps_at_another_resolution_than_depth_label_the_pixels_they_cover() -> None:
    # depth 8 x 12 (as a reconstruction keeps it), maps 4 x 6 (the segmentation's working size)
    prim = np.full((1, 4, 6), 0)
    prim[0, :, 3:] = 1
    depth = np.full((1, 8, 12), 5.0, np.float32)
    lifted = lift_segmentation(_recon(depth, np.ones_like(depth)), _seg(prim, np.full_like(prim, -1), _probs()),
                               voxel_m=0.01, stride=1)
    c = lifted.cloud
    assert len(c) == 96
    u = np.round((c.xyz[:, 0] / 5.0) * 10 + 11 / 2).astype(int)  # depth pixel column
    assert (c.instance_id[u < 6] == 0).all() and (c.instance_id[u >= 6] == 1).all()


def test_default_stride_bounds_points_per_frame() -> None:
    prim = np.zeros((2, 6, 8))
    depth = np.full((2, 60, 80), 5.0, np.float32)
    seg = _seg(prim, np.full_like(prim, -1), _probs())
    lifted = lift_segmentation(_recon(depth, np.ones_like(depth)), seg, voxel_m=0.001, max_points_per_frame=1200)
    assert lifted.points_in == 2 * 30 * 40  # stride 2: 1200 points per frame
    assert lift_segmentation(_recon(depth, np.ones_like(depth)), seg, voxel_m=0.001).points_in == 2 * 60 * 80


def test_voxel_budget_coarsens_exactly() -> None:
    # 20 x 20 pixels 0.5 m apart at depth 5 (f = 10): 400 voxels of 0.5 m, but a budget of 150
    prim = np.zeros((1, 20, 20))
    depth = np.full((1, 20, 20), 5.0, np.float32)
    seg = _seg(prim, np.full_like(prim, -1), _probs())
    lifted = lift_segmentation(_recon(depth, np.ones_like(depth)), seg, voxel_m=0.5, stride=1, max_voxels=150)
    assert lifted.voxel_m == 1.0 and len(lifted.cloud) == 100 and lifted.points_in == 400
    # each 1 m voxel holds two pixel columns at x = -4.75 + 0.5 k: their mean is on the half metre
    assert sorted(set(np.round(lifted.cloud.xyz[:, 0], 6).tolist())) == [k + 0.5 for k in range(-5, 5)]
    assert (lifted.cloud.instance_id == 0).all() and np.allclose(lifted.cloud.class_prob[:, 3], 1.0)
    assert lift_segmentation(_recon(depth, np.ones_like(depth)), seg, voxel_m=0.5, stride=1).voxel_m == 0.5


def test_lifting_bad_input() -> None:
    depth = np.ones((1, 4, 4), np.float32)
    seg = _seg(np.zeros((1, 4, 4)), np.full((1, 4, 4), -1), _probs())
    with pytest.raises(InputError, match="not metric"):
        lift_segmentation(_recon(depth, depth, metric=False), seg, 0.1)
    with pytest.raises(InputError, match="no registered"):
        lift_segmentation(_recon(np.zeros_like(depth), depth), seg, 0.1)
    with pytest.raises(InputError, match="aspect"):
        lift_segmentation(_recon(np.ones((1, 4, 8), np.float32), np.ones((1, 4, 8), np.float32)), seg, 0.1)
    with pytest.raises(InputError, match="class probabilities"):
        _seg(np.full((1, 4, 4), 5), np.full((1, 4, 4), -1), _probs())


def test_medoid_exact_below_limit_centroid_above() -> None:
    rng = np.random.default_rng(0)
    pts = np.vstack([rng.normal(0, 0.1, (50, 3)), [[10.0, 0, 0]]])  # one far outlier
    med, how = representative_point(pts, max_points=100)
    assert how == "medoid"
    assert any(np.array_equal(med, p) for p in pts)  # a member of the set
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2).sum(1)
    assert np.array_equal(med, pts[np.argmin(d)])
    cen, how2 = representative_point(pts, max_points=10)
    assert how2 == "centroid" and np.allclose(cen, pts.mean(0))
    assert np.linalg.norm(cen) > np.linalg.norm(med)  # the centroid is pulled by the outlier
    with pytest.raises(InputError, match="N>0"):
        representative_point(np.zeros((0, 3)), 10)


def _cloud(xyz: np.ndarray, cls: np.ndarray, inst: np.ndarray, prob: np.ndarray) -> SemanticCloud:
    n = len(xyz)
    return SemanticCloud(xyz, cls.astype(np.uint8), inst.astype(np.int32), np.ones(n, np.float32),
                         prob.astype(np.float32))


def test_targets_per_class_instance_and_entrance_cluster() -> None:
    rng = np.random.default_rng(1)
    grass = rng.normal([0, 0, 0], 0.3, (40, 3))
    mouth_a = rng.normal([5, 5, 0], 0.1, (15, 3))  # one entrance split across two instances
    mouth_b = rng.normal([5.3, 5, 0], 0.1, (10, 3))
    speck = np.array([[20.0, 20, 0], [20.1, 20, 0]])  # a tiny far opening false positive
    xyz = np.vstack([grass, mouth_a, mouth_b, speck])
    cls = np.r_[np.full(40, 3), np.full(27, OPENING)]
    inst = np.r_[np.zeros(40), np.ones(15), np.full(10, 2), np.full(2, 3)]
    prob = np.zeros((len(xyz), N_CLASSES))
    prob[cls == 3, 3] = 0.9
    prob[cls == OPENING, OPENING] = 0.7
    cloud = _cloud(xyz, cls, inst, prob)
    targets = find_targets(cloud, max_points=1000)
    assert [(t.class_id, t.instance_id) for t in targets] == [(3, 0), (OPENING, 1), (OPENING, 2), (OPENING, 3)]
    assert targets[0].confidence == pytest.approx(0.9) and targets[0].method == "medoid"
    ent = entrance_target(cloud, max_points=1000)
    assert ent is not None and ent.n_points == 25 and ent.instance_id == 1
    assert np.linalg.norm(ent.xyz[:2] - [5.1, 5.0]) < 0.3
    rep = targets_report(targets)
    assert set(rep[0]) == {"class", "instance", "xyz", "confidence", "method"}
    assert rep[1]["class"] == OPENING and len(rep[1]["xyz"]) == 3
    big = find_targets(cloud, max_points=5)
    assert all(t.method == "centroid" for t in big if t.n_points > 5)


def test_no_opening_and_all_unknown_cloud() -> None:
    xyz = np.zeros((5, 3))
    cloud = _cloud(xyz, np.zeros(5), np.full(5, -1), np.zeros((5, N_CLASSES)))
    assert find_targets(cloud, 100) == []
    assert entrance_target(cloud, 100) is None
    with pytest.raises(InputError, match="max_points"):
        find_targets(cloud, 0)


def test_voxel_accumulator_merging_in_batches_changes_nothing(monkeypatch):
    from perception.segmentation.lifting import _VoxelAccumulator

    rng = np.random.default_rng(5)
    chunks = []
    for _ in range(4):
        n = 500
        prob = rng.dirichlet(np.ones(11), n)
        chunks.append((rng.uniform(0, 2, (n, 3)), rng.uniform(0, 1, n), prob, rng.integers(-1, 4, n)))
    once = _VoxelAccumulator(0.25)
    for c in chunks:
        once.add(*c)
    monkeypatch.setattr(_VoxelAccumulator, "MERGE_EVERY_POINTS", 1)  # merge after every chunk
    each = _VoxelAccumulator(0.25)
    for c in chunks:
        each.add(*c)
    a, b = once.cloud(), each.cloud()
    np.testing.assert_allclose(a.xyz, b.xyz)
    np.testing.assert_array_equal(a.instance_id, b.instance_id)
    np.testing.assert_allclose(a.class_prob, b.class_prob, atol=1e-6)


def test_voxel_budget_coarsens_height_before_ground() -> None:
    # two layers 0.3 m apart over a 20 x 20 grid of 0.25 m cells: 800 voxels of 0.25 m, budget 500.
    # Merging the layers (0.5 m high voxels) fits; growing the ground edge would leave map cells empty.
    from perception.segmentation.lifting import _VoxelAccumulator

    g = (np.arange(20) + 0.5) * 0.25
    x, y = np.meshgrid(g, g)
    xyz = np.concatenate([np.column_stack([x.ravel(), y.ravel(), np.full(400, z)]) for z in (0.05, 0.35)])
    prob = np.tile(np.eye(N_CLASSES)[3], (800, 1))
    acc = _VoxelAccumulator(0.25, max_voxels=500)
    acc.add(xyz, np.ones(800), prob, np.zeros(800, np.int64))
    cloud = acc.cloud()
    assert (acc.voxel_m, acc.voxel_z_m) == (0.25, 0.5) and len(cloud) == 400
    assert np.allclose(cloud.xyz[:, 2], 0.2)  # each voxel the mean of its two layers
    assert len(np.unique(np.floor(cloud.xyz[:, :2] / 0.25), axis=0)) == 400  # every ground cell still held
