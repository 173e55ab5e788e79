"""UGV reachability: passability, inflation, entrance approach, smoothing, turning radius, limits."""

from __future__ import annotations

import numpy as np
import pytest
from zonemaps import make_map

from perception.config import ZoneConfig
from perception.errors import NoSafeZone
from planner.reachability import (
    blocked_cells,
    build_reachability,
    entrance_distance_m,
    passable_cells,
    path_length_m,
    smooth_path,
    turn_radii_m,
)
from planner.zones import rank_zones, select_zones

RES = 0.25


def cell(x: float, y: float) -> tuple[int, int]:
    return int(np.floor(y / RES)), int(np.floor(x / RES))


def river_map(bridge: bool = False):
    """Entrance on the left bank (T 0.7); better ground (T 1.0) beyond a 2 m water channel."""
    T = np.full((80, 120), 0.7)
    cls = np.full((80, 120), 2)
    T[:, 64:] = 1.0
    cls[:, 56:64] = 6
    T[:, 56:64] = 0.0
    if bridge:
        cls[70:78, 56:64] = 1
        T[70:78, 56:64] = 0.9
    return make_map(T, cls)


def test_unreachable_zone_behind_water_is_kept_with_reason():
    tmap = river_map()
    target = np.array([13.0, 10.0, 0.0])
    sel = rank_zones(tmap, target, ZoneConfig(top_k=2, separation_m=2.0, entrance_keepout_m=0.0))
    first = sel.zones[0]
    assert first.xyz[0] > 16.0  # the best-scored zone is across the water
    assert not first.reachable and "no passable path" in first.reason
    assert np.isnan(first.ugv_path_m) and len(first.ugv_path_xy) == 0
    assert sel.selected is not None and sel.selected.reachable and sel.selected.xyz[0] < 14.0
    assert sel.selected.rank > first.rank
    # The far bank lies within entrance_approach_m (5 m) of the entrance, but across water: no goal there.
    assert first.approach_m != first.approach_m  # NaN: no path, no goal
    assert sel.selected.approach_m <= 1.0  # the near bank reaches the entrance itself
    # A bridge makes the far bank reachable, over a path that crosses on the bridge; J counts that
    # detour (the UGV route, not the straight distance), so a near-bank zone now ranks first.
    bridged = rank_zones(river_map(bridge=True), target, ZoneConfig(top_k=3, separation_m=2.0, entrance_keepout_m=0.0))
    far = next(z for z in bridged.zones if z.xyz[0] > 16.0)
    assert far.reachable, far.reason
    crossing = far.ugv_path_xy[(far.ugv_path_xy[:, 0] > 14.0) & (far.ugv_path_xy[:, 0] < 16.0)]
    assert len(crossing) and (crossing[:, 1] > 17.5).all() and (crossing[:, 1] < 19.5).all()
    assert bridged.zones[0].xyz[0] < 14.0 and bridged.zones[0].J > far.J
    straight = np.hypot(*(far.xyz[:2] - target[:2]))
    route = far.ugv_path_m + far.approach_m
    assert route > straight + 1.5
    assert far.J == pytest.approx(0.7 * far.T + 0.3 * (1 - route / 15.0), abs=0.01)  # grid vs smoothed length


def test_inflation_keeps_half_width_from_obstacles():
    tmap = river_map()
    cfg = ZoneConfig(ugv_half_width_m=0.3)
    blocked = blocked_cells(tmap, cfg)
    passable, dist = passable_cells(blocked, RES, cfg)
    assert blocked[:, 56:64].all() and not blocked[:, :56].any()
    # Cells within half-width + half a cell (0.425 m) of the water are impassable, beyond are fine.
    assert not passable[:, 55].any() and passable[:, 54].all()
    assert dist[0, 54] == pytest.approx(0.5) and dist[0, 55] == pytest.approx(0.25)


def test_cost_prefers_high_T():
    # A wall (y 5..10 m) between start and entrance; round its south end is shorter but over T 0.55.
    T = np.full((60, 60), 0.95)
    cls = np.full((60, 60), 2)
    cls[20:40, 30] = 8
    T[20:40, 30] = 0.0
    T[:20, :] = 0.55
    tmap = make_map(T, cls)
    target = np.array([12.5, 7.0, 0.0])
    cfg = ZoneConfig(entrance_approach_m=0.5)
    p = build_reachability(tmap, target, cfg).path_from(*cell(2.5, 7.0))
    assert p.reachable, p.reason
    assert p.xy[:, 1].max() > 10.0 and p.xy[:, 1].min() > 5.0  # north, over good ground
    q = build_reachability(tmap, target, cfg, t_weight=0.0).path_from(*cell(2.5, 7.0))
    assert q.reachable, q.reason
    assert q.xy[:, 1].min() < 5.0 and q.length_m < p.length_m  # without the T term: the short way


def test_slope_limit_makes_band_impassable():
    slope = np.zeros((40, 80))
    slope[:, 40:44] = 25.0
    tmap = make_map(np.full((40, 80), 0.8), slope=slope)
    reach = build_reachability(tmap, np.array([2.0, 5.0, 0.0]), ZoneConfig(ugv_max_slope_deg=20.0))
    p = reach.path_from(*cell(17.0, 5.0))
    assert not p.reachable and "no passable path" in p.reason
    ok = build_reachability(tmap, np.array([2.0, 5.0, 0.0]), ZoneConfig(ugv_max_slope_deg=30.0))
    assert ok.path_from(*cell(17.0, 5.0)).reachable


def test_ugv_drives_only_where_the_map_says_traversable():
    # A band of T 0.4 (known, flat, but below DESIGN.md's traversable T > 0.5) across the way: the
    # default UGV does not cross it (held-out culverts: paths that drove up to such ground, and
    # kept their half-width only from cells below 0.3, ended on gravel impassable in truth); a
    # config that allows T 0.3 does.
    T = np.full((40, 80), 0.8)
    T[:, 40:44] = 0.4
    tmap = make_map(T)
    p = build_reachability(tmap, np.array([2.0, 5.0, 0.0]), ZoneConfig()).path_from(*cell(17.0, 5.0))
    assert not p.reachable and "no passable path" in p.reason
    lax = build_reachability(tmap, np.array([2.0, 5.0, 0.0]), ZoneConfig(ugv_min_T=0.3))
    assert lax.path_from(*cell(17.0, 5.0)).reachable


def test_grade_along_path_is_checked():
    # A 30 deg ramp whose slope layer (wrongly) says flat: the along-path grade still catches it.
    x = (np.arange(80) + 0.5) * RES
    height = np.tile(np.clip(x - 8.0, 0.0, 2.0) * np.tan(np.radians(30.0)), (40, 1))
    tmap = make_map(np.full((40, 80), 0.8), height=height)
    p = build_reachability(tmap, np.array([2.0, 5.0, 0.0]), ZoneConfig()).path_from(*cell(17.0, 5.0))
    assert not p.reachable and "grade" in p.reason and p.max_grade_deg == pytest.approx(30.0, abs=2.0)


def test_path_length_limit():
    tmap = make_map(np.full((40, 200), 0.9))
    target = np.array([2.0, 5.0, 0.0])
    cfg = ZoneConfig(ugv_max_path_m=30.0, r_max_m=40.0)
    p = build_reachability(tmap, target, cfg).path_from(*cell(40.0, 5.0))
    # The path runs from x = 40.125 to the goal cell next to the entrance at x = 2.
    assert not p.reachable and "ugv_max_path_m" in p.reason and p.length_m == pytest.approx(38.0, abs=0.3)
    assert p.approach_m < 0.25
    far = build_reachability(tmap, target, ZoneConfig(ugv_max_path_m=10.0)).path_from(*cell(40.0, 5.0))
    assert not far.reachable and "search window" in far.reason  # beyond any acceptable path
    p2 = build_reachability(tmap, target, ZoneConfig(ugv_max_path_m=60.0)).path_from(*cell(40.0, 5.0))
    assert p2.reachable and p2.length_m == pytest.approx(path_length_m(p2.xy))


def test_entrance_inside_opening_ends_within_approach():
    T = np.full((60, 60), 0.9)
    cls = np.full((60, 60), 2)
    cls[28:34, 28:34] = 10  # a 1.5 m opening; the target is its centre
    T[28:34, 28:34] = 0.0
    tmap = make_map(T, cls)
    target = np.array([7.75, 7.75, 0.0])
    cfg = ZoneConfig(entrance_approach_m=1.0)
    dist = entrance_distance_m(tmap, target[:2])
    assert dist[30, 25] == pytest.approx(0.75)  # measured from the opening's edge cells, not its centre
    p = build_reachability(tmap, target, cfg).path_from(*cell(2.0, 2.0))
    assert p.reachable, p.reason
    end = p.xy[-1]
    assert dist[cell(*end)] <= 1.0
    assert np.hypot(*(end - target[:2])) > 0.75  # it stops outside the opening


def test_entrance_walled_in_is_unreachable_with_reason():
    T = np.full((60, 60), 0.9)
    cls = np.full((60, 60), 2)
    cls[18:42, 18:42] = 8  # a 6 m structure with the opening in its middle
    cls[29:31, 29:31] = 10
    T[18:42, 18:42] = 0.0
    tmap = make_map(T, cls)
    reach = build_reachability(tmap, np.array([7.5, 7.5, 0.0]), ZoneConfig(entrance_approach_m=1.0))
    assert "entrance_approach_m" in reach.reason
    p = reach.path_from(*cell(1.5, 1.5))
    assert not p.reachable and p.reason == reach.reason


def test_turn_radii_of_circle_corner_and_line():
    th = np.linspace(0.0, np.pi, 50)
    circle = np.stack([2.0 * np.cos(th), 2.0 * np.sin(th)], axis=1)
    assert turn_radii_m(circle) == pytest.approx(np.full(48, 2.0), rel=1e-9)
    corner = np.array([[0.0, 0.0], [0.25, 0.0], [0.25, 0.25]])
    assert turn_radii_m(corner)[0] == pytest.approx(np.hypot(0.25, 0.25) / 2.0)  # hypotenuse / 2
    line = np.stack([np.linspace(0, 5, 11), np.zeros(11)], axis=1)
    assert np.isinf(turn_radii_m(line)).all()
    assert turn_radii_m(line[:2]).size == 0


def test_smoothing_pins_ends_and_rounds_corners():
    L = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 3.0]])
    s = smooth_path(L, sigma_m=0.5, ds=0.125)
    assert np.allclose(s[0], L[0]) and np.allclose(s[-1], L[-1])
    raw = turn_radii_m(smooth_path(L, sigma_m=0.0, ds=0.125))
    assert raw.min() < 0.1 < turn_radii_m(s).min()
    line = smooth_path(np.array([[0.0, 0.0], [4.0, 2.0]]), sigma_m=0.5, ds=0.1)
    d = line - line[0]
    assert np.allclose(d[:, 0] * 2.0 - d[:, 1] * 4.0, 0.0, atol=1e-9)  # stays on the straight line


def test_turning_radius_check_rejects_tight_path():
    # Going round the end of a wall forces a U-turn: fine for a 0.3 m radius, not for a 3 m one.
    T = np.full((60, 60), 0.9)
    cls = np.full((60, 60), 2)
    cls[:45, 29:31] = 8
    T[:45, 29:31] = 0.0
    tmap = make_map(T, cls)
    target = np.array([5.5, 1.5, 0.0])
    start = cell(9.5, 1.5)
    cfg = ZoneConfig(ugv_min_turn_radius_m=0.3, entrance_approach_m=1.0)  # no goal just beyond the wall
    ok = build_reachability(tmap, target, cfg).path_from(*start)
    assert ok.reachable, ok.reason
    assert ok.min_turn_radius_m >= 0.3
    tight = build_reachability(tmap, target, cfg.model_copy(update={"ugv_min_turn_radius_m": 3.0})).path_from(*start)
    assert not tight.reachable and "turn radius" in tight.reason
    assert tight.min_turn_radius_m == pytest.approx(ok.min_turn_radius_m)


def test_picking_continues_past_top_k_until_a_reachable_zone():
    sel = rank_zones(river_map(), np.array([13.0, 10.0, 0.0]), ZoneConfig(top_k=1, separation_m=2.0))
    assert len(sel.zones) == 2
    assert not sel.zones[0].reachable and sel.zones[0].xyz[0] > 16.0
    assert sel.selected is sel.zones[1] and sel.selected.reachable and sel.selected.rank == 2
    assert sel.zones[0].J >= sel.zones[1].J


def riprap_map():
    """A 1 m culvert mouth (class 10) ringed by riprap (rock, class 5) out to 3 m from its centre, on soil."""
    T = np.full((80, 80), 0.9)
    cls = np.full((80, 80), 2)
    xc = (np.arange(80) + 0.5) * RES
    r = np.hypot(xc[None, :] - 10.0, xc[:, None] - 10.0)
    cls[r < 3.0] = 5
    cls[r < 0.5] = 10
    T[r < 3.0] = 0.0
    return make_map(T, cls)


def test_riprap_mouth_is_approached_within_the_approach_distance():
    tmap = riprap_map()
    target = np.array([10.0, 10.0, 0.0])
    sel = select_zones(tmap, target, ZoneConfig())  # entrance_approach_m 5 m by default
    z = sel.selected
    assert z is not None and z.reachable, sel.reason
    assert sel.entrance_approach_m == 5.0
    # The path ends on the first passable ring: riprap to 3 m from the centre (2.5 m from the
    # mouth's edge), plus the 0.3 m half-width and half a cell of inflation.
    end = z.ugv_path_xy[-1]
    gap = entrance_distance_m(tmap, target[:2])[cell(*end)]
    assert 2.5 + 0.3 < gap < 2.5 + 0.3 + 0.6 and z.approach_m == pytest.approx(gap)
    assert tmap.T[cell(*end)] > 0.5


def test_nearest_goal_is_preferred():
    # Passable ground right at the mouth (south side) and 4 m out (north): a zone to the east drives
    # round to the near side, since the detour is short and each metre of gap left counts
    # APPROACH_COST_PER_M times a metre of ideal ground; a zone far north stops at the rock's edge.
    T = np.full((80, 80), 0.9)
    cls = np.full((80, 80), 2)
    xc = (np.arange(80) + 0.5) * RES
    r = np.hypot(xc[None, :] - 10.0, xc[:, None] - 10.0)
    north = xc[:, None] > 10.0
    cls[(r < 4.0) & north] = 5
    cls[r < 0.5] = 10
    T[cls != 2] = 0.0
    tmap = make_map(T, cls)
    reach = build_reachability(tmap, np.array([10.0, 10.0, 0.0]), ZoneConfig())
    p = reach.path_from(*cell(10.0, 5.5))  # south of the mouth
    assert p.reachable and p.approach_m < 1.2
    q = reach.path_from(*cell(14.6, 9.0))  # east, just south of the rock half-disc
    assert q.reachable and q.approach_m < 1.2, q.approach_m
    f = reach.path_from(*cell(10.0, 18.0))  # far north: going round costs more than the gap saved
    assert f.reachable and 3.5 + 0.3 < f.approach_m < 3.5 + 0.3 + 0.6, f.approach_m
    # Route length in J covers the drive and the gap left.
    rows, cols = np.array([cell(14.6, 9.0)[0]]), np.array([cell(14.6, 9.0)[1]])
    assert reach.route_length_m(rows, cols)[0] == pytest.approx(q.length_m + q.approach_m, rel=0.1)


def test_no_ground_within_the_approach_distance_names_the_distance_found():
    tmap = riprap_map()
    with pytest.raises(NoSafeZone, match=r"entrance_approach_m 2\.00 m .*nearest 2\.9\d m"):
        select_zones(tmap, np.array([10.0, 10.0, 0.0]), ZoneConfig(entrance_approach_m=2.0))
