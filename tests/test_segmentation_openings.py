"""Openings from evidence: a recess or a slope beside a dark cluster is an entrance; a dark patch
on flat ground, on a roof or among vehicle points is not."""

import numpy as np
import pytest

from perception.errors import InputError
from perception.segmentation.openings import OpeningParams, best_opening, evidence_report, judge_openings
from perception.types import SemanticCloud

GRASS, STRUCT, VEHICLE, OPENING = 3, 8, 9, 10


def _ground(half: float = 8.0, step: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    g = np.arange(-half, half, step)
    x, y = np.meshgrid(g, g)
    return np.column_stack([x.ravel(), y.ravel()]), np.zeros(x.size)


def _cloud(xy: np.ndarray, z: np.ndarray, cls: np.ndarray, p_open: float = 0.8) -> SemanticCloud:
    prob = np.zeros((len(z), 11), np.float32)
    prob[np.arange(len(z)), cls] = 1.0
    prob[cls == OPENING, OPENING] = p_open
    return SemanticCloud(np.column_stack([xy, z]).astype(np.float64), cls.astype(np.uint8),
                         np.zeros(len(z), np.int32), np.ones(len(z), np.float32), prob)


def _square(xy: np.ndarray, cx: float, cy: float, half: float) -> np.ndarray:
    return (np.abs(xy[:, 0] - cx) <= half) & (np.abs(xy[:, 1] - cy) <= half)


def test_a_grated_shaft_below_the_ground_is_credible_and_located() -> None:
    xy, z = _ground()
    cls = np.full(len(z), GRASS)
    shaft = _square(xy, 1.0, -2.0, 0.6)
    z[shaft], cls[shaft] = -0.7, OPENING
    found, judged = best_opening(_cloud(xy, z, cls), max_points=2000)
    assert found is not None and len(judged) == 1
    assert np.hypot(*(found.target.xyz[:2] - [1.0, -2.0])) < 0.3
    assert found.recess_m == pytest.approx(0.7, abs=0.05) and found.enclosure == 1.0
    assert found.confidence == pytest.approx(0.8, abs=1e-4)  # full geometric score: appearance alone
    assert evidence_report(found)["verdict"] == "credible"


def test_a_culvert_mouth_recessed_into_an_embankment_is_credible() -> None:
    xy, z = _ground()
    cls = np.full(len(z), GRASS)
    z[:] = np.clip(xy[:, 1] + 0.5, 0, None) * 0.6  # the embankment rises north of y = -0.5
    wings = (np.abs(xy[:, 0]) < 1.3) & (xy[:, 1] > -0.5) & (xy[:, 1] < 3.0)
    z[wings], cls[wings] = np.maximum(z[wings], 1.5), STRUCT
    mouth = (np.abs(xy[:, 0]) < 0.8) & (xy[:, 1] > -0.5) & (xy[:, 1] < 2.5)
    z[mouth], cls[mouth] = -0.1, OPENING  # the pipe's floor, cut into the slope between the wing walls
    found, _ = best_opening(_cloud(xy, z, cls), max_points=4000)
    assert found is not None and found.enclosure >= 0.6 and found.relief_m > 1.0
    assert abs(found.target.xyz[0]) < 0.3


def test_a_shadow_at_the_foot_of_a_wall_is_not_an_opening() -> None:
    xy, z = _ground()
    cls = np.full(len(z), GRASS)
    building = xy[:, 1] > 0.6
    z[building], cls[building] = 4.0, STRUCT
    shadow = (np.abs(xy[:, 0]) < 1.0) & (xy[:, 1] > -0.4) & (xy[:, 1] <= 0.6)
    cls[shadow] = OPENING
    found, judged = best_opening(_cloud(xy, z, cls), max_points=4000)
    assert found is None and judged[0].enclosure <= 0.5 and "not a void" in judged[0].verdict


def test_a_dark_patch_on_flat_ground_is_not_an_opening() -> None:
    xy, z = _ground()
    cls = np.full(len(z), GRASS)
    cls[_square(xy, 0.0, 0.0, 0.6)] = OPENING
    found, judged = best_opening(_cloud(xy, z, cls), max_points=2000)
    assert found is None
    assert "not a void" in judged[0].verdict


def test_an_opening_on_a_roof_top_is_rejected() -> None:
    xy, z = _ground()
    cls = np.full(len(z), GRASS)
    roof = _square(xy, 0.0, 0.0, 5.0)
    z[roof], cls[roof] = 4.0, STRUCT
    vent = _square(xy, 0.0, 0.0, 0.5)
    z[vent], cls[vent] = 3.6, OPENING  # a roof vent, recessed into the roof
    found, judged = best_opening(_cloud(xy, z, cls), max_points=2000)
    assert found is None
    assert "above the local ground" in judged[0].verdict


def test_a_dark_windscreen_among_vehicle_points_is_rejected() -> None:
    xy, z = _ground()
    cls = np.full(len(z), GRASS)
    car = (np.abs(xy[:, 0]) <= 2.3) & (np.abs(xy[:, 1]) <= 1.0)
    z[car], cls[car] = 1.4, VEHICLE
    glass = _square(xy, 1.0, 0.0, 0.5)
    z[glass], cls[glass] = 1.1, OPENING
    found, judged = best_opening(_cloud(xy, z, cls), max_points=2000)
    assert found is None and "vehicle" in judged[0].verdict


def test_the_credible_opening_wins_over_a_more_confident_flat_one() -> None:
    xy, z = _ground()
    cls = np.full(len(z), GRASS)
    cls[_square(xy, -4.0, 4.0, 0.5)] = OPENING  # flat, rejected
    shaft = _square(xy, 4.0, -4.0, 0.5)
    z[shaft], cls[shaft] = -0.6, OPENING
    judged = judge_openings(_cloud(xy, z, cls, p_open=0.9), max_points=2000)
    assert [e.credible for e in judged] == [True, False]
    assert judged[0].target.xyz[0] > 3


def test_no_opening_points_gives_nothing_and_bad_params_are_refused() -> None:
    xy, z = _ground(3.0)
    assert best_opening(_cloud(xy, z, np.full(len(z), GRASS)), 100) == (None, [])
    with pytest.raises(InputError):
        OpeningParams(ring_m=(2.0, 1.0))


def test_the_pipeline_targets_only_a_credible_opening_and_keep_the_override_first() -> None:
    from mission.pipeline import _targets

    xy, z = _ground()
    cls = np.full(len(z), GRASS)
    cls[_square(xy, 0.0, 0.0, 0.6)] = OPENING  # a dark patch on flat ground: no evidence of a void
    cloud = _cloud(xy, z, cls)
    targets, candidates = _targets(cloud, None, None, 2000)
    assert targets == [] and len(candidates) == 1 and "not a void" in candidates[0]["verdict"]
    targets, _ = _targets(cloud, (1.0, 2.0, 0.0), None, 2000)
    assert [t["method"] for t in targets] == ["override"]
    shaft = _square(xy, 0.0, 0.0, 0.6)
    z[shaft] = -0.7
    targets, _ = _targets(_cloud(xy, z, cls), (1.0, 2.0, 0.0), None, 2000)
    assert [t["method"] for t in targets] == ["override", "medoid"]
    assert targets[1]["confidence"] == pytest.approx(0.8, abs=1e-4)
    assert targets[1]["evidence"]["verdict"] == "credible"


def test_a_dark_mouth_face_in_a_slope_is_credible_without_enclosure() -> None:
    xy, z = _ground()
    cls = np.full(len(z), GRASS)
    z[:] = np.clip(xy[:, 1], 0, None) * 0.8  # an embankment rising north of y = 0
    face = (np.abs(xy[:, 0]) < 0.8) & (xy[:, 1] > -0.5) & (xy[:, 1] < 1.5)
    cls[face] = OPENING  # the dark mouth seen down the slope: it spans 1.2 m of height
    found, _ = best_opening(_cloud(xy, z, cls), max_points=4000)
    assert found is not None and found.face_m >= 0.8 and found.enclosure < 0.6


def test_a_long_dark_ditch_is_a_strip_not_an_entrance() -> None:
    xy, z = _ground()
    cls = np.full(len(z), GRASS)
    ditch = (np.abs(xy[:, 0]) <= 5.0) & (np.abs(xy[:, 1]) <= 0.5)
    z[ditch], cls[ditch] = -0.5, OPENING  # water in a ditch, taken for an opening by the classifier
    found, judged = best_opening(_cloud(xy, z, cls), max_points=2000)
    assert found is None and "a strip" in judged[0].verdict
    shaft = _square(xy, 0.0, 0.0, 0.8)  # the same depth, compact: a shaft
    z2, cls2 = np.zeros(len(z)), np.full(len(z), GRASS)
    z2[shaft], cls2[shaft] = -0.5, OPENING
    found, _ = best_opening(_cloud(xy, z2, cls2), max_points=2000)
    assert found is not None


def test_a_shaft_the_stereo_smoothed_into_a_bowl_is_judged_on_its_floor() -> None:
    """Plane-sweep depth smooths a 1.4 m shaft towards its rim (the matching window straddles it):
    its points form a bowl 0.6 m deep at the centre, 0.05 m at the edge.  The void is the bowl's low
    part (its 25th percentile: 0.33 m down); its median point (0.21 m down) would call it flat ground."""
    xy, z = _ground()
    cls = np.full(len(z), GRASS)
    r = np.hypot(xy[:, 0] - 1.0, xy[:, 1] + 2.0)
    bowl = r <= 0.75
    z[bowl], cls[bowl] = -0.05 - 0.55 * (1.0 - r[bowl] / 0.75), OPENING
    found, judged = best_opening(_cloud(xy, z, cls), max_points=2000)
    assert found is not None, judged[0].verdict
    assert found.recess_m > 0.3 and found.enclosure == 1.0
    median, judged = best_opening(_cloud(xy, z, cls), 2000, OpeningParams(floor_percentile=50.0))
    assert median is None and "not a void" in judged[0].verdict
