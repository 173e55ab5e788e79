"""Segmentation metrics: IoU/mIoU, id consistency, keyframe ratio, entrance error."""

from __future__ import annotations

import numpy as np
import pytest

from perception.errors import InputError
from perception.eval_segmentation import (
    entrance_error_m,
    id_consistency,
    keyframe_ratio,
    mean_iou,
    oracle_instance_classes,
    per_class_iou,
    region_ids,
)


def test_iou_counts_and_ignores_unknown_truth() -> None:
    truth = np.array([[1, 1, 2, 2], [0, 0, 2, 2]])
    pred = np.array([[1, 2, 2, 2], [5, 5, 2, 2]])
    iou = per_class_iou(pred, truth)
    assert iou == {1: pytest.approx(0.5), 2: pytest.approx(4 / 5)}  # class 5 absent from truth: not averaged
    assert mean_iou(pred, truth) == pytest.approx(0.65)
    assert mean_iou(pred, np.zeros_like(truth)) is None
    with pytest.raises(InputError, match="prediction"):
        per_class_iou(pred[:1], truth)


def test_oracle_instance_classes_bound_a_classifier_by_the_partition() -> None:
    # two frames; instance 0 spans grass (3 px) and soil (1 px), instance 1 is paved, -1 is no instance
    truth = np.array([[[3, 3, 2, 1]], [[3, 0, 1, 1]]])
    inst = np.array([[[0, 0, 0, 1]], [[0, 0, 1, -1]]])
    got = oracle_instance_classes(inst, truth)
    assert got.tolist() == [[[3, 3, 3, 1]], [[3, 3, 1, 0]]]
    # the soil pixel inside the grass instance is lost whatever the classifier says
    assert mean_iou(got, truth) == pytest.approx((3 / 4 + 0.0 + 2 / 3) / 3)
    with pytest.raises(InputError):
        oracle_instance_classes(inst[:1], truth)


def test_id_consistency_stable_vs_switching() -> None:
    n, h, w = 4, 2, 6
    regions = np.zeros((n, h, w), np.int64)
    regions[:, :, 3:] = 1
    cells = np.broadcast_to(np.arange(h * w).reshape(h, w), (n, h, w)).copy()
    stable = np.zeros((n, h, w), np.int64)
    stable[:, :, 3:] = 7
    assert id_consistency(stable, regions, cells) == 1.0
    switching = stable.copy()
    switching[2:, :, 3:] = 8  # region 1 changes id half way
    assert id_consistency(switching, regions, cells) == 0.5
    # not-yet-discovered pixels (-1) are not a switch
    late = stable.copy()
    late[0] = -1
    assert id_consistency(late, regions, cells) == 1.0
    assert id_consistency(stable, regions, np.full_like(cells, -1)) is None
    with pytest.raises(InputError, match="shapes"):
        id_consistency(stable[:2], regions, cells)


def test_region_ids_track_world_cells_across_frames() -> None:
    # a camera 10 m above a 2-class ground looking down (z forward = world -z), moving +x by 1 m
    h, w, f = 8, 8, 8.0
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
    T = np.repeat(np.diag([1.0, -1.0, -1.0, 1.0])[None], 2, 0)
    T[:, 2, 3] = 10.0
    T[1, 0, 3] = 1.0
    grid = np.zeros((40, 40), np.uint8)
    grid[:, :20] = 3
    grid[:, 20:] = 1  # x >= 0 is paved
    x0 = y0 = -10.0
    depth = np.full((2, h, w), 10.0)
    labels = np.zeros((2, h, w), np.uint8)
    for k in range(2):
        u = np.arange(w)
        x = (u - K[0, 2]) / f * 10.0 + T[k, 0, 3]
        labels[k] = np.where(x >= 0, 1, 3)[None, :]
    reg, cell = region_ids(labels, depth, np.repeat(K[None], 2, 0), T, grid, x0, y0, 0.5, stride=1, cell_m=0.5)
    assert (reg >= 0).all()
    assert len(np.unique(reg)) == 2
    # a world cell seen in both frames appears 0.8 px further left in frame 1: same cell id
    common = np.intersect1d(cell[0], cell[1])
    assert len(common) > 0


def test_keyframe_ratio_and_entrance_error() -> None:
    assert keyframe_ratio(10, 40) == 0.25
    assert keyframe_ratio(0, 0) is None
    with pytest.raises(InputError, match="keyframes"):
        keyframe_ratio(5, 4)
    assert entrance_error_m(np.array([3.0, 4.0, 0.0]), np.zeros(3)) == pytest.approx(5.0)
    assert entrance_error_m(None, np.zeros(3)) is None
    with pytest.raises(InputError, match="finite"):
        entrance_error_m(np.array([np.nan, 0, 0]), np.zeros(3))
