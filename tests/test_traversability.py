"""Tests of the BEV grid and traversability layers (paper eqs. 8–16) on hand-made grids."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.reference_traversability import reference_layers  # noqa: E402
from perception.bev import GridWindow, grid_cloud, window_of_points  # noqa: E402
from perception.config import TraversabilityConfig, ZoneConfig  # noqa: E402
from perception.errors import InputError  # noqa: E402
from perception.maps_io import MAP_LAYERS, load_maps_npz, save_maps_npz  # noqa: E402
from perception.render_maps import UNKNOWN_RGB, render_layer, render_layer_png, render_traversability_pngs  # noqa: E402
from perception.traversability import (  # noqa: E402
    geometry_verdict,
    ramp_down,
    ramp_up,
    smallest_eigenvector_sym3,
    traversability_from_grid,
    traversability_map,
    with_alpha,
)
from perception.types import SemanticCloud  # noqa: E402

RES = 0.25


def cfg(**kw: object) -> TraversabilityConfig:
    return TraversabilityConfig(d_res=RES, **kw)


def grid_points_at_centres(rows: int, cols: int, z_fn, cls: int = 1, x0: float = 0.0, y0: float = 0.0):
    """One point at each cell centre of a (rows, cols) grid with height z_fn(x, y)."""
    jj, ii = np.meshgrid(np.arange(cols), np.arange(rows))
    x = x0 + (jj.ravel() + 0.5) * RES
    y = y0 + (ii.ravel() + 0.5) * RES
    xyz = np.c_[x, y, z_fn(x, y)]
    return xyz, np.full(len(xyz), cls, dtype=np.uint8)


# --- gridding (eqs. 8-10) ---------------------------------------------------------------------

def test_grid_count_mean_height_vote_and_confidence():
    # Cell (row 0, col 1) gets three points, cell (row 2, col 0) one; rows run along +y.
    xyz = np.array([[0.30, 0.10, 1.0], [0.40, 0.20, 2.0], [0.45, 0.05, 6.0], [0.10, 0.60, -1.0]])
    cls = np.array([3, 5, 3, 7])
    conf = np.array([0.2, 0.4, 0.9, 1.0])
    g = grid_cloud((xyz, cls, conf), RES, window=(0.0, 0.0, 3, 2))
    assert g.shape == (3, 2)
    assert g.count.tolist() == [[0, 3], [0, 0], [1, 0]]
    assert g.height[0, 1] == pytest.approx(3.0)  # eq. 10
    assert g.height[2, 0] == pytest.approx(-1.0)
    assert np.isnan(g.height[0, 0])
    assert g.class_id[0, 1] == 3 and g.class_id[2, 0] == 7  # eq. 8, majority vote
    assert g.conf[0, 1] == pytest.approx(0.5)  # eq. 9
    assert g.known.sum() == 2


def test_vote_tie_goes_to_lower_class_and_outside_points_dropped():
    xyz = np.array([[0.1, 0.1, 0.0], [0.1, 0.1, 0.0], [5.0, 5.0, 9.0]])
    g = grid_cloud((xyz, np.array([6, 2, 1])), RES, window=(0.0, 0.0, 1, 1))
    assert g.class_id[0, 0] == 2
    assert g.count[0, 0] == 2 and g.height[0, 0] == 0.0


def test_window_of_points_snaps_origin_and_covers_extent():
    xy = np.array([[0.3, -0.6], [2.05, 1.0]])
    w = window_of_points(xy, RES)
    assert (w.x0, w.y0) == (pytest.approx(0.25), pytest.approx(-0.75))
    assert w.cols == 8 and w.rows == 8  # x 0.25..2.25, y -0.75..1.25
    g = grid_cloud((np.c_[xy, [0.0, 0.0]], np.array([1, 1])), RES)
    assert g.count.sum() == 2 and g.count[0, 0] == 1 and g.count[-1, -1] == 1


def test_semantic_cloud_input_matches_tuple_input():
    rng = np.random.default_rng(3)
    xyz = np.c_[rng.uniform(0, 3, (500, 2)), rng.normal(0, 0.05, 500)]
    cls = rng.integers(0, 11, 500).astype(np.uint8)
    conf = rng.uniform(0, 1, 500).astype(np.float32)
    cloud = SemanticCloud(xyz, cls, np.full(500, -1, dtype=np.int32), conf)
    a = traversability_map(cloud, cfg())
    b = traversability_map((xyz, cls, conf), cfg())
    for key, value in a.layers().items():
        np.testing.assert_allclose(value, b.layers()[key], atol=1e-7, err_msg=key)


# --- bad input -----------------------------------------------------------------------------------

@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nan_or_inf_points_rejected_with_index(bad):
    xyz = np.zeros((4, 3))
    xyz[2, 1] = bad
    with pytest.raises(InputError, match="index 2"):
        traversability_map((xyz, np.ones(4, dtype=int)), cfg())


def test_nan_semantic_cloud_rejected():
    xyz = np.zeros((2, 3))
    xyz[0, 2] = np.nan
    with pytest.raises(InputError, match="NaN"):
        SemanticCloud(xyz, np.ones(2, np.uint8), np.zeros(2, np.int32), np.ones(2, np.float32))


@pytest.mark.parametrize(
    "cls, conf, match",
    [
        (np.array([1, 11]), None, "class id 11"),
        (np.array([1, -1]), None, "class id -1"),
        (np.array([1.0, 2.0]), None, "integers"),
        (np.array([1, 2]), np.array([0.5, 1.5]), "confidence 1.5"),
        (np.array([1, 2, 3]), None, r"shape \(2,\)"),
    ],
)
def test_bad_classes_confidences_and_shapes_rejected(cls, conf, match):
    xyz = np.zeros((2, 3))
    src = (xyz, cls) if conf is None else (xyz, cls, conf)
    with pytest.raises(InputError, match=match):
        traversability_map(src, cfg())


def test_empty_cloud_needs_a_window_and_bad_window_rejected():
    empty = (np.zeros((0, 3)), np.zeros(0, dtype=int))
    with pytest.raises(InputError, match="empty"):
        traversability_map(empty, cfg())
    m = traversability_map(empty, cfg(), window=(0.0, 0.0, 2, 3))
    assert m.shape == (2, 3) and not m.known.any() and not m.T.any()
    with pytest.raises(InputError, match="grid size"):
        GridWindow(0.0, 0.0, RES, 0, 3)


def test_weights_must_sum_to_one():
    with pytest.raises(ValidationError, match="must be 1"):
        TraversabilityConfig(w_s=0.5, w_r=0.3, w_c=0.3)


# --- slope (eq. 11) ------------------------------------------------------------------------------

@pytest.mark.parametrize("ax, ay", [(0.0, 0.0), (np.tan(np.radians(20.0)), 0.0), (0.2, -0.3), (1.5, 0.7)])
def test_tilted_plane_gives_its_slope_everywhere(ax, ay):
    xyz, cls = grid_points_at_centres(12, 15, lambda x, y: 3.0 + ax * x + ay * y)
    m = traversability_map((xyz, cls), cfg())
    expected = np.degrees(np.arctan(np.hypot(ax, ay)))
    assert m.known.all()
    np.testing.assert_allclose(m.slope, expected, atol=1e-7)  # edges too: truncated windows
    t_slope = np.clip((25.0 - expected) / 15.0, 0, 1)
    steep = expected > 25.0  # every cell a hazard: clearance 0 everywhere, else nothing occupied
    np.testing.assert_array_equal(m.clearance, np.zeros(m.shape) if steep else np.full(m.shape, np.inf))
    t_rough = float(ramp_down(m.roughness[6, 7], 0.03, 0.1))
    score = 0.4 * t_slope + 0.3 * t_rough + (0.0 if steep else 0.3)
    certified = expected <= 15.0  # certify_slope_deg
    # too steep: vetoed, S kept only as a ranking score below 0.5
    assert m.T_geo[6, 7] == pytest.approx(0.5 * (1.0 + score) if certified else 0.25 * score)


def test_plane_with_hole_ignores_empty_cells():
    # A flat plane at 10 m with a 3x3 hole: empty cells must not pull neighbours towards height 0.
    xyz, cls = grid_points_at_centres(11, 11, lambda x, y: np.full_like(x, 10.0))
    hole = (np.abs(xyz[:, 0] - 1.375) < 0.3) & (np.abs(xyz[:, 1] - 1.375) < 0.3)
    m = traversability_map((xyz[~hole], cls[~hole]), cfg(), window=(0.0, 0.0, 11, 11))
    assert (~m.known).sum() == 9 and not m.known[4:7, 4:7].any()
    k = m.known
    np.testing.assert_allclose(m.slope[k], 0.0, atol=1e-9)
    np.testing.assert_allclose(m.roughness[k], 0.0, atol=1e-9)
    assert np.isinf(m.clearance).all()
    np.testing.assert_allclose(m.T_geo[k], 1.0)
    # Empty cells: unknown, zero scores, NaN geometry.
    u = ~k
    assert not m.T[u].any() and not m.T_geo[u].any() and not m.T_sem[u].any() and not m.conf[u].any()
    assert np.isnan(m.height[u]).all() and np.isnan(m.slope[u]).all() and (m.class_id[u] == 0).all()


def test_collinear_neighbourhood_has_no_slope():
    xyz, cls = grid_points_at_centres(1, 8, lambda x, y: 0.1 * x)
    m = traversability_map((xyz, cls), cfg(), window=(0.0, 0.0, 1, 8))
    assert np.isnan(m.slope).all()
    # no plane, so geometry certifies nothing: vetoed (T_slope = 0 alone would have left 0.3 + ...);
    # the rest of S only ranks them, at uncertified_max x S
    assert not geometry_verdict(m).any()
    np.testing.assert_allclose(m.T_geo, 0.25 * (0.3 * ramp_down(m.roughness, 0.03, 0.1) + 0.3))


def test_smallest_eigenvector_matches_lapack():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(2000, 3, 3))
    A = a @ np.transpose(a, (0, 2, 1))
    v = smallest_eigenvector_sym3(A[:, 0, 0], A[:, 0, 1], A[:, 0, 2], A[:, 1, 1], A[:, 1, 2], A[:, 2, 2])
    w, vecs = np.linalg.eigh(A)
    ok = (w[:, 1] - w[:, 0]) > 1e-3 * w[:, 2]  # well-separated eigenvalues only
    dots = np.abs(np.einsum("mi,mi->m", v, vecs[:, :, 0]))
    np.testing.assert_allclose(dots[ok], 1.0, atol=1e-8)
    v_id = smallest_eigenvector_sym3(*(np.array([x]) for x in (2.0, 0.0, 0.0, 2.0, 0.0, 2.0)))
    np.testing.assert_allclose(v_id, [[0.0, 0.0, 1.0]])


# --- roughness (eqs. 12-13), step hazard and clearance (eq. 14) ----------------------------------

def test_step_gives_roughness_and_clearance():
    # Columns 0..9 at 0 m, 10..19 at 0.5 m (> step_m = 0.25): the two edge columns are hazards.
    rows, cols = 9, 20
    xyz, cls = grid_points_at_centres(rows, cols, lambda x, y: np.where(x >= 10 * RES, 0.5, 0.0))
    m = traversability_map((xyz, cls), cfg())
    r = 4  # k' = 9
    for j in range(cols):
        lo, hi = max(0, j - r), min(cols - 1, j + r)
        p = (np.arange(lo, hi + 1) >= 10).mean()  # share of high columns in the window
        np.testing.assert_allclose(m.roughness[4, j], 0.5 * np.sqrt(p * (1 - p)), atol=1e-9, err_msg=f"col {j}")
    assert m.roughness[4, 0] == 0.0 and m.roughness[4, 19] == 0.0
    # Clearance: distance to the nearest edge column (9 or 10), in metres.
    expected = RES * np.minimum(np.abs(np.arange(cols) - 9), np.abs(np.arange(cols) - 10))
    np.testing.assert_allclose(m.clearance, np.broadcast_to(expected, (rows, cols)))
    t_clear = np.clip((expected - 0.5) / 1.0, 0, 1)
    t_slope = ramp_down(m.slope[4], 10.0, 25.0)
    t_rough = ramp_down(m.roughness[4], 0.03, 0.10)
    certified = expected >= 0.5  # d_hard_m from the step's hazard columns
    score = 0.4 * t_slope + 0.3 * t_rough + 0.3 * t_clear
    np.testing.assert_allclose(m.T_geo[4], np.where(certified, 0.5 * (1 + score), 0.25 * score))
    assert not geometry_verdict(m)[4, 8:12].any() and m.T_geo[4, 0] > m.T_geo[4, 5] > 0.5


def test_small_step_is_no_hazard():
    xyz, cls = grid_points_at_centres(9, 20, lambda x, y: np.where(x >= 10 * RES, 0.1, 0.0))
    m = traversability_map((xyz, cls), cfg(k=3))
    assert np.isinf(m.clearance).all()


def test_obstacle_class_cell_sets_clearance_by_euclidean_distance():
    xyz, cls = grid_points_at_centres(9, 11, lambda x, y: np.zeros_like(x))
    rock = (np.abs(xyz[:, 0] - (3.5 * RES)) < 1e-9) & (np.abs(xyz[:, 1] - (6.5 * RES)) < 1e-9)
    cls[rock] = 5
    m = traversability_map((xyz, cls), cfg())
    ii, jj = np.mgrid[0:9, 0:11]
    np.testing.assert_allclose(m.clearance, RES * np.hypot(ii - 6, jj - 3))
    assert m.T_sem[6, 3] == 0.0 and m.T_sem[0, 0] == 1.0  # τ(rock) = 0, τ(paved) = 1


def test_ramps_and_fusion():
    v = np.array([np.nan, 0.0, 10.0, 17.5, 25.0, 40.0])
    np.testing.assert_allclose(ramp_down(v, 10.0, 25.0), [0.0, 1.0, 1.0, 0.5, 0.0, 0.0])
    d = np.array([np.nan, 0.0, 0.5, 1.0, 1.5, np.inf])
    np.testing.assert_allclose(ramp_up(d, 0.5, 1.5), [0.0, 0.0, 0.0, 0.5, 1.0, 1.0])
    rng = np.random.default_rng(5)
    xyz = np.c_[rng.uniform(0, 4, (3000, 2)), rng.normal(0, 0.04, 3000)]
    cls = rng.choice([1, 2, 3, 5], 3000)
    conf = rng.uniform(0.3, 1.0, 3000)
    c = cfg(alpha=0.3)
    m = traversability_map((xyz, cls, conf), c)
    tau = np.array([c.tau[i] for i in range(11)])
    np.testing.assert_allclose(m.T_sem[m.known], tau[m.class_id[m.known]])
    np.testing.assert_allclose(m.T, np.where(m.known, m.T_geo * m.T_sem ** 0.7 * m.conf, 0.0))
    assert (m.T <= m.T_geo * m.conf + 1e-12).all()  # semantics never lifts T above geometry
    np.testing.assert_allclose(with_alpha(m, 0.3), m.T)
    np.testing.assert_allclose(with_alpha(m, 1.0), m.T_geo * m.conf)
    assert ((m.T >= 0) & (m.T <= 1)).all()


def test_single_cell_cloud():
    xyz = np.array([[1.01, 2.02, 5.0], [1.1, 2.1, 7.0], [1.2, 2.2, 6.0]])
    m = traversability_map((xyz, np.array([2, 2, 3]), np.array([0.9, 0.6, 0.6])), cfg())
    assert m.shape == (1, 1) and m.known[0, 0] and m.count[0, 0] == 3
    assert (m.x0, m.y0) == (1.0, 2.0)
    assert m.height[0, 0] == pytest.approx(6.0) and m.class_id[0, 0] == 2 and m.conf[0, 0] == pytest.approx(0.7)
    assert np.isnan(m.slope[0, 0]) and m.roughness[0, 0] == 0.0 and np.isinf(m.clearance[0, 0])
    assert not geometry_verdict(m)[0, 0]  # no plane: geometry certifies nothing; S = 0.3 + 0.3 ranks it
    assert m.T_geo[0, 0] == pytest.approx(0.25 * 0.6) and m.T[0, 0] == pytest.approx(0.15 * np.sqrt(0.8) * 0.7)


# --- fast == per-cell reference ---------------------------------------------------------------------

def _random_scene(seed: int, n: int, size_m: float):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, size_m, (n, 2))
    z = 40.0 + 0.25 * xy[:, 0] + 0.2 * np.sin(2 * xy[:, 1]) + 0.4 * (xy[:, 0] > size_m / 2) + rng.normal(0, 0.03, n)
    cls = rng.choice(np.arange(11), n, p=[0.02, 0.3, 0.2, 0.3, 0.04, 0.04, 0.02, 0.02, 0.02, 0.02, 0.02])
    conf = rng.uniform(0, 1, n)
    keep = ~((np.abs(xy[:, 0] - size_m / 3) < 0.6) & (np.abs(xy[:, 1] - size_m / 3) < 0.4))
    keep &= rng.uniform(size=n) > 0.05
    return np.c_[xy, z][keep], cls[keep], conf[keep]


@pytest.mark.parametrize(
    "seed, n, kw",
    [
        (0, 4000, {}),
        (1, 1500, {"k": 3, "k_prime": 5, "alpha": 0.8, "step_m": 0.15}),
        (2, 600, {"k": 7, "k_prime": 7, "alpha": 0.0, "d_hard_m": 0.0}),
    ],
)
def test_fast_equals_per_cell_reference(seed, n, kw):
    xyz, cls, conf = _random_scene(seed, n, 5.0)
    c = cfg(**kw)
    m = traversability_map((xyz, cls, conf), c)
    rows, cols = m.shape
    ref = reference_layers(xyz, cls, conf, m.x0, m.y0, rows, cols, c)
    assert set(ref) == set(m.layers())
    assert (~m.known).any() and np.isfinite(m.clearance).any()
    for key, value in m.layers().items():
        a, b = np.asarray(value, dtype=float), np.asarray(ref[key], dtype=float)
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b), err_msg=f"{key}: NaN mask")
        np.testing.assert_allclose(a, b, atol=1e-6, rtol=0, err_msg=key)


# --- maps.npz and PNGs --------------------------------------------------------------------------------

def test_maps_npz_round_trip_and_layout(tmp_path):
    xyz, cls, conf = _random_scene(4, 2000, 4.0)
    m = traversability_map((xyz, cls, conf), cfg())
    path = save_maps_npz(m, tmp_path / "out" / "maps.npz")
    assert sorted(p.name for p in path.parent.iterdir()) == ["maps.npz"]  # no temp file left
    with np.load(path) as d:
        assert set(d.files) == {*MAP_LAYERS, "x0", "y0", "res"}
        assert float(d["res"]) == RES
    back = load_maps_npz(path)
    assert (back.x0, back.y0, back.res) == (m.x0, m.y0, m.res)
    for key, value in m.layers().items():
        np.testing.assert_array_equal(back.layers()[key], value, err_msg=key)


def test_load_maps_npz_rejects_missing_layer(tmp_path):
    np.savez(tmp_path / "maps.npz", T=np.zeros((2, 2)), x0=0.0, y0=0.0, res=1.0)
    with pytest.raises(InputError, match="lacks"):
        load_maps_npz(tmp_path / "maps.npz")
    with pytest.raises(InputError, match="cannot read"):
        load_maps_npz(tmp_path / "nope.npz")


def test_render_layer_png_greys_unknown_cells_and_has_colour_bar(tmp_path):
    a = np.array([[0.0, 1.0], [0.5, 0.2]])
    known = np.array([[True, True], [False, True]])
    path = render_layer_png(a, tmp_path / "T.png", "T", 0.0, 1.0, known)
    img = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    direct = render_layer(a, "T", 0.0, 1.0, known)
    np.testing.assert_array_equal(img, direct)
    top, pad, cell = 36, 12, 200  # 2x2 grid scaled to 400 px; north (row 1) is drawn on top
    assert tuple(img[top + cell // 2, pad + cell // 2]) == UNKNOWN_RGB  # row 1, col 0 unknown
    low = img[top + cell + cell // 2, pad + cell // 2]  # row 0, col 0: T = 0 -> red
    high = img[top + cell + cell // 2, pad + cell + cell // 2]  # row 0, col 1: T = 1 -> green
    assert low[0] > low[1] and high[1] > high[0]
    bar = img[top:top + 2 * cell, pad + 2 * cell + 6]
    assert bar[0, 1] > bar[0, 0] and bar[-1, 0] > bar[-1, 1]  # colour bar: green at top, red at bottom
    with pytest.raises(InputError, match="vmax > vmin"):
        render_layer(a, "T", 1.0, 1.0)


def test_render_traversability_pngs(tmp_path):
    xyz, cls, conf = _random_scene(6, 1000, 3.0)
    paths = render_traversability_pngs(traversability_map((xyz, cls, conf), cfg()), tmp_path)
    assert sorted(paths) == ["T", "T_geo", "T_sem"]
    for p in paths.values():
        assert cv2.imread(str(p)) is not None


# --- geometric veto (issue 18): semantics can never make rough or stepped ground selectable ---------

def _grid(height: np.ndarray, cls: np.ndarray, conf: float | np.ndarray = 1.0):
    from perception.bev import BevGrid

    shape = height.shape
    return BevGrid(0.0, 0.0, RES, np.ones(shape, np.int64), height.astype(np.float64), cls.astype(np.uint8),
                   np.broadcast_to(np.asarray(conf, np.float64), shape).copy())


def _paper_blend_T(m, c):
    """What eq. 16 (α T_geo + (1 − α) τ) p_conf with the paper's weighted T_geo gave on this map."""
    S = (c.w_s * ramp_down(m.slope, c.s_soft_deg, c.s_hard_deg) + c.w_r * ramp_down(m.roughness, c.sigma_soft_m, c.sigma_hard_m)
         + c.w_c * np.nan_to_num(np.clip((m.clearance - c.d_hard_m) / (c.d_soft_m - c.d_hard_m), 0, 1), nan=1.0))
    return (c.alpha * S + (1 - c.alpha) * m.T_sem) * m.conf


def test_riprap_labelled_grass_is_vetoed_and_no_zone_lands_on_it():
    """The riprap case: ±0.12 m rocks (no step > step_m, PCA slope ~0) that semantics calls grass."""
    from planner.zones import rank_zones, zone_candidates

    rows, cols = 60, 80
    h = np.zeros((rows, cols))
    cls = np.ones((rows, cols))  # paved
    rip = np.zeros((rows, cols), bool)
    rip[:, 40:] = True
    ii, jj = np.mgrid[0:rows, 0:cols]
    h[rip] = np.where((ii + jj)[rip] % 2 == 0, 0.12, -0.12)
    cls[rip] = 3  # the classifier's mistake: grass, τ = 0.9
    c = cfg()
    m = traversability_from_grid(_grid(h, cls), c)
    assert (np.nanmax(m.slope[rip]) < 5.0) and (np.nanmax(np.abs(np.diff(h[:, 40:], axis=1))) <= c.step_m)
    assert (_paper_blend_T(m, c)[:, 42:] >= 0.6).all()  # the old fusion made the riprap a candidate
    assert not geometry_verdict(m)[rip].any() and (m.T[rip] < ZoneConfig().ugv_min_T).all()
    assert (m.T[:, :38] > 0.6).all()  # the paved side stays selectable
    target = np.array([10.5, 7.5, 0.0])  # on the riprap's edge: the nearest zones would be on it
    zc = ZoneConfig()
    cands = zone_candidates(m, target[:2], zc)
    assert len(cands) and (cands.x <= 40 * RES - zc.footprint_radius_m).all()
    sel = rank_zones(m, target, zc)
    assert sel.selected is not None and sel.selected.xyz[0] < 40 * RES - zc.footprint_radius_m


def test_lawn_to_pavement_step_and_low_confidence_are_vetoed():
    """A 0.65 m lawn-to-pavement step smeared into a 23° ramp (slope < s_hard, no step > step_m)."""
    rows, cols = 30, 60
    x = (np.arange(cols) + 0.5) * RES
    ramp = np.clip((x - 7.0) / 1.5, 0, 1) * 0.65
    h = np.broadcast_to(ramp, (rows, cols)).copy()
    cls = np.where(x[None, :] < 7.75, 3, 1) * np.ones((rows, 1))
    c = cfg()
    m = traversability_from_grid(_grid(h, cls), c)
    on_ramp = (x > 7.25) & (x < 8.25)
    assert np.nanmax(m.slope[:, on_ramp]) < c.s_hard_deg and np.nanmax(np.abs(np.diff(ramp))) < c.step_m
    assert (_paper_blend_T(m, c)[5:-5, on_ramp] >= 0.6).any()  # eq. 16 would have let it through
    assert not geometry_verdict(m)[:, on_ramp].any() and (m.T[:, on_ramp] < ZoneConfig().ugv_min_T).all()
    # low-confidence depth certifies nothing, whatever the class
    low = traversability_from_grid(_grid(np.zeros((20, 20)), np.ones((20, 20)), conf=0.3), c)
    assert not geometry_verdict(low).any() and (low.T < ZoneConfig().ugv_min_T).all()


def test_semantics_never_lifts_T_above_geometry():
    xyz, cls, conf = _random_scene(3, 3000, 5.0)
    for alpha in (0.0, 0.5, 0.9):
        m = traversability_map((xyz, cls, conf), cfg(alpha=alpha))
        assert (m.T <= m.T_geo * m.conf + 1e-12).all()
        assert ((m.T > 0.5) <= (m.T_geo > 0.5)).all()


def test_zone_hook_refuses_footprints_geometry_does_not_certify():
    """Whatever fills T (another fusion, a loaded map), planner.zones keeps geometry's veto."""
    from dataclasses import replace

    from zonemaps import make_map

    from perception.config import ZoneConfig
    from planner.zones import zone_candidates

    m = make_map(np.full((40, 40), 0.95))
    assert len(zone_candidates(m, np.array([5.0, 5.0]), ZoneConfig()))
    T_geo = m.T_geo.copy()
    T_geo[:, :] = 0.3  # geometry says no
    T_geo[:, 30:] = 0.9
    c = zone_candidates(replace(m, T_geo=T_geo), np.array([5.0, 5.0]), ZoneConfig())
    assert len(c) and (c.x >= 30 * RES + 0.6).all()


def test_classifier_confidence_flows_into_p_conf_and_blocks_uncertain_cells():
    """A flat grass field the classifier is unsure of (40 % water) cannot pass T_th; one that is
    sure (or unsure only between crossable classes) keeps geometry's T; certification ignores it."""
    rng = np.random.default_rng(8)
    n = 4000
    xyz = np.c_[rng.uniform(0, 5, (n, 2)), rng.normal(0, 0.005, n)]
    cls = np.full(n, 3, np.uint8)
    depth_conf = np.full(n, 0.95, np.float32)
    ids = np.full(n, -1, np.int32)
    sure, unsure, safe_mix = (np.zeros((n, 11), np.float32) for _ in range(3))
    sure[:, 3] = 1.0
    unsure[:, 3], unsure[:, 6] = 0.6, 0.4
    safe_mix[:, 3], safe_mix[:, 1] = 0.5, 0.5
    c = cfg()
    t_th = ZoneConfig().T_th
    plain = traversability_map((xyz, cls, depth_conf), c)
    maps = {k: traversability_map(SemanticCloud(xyz, cls, ids, depth_conf, p), c)
            for k, p in (("sure", sure), ("unsure", unsure), ("mix", safe_mix))}
    inner = plain.known & (plain.T_geo > 0.5)
    assert inner.sum() > 100 and (plain.T[inner] >= t_th).mean() > 0.9
    for k in ("sure", "mix"):
        np.testing.assert_allclose(maps[k].T, plain.T, atol=1e-6)
    u = maps["unsure"]
    np.testing.assert_allclose(u.T_geo, plain.T_geo)  # geometry's verdict is untouched
    np.testing.assert_allclose(u.conf[inner], 0.95 * 0.6, atol=1e-6)
    assert (u.T[inner] < t_th).all()
    with pytest.raises(InputError, match="class_prob"):
        traversability_map(SemanticCloud(xyz, cls, ids, depth_conf, sure[:, :5]), c)


def test_uncertified_cells_are_ranked_by_S_below_the_veto_and_stay_impassable():
    """Paving, then sparse 0.15 m rocks, then a ±0.12 m checkerboard (no step > step_m anywhere):
    geometry certifies neither rocks nor checkerboard, which keep S as a ranking score (the
    smoother rock field above the checkerboard) below 0.5 and below ugv_min_T."""
    from planner.reachability import blocked_cells
    from planner.zones import zone_candidates

    rows, cols = 40, 60
    ii, jj = np.mgrid[0:rows, 0:cols]
    h = np.zeros((rows, cols))
    rock = (jj >= 30) & (jj < 45) & (ii % 3 == 0) & (jj % 3 == 0)
    h[rock] = 0.15  # bump 0.13 > max_bump_m
    h[:, 45:] = np.where((ii + jj)[:, 45:] % 2 == 0, 0.12, -0.12)  # bump 0.11, roughness 0.12
    conf = np.where(jj < 15, 0.25, 1.0)  # half the depth confidence certification needs
    c = cfg()
    m = traversability_from_grid(_grid(h, np.ones((rows, cols)), conf), c)
    verdict = geometry_verdict(m)
    assert verdict[10:30, 18:26].all() and not verdict[rock].any() and not verdict[:, 46:].any()
    assert not verdict[:, :15].any()
    assert (m.T_geo[~verdict] <= c.uncertified_max).all() and (m.T_geo[rock] > 0).all()
    assert m.T_geo[rock & (ii > 5) & (ii < 35)].min() > m.T_geo[5:35, 47:58].max()  # S orders the rejected
    # low depth confidence scales the ranking score: half the certification level, half the score
    flat = traversability_from_grid(_grid(np.zeros((rows, cols)), np.ones((rows, cols)), 1.0), c)
    np.testing.assert_allclose(m.T_geo[20, 5], 0.5 * c.uncertified_max * (2 * flat.T_geo[20, 5] - 1))
    zc = ZoneConfig()
    assert c.uncertified_max < zc.ugv_min_T
    assert blocked_cells(m, zc)[~verdict].all()  # the UGV never drives where geometry said no
    cands = zone_candidates(m, np.array([9.0, 5.0]), zc)
    assert len(cands) and verdict[cands.rows, cands.cols].all() and (cands.x < 30 * RES).all()
    # uncertified_max = 0 is the hard veto of old
    hard = traversability_from_grid(_grid(h, np.ones((rows, cols)), conf), cfg(uncertified_max=0.0))
    assert (hard.T_geo[~verdict] == 0).all() and np.array_equal(geometry_verdict(hard), verdict)
