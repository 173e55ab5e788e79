"""Single-target and DDTO landing trajectories, re-checked numerically outside the solver."""

from types import SimpleNamespace

import numpy as np
import pytest

from perception.config import PlannerConfig
from perception.errors import InputError, PlanInfeasible
from perception.types import Zone
from planner.ddto import CLIMB_OUT_SHARE, COST_FLOOR, DDTOPlanner
from planner.infeasible import LimitInfeasible
from planner.trajectory_problem import Limits, SolverSettings, TrajectoryProblem

G = 9.80665
CFG = PlannerConfig(N=15, dt_s=2.0)
START = np.array([0.0, 0.0, 25.0])


def _hill_grid():
    """16 m Gaussian hill at x≈30 on flat ground; a strip of unknown cells far away."""
    res = 1.0
    x0, y0 = -80.0, -80.0
    xs = x0 + (np.arange(160) + 0.5) * res
    ys = y0 + (np.arange(160) + 0.5) * res
    X, Y = np.meshgrid(xs, ys)
    height = 16.0 * np.exp(-((X - 30.0) ** 2 + Y**2) / (2 * 6.0**2))
    known = np.ones_like(height, bool)
    known[:3, :3] = False
    return SimpleNamespace(x0=x0, y0=y0, res=res, height=height, known=known)


def _terrain_fn(grid):
    def h(xy):
        i = np.floor((xy[..., 1] - grid.y0) / grid.res).astype(int)
        j = np.floor((xy[..., 0] - grid.x0) / grid.res).astype(int)
        return grid.height[np.clip(i, 0, 159), np.clip(j, 0, 159)]
    return h


def _zone(rank, xyz):
    return Zone(rank=rank, xyz=np.asarray(xyz, float), T=0.9, J=0.8, reachable=True)


def check_trajectory(tr, cfg, h_fn, x0, hover, tol=1e-5):
    """Every constraint of the problem, recomputed from the returned samples (closed-form ZOH)."""
    dt, N = cfg.dt_s, cfg.N
    np.testing.assert_allclose(np.diff(tr.t), dt)
    x = np.c_[tr.pos, tr.vel]
    I3 = np.eye(3)
    A = np.block([[I3, dt * I3], [0 * I3, I3]])
    B = np.vstack([0.5 * dt**2 * I3, dt * I3])
    resid = x[1:] - (x[:-1] @ A.T + tr.acc[:-1] @ B.T)
    assert np.abs(resid).max() < tol, "dynamics residual"
    np.testing.assert_allclose(x[0], x0, atol=1e-9)
    np.testing.assert_allclose(tr.pos[-1], hover, atol=1e-6)
    np.testing.assert_allclose(tr.vel[-1], 0.0, atol=1e-6)
    T = tr.acc[:-1] + np.array([0.0, 0.0, G])
    assert np.all(T[:, 2] >= cfg.min_thrust_g * G - tol), "thrust lower bound"
    assert np.all(np.linalg.norm(T, axis=1) <= cfg.max_thrust_g * G + tol), "thrust upper bound"
    assert np.all(np.hypot(T[:, 0], T[:, 1]) <= np.tan(np.radians(cfg.max_tilt_deg)) * T[:, 2] + tol), "tilt"
    v = tr.vel[1:N]
    assert np.all(np.hypot(v[:, 0], v[:, 1]) <= cfg.max_speed_h_m_s + tol), "horizontal speed"
    assert np.all(v[:, 2] <= cfg.max_ascent_m_s + tol) and np.all(v[:, 2] >= -cfg.max_descent_m_s - tol)
    assert np.all(np.hypot(tr.pos[:, 0], tr.pos[:, 1]) <= cfg.geofence_radius_m + tol), "geofence"
    # altitude floor under every chord between knots (interior + the hover point)
    s = np.linspace(0.0, 1.0, 50)[None, :, None]
    chords = tr.pos[:-1, None, :] + s * np.diff(tr.pos, axis=0)[:, None, :]
    clear = chords[..., 2] - h_fn(chords[..., :2])
    assert clear[1:].min() >= cfg.min_clearance_m - 1e-4, f"altitude floor, clearance {clear[1:].min():.3f}"
    return clear


@pytest.fixture(scope="module")
def grid():
    return _hill_grid()


@pytest.fixture(scope="module")
def planner():
    return DDTOPlanner(CFG, k_max=3)


def test_single_target_over_hill_meets_every_constraint(planner, grid):
    zone = _zone(0, [60.0, 0.0, 0.0])
    low = np.array([0.0, 0.0, 10.0])                   # below the hilltop: must climb over it
    plan = planner.plan_single(low, np.zeros(3), zone, grid)
    tr = plan.branches[0]
    clear = check_trajectory(tr, CFG, _terrain_fn(grid), np.r_[low, 0, 0, 0], zone.xyz + [0, 0, CFG.hover_height_m])
    assert tr.pos[:, 2].max() > 16.0 + CFG.min_clearance_m - 0.1       # it climbed over the hill
    assert clear[1:].min() < CFG.min_clearance_m + 0.3                  # and the floor was active
    assert plan.trunk_knots == CFG.N and plan.stats[-1].success
    assert plan.costs[0] == pytest.approx(plan.optimal_costs[0])


def test_ddto_nearby_targets_share_a_trunk(planner, grid):
    zones = [_zone(0, [60.0, 10.0, 0.0]), _zone(1, [62.0, 16.0, 0.0]), _zone(2, [56.0, 4.0, 0.5])]
    plan = planner.plan(START, np.zeros(3), zones, grid)
    x0 = np.r_[START, 0, 0, 0]
    for z, tr in zip(plan.zones, plan.branches, strict=True):
        check_trajectory(tr, CFG, _terrain_fn(grid), x0, z.xyz + [0, 0, CFG.hover_height_m])
    tau = plan.trunk_knots
    assert tau > 0 and tau == min(plan.deferral_knots)
    ref = plan.branches[0]
    for tr in plan.branches[1:]:
        np.testing.assert_allclose(tr.acc[:tau], ref.acc[:tau], atol=1e-6)
        np.testing.assert_allclose(tr.pos[: tau + 1], ref.pos[: tau + 1], atol=1e-5)
        assert np.abs(tr.acc[tau:-1] - ref.acc[tau:-1]).max() > 1e-3     # they do branch
    np.testing.assert_allclose(plan.trunk().pos, ref.pos[: tau + 1])
    # branch order: least desirable (rank 2) leaves first, the two best share at least as long
    assert plan.deferral_knots[2] <= plan.deferral_knots[1] == plan.deferral_knots[0]
    caps = (1 + CFG.ddto_epsilon) * (np.array(plan.optimal_costs) + COST_FLOOR)
    assert np.all(np.array(plan.costs) <= caps * (1 + 1e-6))
    assert plan.total_cost >= plan.independent_cost - 1e-6
    # J* really is each zone's own optimum
    for z, jstar in zip(plan.zones, plan.optimal_costs, strict=True):
        single = planner.plan_single(START, np.zeros(3), z, grid)
        assert single.costs[0] == pytest.approx(jstar, rel=1e-5, abs=1e-7)


def test_ddto_opposite_targets_do_not_share():
    cfg = PlannerConfig(N=15, dt_s=2.0, ddto_epsilon=0.05)
    zones = [_zone(0, [50.0, 0.0, 0.0]), _zone(1, [-50.0, 0.0, 0.0])]
    plan = DDTOPlanner(cfg, k_max=2).plan(START, np.zeros(3), zones, 0.0)
    assert plan.trunk_knots == 0
    assert np.abs(plan.branches[0].acc[0] - plan.branches[1].acc[0]).max() > 0.01
    # the same pair with a generous ε does defer: the test above is not vacuous
    wide = DDTOPlanner(PlannerConfig(N=15, dt_s=2.0, ddto_epsilon=1.0), k_max=2).plan(START, np.zeros(3), zones, 0.0)
    assert wide.trunk_knots > 0


def test_fewer_zones_than_slots_uses_the_mask(planner, grid):
    zones = [_zone(0, [40.0, -20.0, 0.0]), _zone(1, [44.0, -22.0, 0.0])]
    plan = planner.plan(START, np.zeros(3), zones, grid)
    assert len(plan.branches) == 2 and plan.trunk_knots > 0
    for z, tr in zip(plan.zones, plan.branches, strict=True):
        check_trajectory(tr, CFG, _terrain_fn(grid), np.r_[START, 0, 0, 0], z.xyz + [0, 0, CFG.hover_height_m])


def test_warm_resolve_gives_same_solution_in_fewer_iterations():
    prob = TrajectoryProblem(2, 15, 2.0)
    lim = Limits.from_config(CFG)
    x0 = np.r_[START, 1.0, 0.0, 0.0]
    tg = np.array([[50.0, 10.0, 5.0], [45.0, -10.0, 5.0]])
    floors = np.full((2, 16), 3.0)
    cold = prob.solve(x0, tg, floors, lim, warm=False)
    warm = prob.solve(x0, tg, floors, lim, warm=True)
    assert cold.stats.success and warm.stats.success and warm.stats.warm and not cold.stats.warm
    np.testing.assert_allclose(warm.U, cold.U, atol=1e-5)
    np.testing.assert_allclose(warm.X, cold.X, atol=1e-5)
    assert warm.stats.iter_count < cold.stats.iter_count


def test_solver_options_take_effect():
    lim = Limits.from_config(CFG)
    x0 = np.r_[START, 0.0, 0.0, 0.0]
    tg = np.array([[50.0, 10.0, 5.0]])
    capped = TrajectoryProblem(1, 15, 2.0, SolverSettings(max_iter=2))
    sol = capped.solve(x0, tg, np.zeros((1, 16)), lim, warm=False)
    assert sol.stats.iter_count == 2 and sol.stats.return_status == "Maximum_Iterations_Exceeded"
    assert capped.solver_options["ipopt.max_iter"] == 2
    loose = TrajectoryProblem(1, 15, 2.0, SolverSettings(tol=1e-1)).solve(x0, tg, np.zeros((1, 16)), lim, warm=False)
    tight = TrajectoryProblem(1, 15, 2.0, SolverSettings(tol=1e-10)).solve(x0, tg, np.zeros((1, 16)), lim, warm=False)
    assert loose.stats.success and tight.stats.success
    assert loose.stats.iter_count < tight.stats.iter_count
    with pytest.raises(LimitInfeasible) as exc:
        DDTOPlanner(CFG, k_max=1, settings=SolverSettings(max_iter=2)).plan_single(
            START, np.zeros(3), _zone(0, [50.0, 10.0, 0.0]), 0.0)
    assert exc.value.limit == "solver"


def test_zone_outside_geofence_is_infeasible(planner):
    far = _zone(0, [CFG.geofence_radius_m + 5.0, 0.0, 0.0])
    with pytest.raises(PlanInfeasible) as exc:
        planner.plan_single(START, np.zeros(3), far, 0.0)
    assert exc.value.limit == "geofence" and "geofence radius" in str(exc.value)


def test_speed_too_tight_for_time_allowed(planner):
    far = _zone(0, [CFG.max_speed_h_m_s * CFG.N * CFG.dt_s + 10.0, 0.0, 0.0])
    with pytest.raises(LimitInfeasible) as exc:
        planner.plan_single(START, np.zeros(3), far, 0.0)
    assert exc.value.limit == "horizontal_speed"


def test_solver_failure_is_diagnosed_as_speed_limit(planner):
    # Average speed is within the limit but the vehicle is flying away at the limit: only the
    # solver finds out, and relaxing the speed limit is what makes it feasible.
    z = _zone(0, [165.0, 0.0, 0.0])
    with pytest.raises(LimitInfeasible) as exc:
        planner.plan_single(START, np.array([-5.9, 0.0, 0.0]), z, 0.0)
    assert exc.value.limit == "horizontal_speed" and "solver" in str(exc.value)


def test_a_vehicle_faster_than_the_limit_brakes_back_under_it(planner):
    # A survey flown at 8 m/s ends above the 6 m/s limit: planned, not refused; every knot's speed
    # within what braking at half the tilt limit's acceleration leaves, under the limit once braked.
    v0 = CFG.max_speed_h_m_s + 2.0
    zone = _zone(0, [30.0, 10.0, 0.0])
    plan = planner.plan_single(START, np.array([v0, 0.0, 0.0]), zone, 0.0)
    tr = plan.branches[0]
    speed = np.hypot(tr.vel[1:CFG.N, 0], tr.vel[1:CFG.N, 1])
    brake = 0.5 * G * np.tan(np.radians(CFG.max_tilt_deg))
    bound = np.maximum(CFG.max_speed_h_m_s, v0 - brake * tr.t[1:CFG.N])
    assert np.all(speed <= bound + 1e-5), (speed, bound)
    assert np.all(speed[bound <= CFG.max_speed_h_m_s] <= CFG.max_speed_h_m_s + 1e-5)
    np.testing.assert_allclose(tr.pos[-1], zone.xyz + [0, 0, CFG.hover_height_m], atol=1e-6)


def test_infeasible_zone_is_dropped_and_others_planned(planner):
    zones = [_zone(0, [CFG.geofence_radius_m + 5.0, 0.0, 0.0]), _zone(1, [40.0, 0.0, 0.0]), _zone(2, [42.0, 3.0, 0.0])]
    plan = planner.plan(START, np.zeros(3), zones, 0.0)
    assert [z.rank for z in plan.zones] == [1, 2]
    assert len(plan.dropped) == 1 and "geofence" in plan.dropped[0][1]


def test_limit_infeasible_survives_pickling():
    import pickle

    from planner.infeasible import LimitInfeasible

    err = pickle.loads(pickle.dumps(LimitInfeasible("geofence", "zone 400 m from the origin")))
    assert isinstance(err, LimitInfeasible) and err.limit == "geofence" and "400 m" in str(err)


def _directness(tr, hover):
    from planner.dynamics import sample_zoh
    from planner.waypoints import settle_index
    t, p, _ = sample_zoh(tr.t, tr.pos, tr.vel, tr.acc, 20)
    return np.linalg.norm(np.diff(p, axis=0), axis=1).sum() / np.linalg.norm(hover - p[0]), t[settle_index(p, 0.5)]


def _flat_grid(known=None):
    h = np.zeros((160, 160))
    return SimpleNamespace(x0=-80.0, y0=-80.0, res=1.0, height=h,
                           known=np.ones_like(h, bool) if known is None else known)


def test_time_plus_effort_flies_direct_where_fixed_horizon_swings_wide():
    # Leaving a survey leg at 3 m/s north with the zone 23 m south: minimum effort over the fixed
    # horizon drifts on north and loops back; time plus effort turns round and heads straight in.
    start, vel, zone = np.array([0.0, 0.0, 20.0]), np.array([0.0, 3.0, 0.0]), _zone(0, [0.0, -23.0, 0.0])
    hover = zone.xyz + [0, 0, CFG.hover_height_m]
    fixed_cfg = CFG.model_copy(update={"time_weight": 0.0})
    fixed = DDTOPlanner(fixed_cfg, k_max=1).plan_single(start, vel, zone, _flat_grid())
    direct = DDTOPlanner(CFG, k_max=1).plan_single(start, vel, zone, _flat_grid())
    assert CFG.time_weight > 0 and direct.time_weight == CFG.time_weight and fixed.time_weight == 0.0
    r_fixed, t_fixed = _directness(fixed.branches[0], hover)
    r_direct, t_direct = _directness(direct.branches[0], hover)
    assert r_fixed > 1.4 and fixed.branches[0].pos[:, 1].max() > 8.0   # the detour north
    assert r_direct <= 1.3 and direct.branches[0].pos[:, 1].max() < 4.0
    assert t_direct < 0.6 * t_fixed                                      # and it arrives much sooner
    check_trajectory(direct.branches[0], CFG, lambda xy: np.zeros(xy.shape[:-1]), np.r_[start, vel], hover)


def test_time_weight_is_a_parameter_of_the_built_problem():
    prob = TrajectoryProblem(1, 15, 2.0)
    lim = Limits.from_config(CFG)
    x0 = np.r_[0.0, 0.0, 20.0, 0.0, 0.0, 0.0]
    tg = np.array([[0.0, -25.0, 5.0]])
    fl = np.full((1, 16), 3.0)
    slow = prob.solve(x0, tg, fl, lim, warm=False, time_weight=0.0)
    fast = prob.solve(x0, tg, fl, lim, warm=False, time_weight=0.2)
    assert slow.stats.success and fast.stats.success
    togo = np.linalg.norm(fast.X[0, :, :3] - tg[0], axis=1)
    assert np.argmax(togo < 0.5) < np.argmax(np.linalg.norm(slow.X[0, :, :3] - tg[0], axis=1) < 0.5)
    # J = effort + w_time * dt * sum(smoothed distance to go), recomputed outside the solver
    d = togo[1:]
    effort = 2.0 * np.sum(fast.U[0] ** 2)
    assert fast.costs[0] == pytest.approx(effort + 0.2 * 2.0 * np.sum(np.sqrt(d**2 + 1.0) - 1.0), rel=1e-6)
    with pytest.raises(InputError, match="time_weight"):
        prob.solve(x0, tg, fl, lim, time_weight=-1.0)


def test_unknown_terrain_is_overflown_at_the_safe_altitude():
    known = np.ones((160, 160), bool)
    known[:, 85:95] = False   # an unmapped strip x in [5, 15) m across the straight path
    grid = _flat_grid(known)
    zone = _zone(0, [30.0, 0.0, 0.0])
    plan = DDTOPlanner(CFG, k_max=1).plan_single(np.array([0.0, 0.0, 20.0]), np.zeros(3), zone, grid)
    tr = plan.branches[0]
    from planner.dynamics import sample_zoh
    _, p, _ = sample_zoh(tr.t, tr.pos, tr.vel, tr.acc, 20)
    over = (p[:, 0] >= 5.0) & (p[:, 0] < 15.0)
    assert over.any() and p[over, 2].min() >= CFG.unknown_clearance_m - 1e-3  # highest known terrain is 0
    assert p[:, 2].min() < CFG.unknown_clearance_m - 2.0                       # lower over mapped ground


def test_hill_met_early_falls_back_to_minimum_effort(planner, grid):
    # From below the hilltop a direct flight meets the hill before it can climb; the per-knot floors
    # then pin an unreachable altitude and the plan falls back to the fixed-horizon timing.
    plan = planner.plan_single(np.array([0.0, 0.0, 10.0]), np.zeros(3), _zone(0, [60.0, 0.0, 0.0]), grid)
    assert plan.time_weight == 0.0 and plan.stats[-1].success


def test_a_stale_warm_start_does_not_cost_a_branch(grid):
    # IPOPT warm-started from a plan to other zones stalled (300 iterations) on this two-zone joint
    # solve and the planner kept only zone 0; a cold retry of a failed warm J* solve keeps both
    planner = DDTOPlanner(CFG, k_max=3)
    planner.plan_single(np.array([0.0, 0.0, 10.0]), np.zeros(3), _zone(0, [60.0, 0.0, 0.0]), grid)
    planner.plan(START, np.zeros(3), [_zone(0, [60.0, 10.0, 0.0]), _zone(1, [62.0, 16.0, 0.0]),
                                      _zone(2, [56.0, 4.0, 0.5])], grid)
    plan = planner.plan(START, np.zeros(3), [_zone(0, [40.0, -20.0, 0.0]), _zone(1, [44.0, -22.0, 0.0])], grid)
    assert [z.rank for z in plan.zones] == [0, 1] and not plan.dropped


def test_a_survey_ending_off_the_map_below_the_unknown_floor_climbs_out_instead_of_refusing():
    """A survey at 15 m over a yard with an 8 m house ends 0.5 m past the map's edge at 8 m/s: off
    the map the floor is the unknown one (8 + unknown_clearance_m = 18 m), above the vehicle, so
    every plan was infeasible (held-out vent_664, field_686).  Now the unknown floor rises from the
    vehicle's altitude at CLIMB_OUT_SHARE of the ascent limit, and a measured 14 m mast on the
    way back keeps its floor (14 m + min_clearance_m)."""
    h = np.zeros((160, 160))
    h[100:110, 10:20] = 8.0                       # the house, x, y in [-70, -60) x [20, 30)
    h[78:82, 148:152] = 14.0                      # the mast, x in [68, 72), y in [-2, 2)
    grid = SimpleNamespace(x0=-80.0, y0=-80.0, res=1.0, height=h, known=np.ones_like(h, bool))
    start, vel, zone = np.array([80.5, 0.0, 15.0]), np.array([8.0, 0.0, 0.0]), _zone(0, [40.0, 0.0, 0.0])
    tr = DDTOPlanner(CFG, k_max=1).plan_single(start, vel, zone, grid).branches[0]
    check_trajectory(tr, CFG, lambda xy: np.zeros(xy.shape[:-1]), np.r_[start, vel], zone.xyz + [0, 0, CFG.hover_height_m])
    t, off = tr.t, tr.pos[:, 0] >= 80.0
    unknown_floor = 8.0 + CFG.unknown_clearance_m
    climb = np.minimum(unknown_floor, 15.0 + CLIMB_OUT_SHARE * CFG.max_ascent_m_s * np.maximum(t - CFG.dt_s, 0))
    assert off[1] and np.all(tr.pos[off, 2] >= climb[off] - 1e-4)
    assert tr.pos[off, 2].max() >= unknown_floor - 1e-4     # it climbs to the unknown floor while off the map
    from planner.dynamics import sample_zoh
    _, p, _ = sample_zoh(tr.t, tr.pos, tr.vel, tr.acc, 20)
    at_mast = (np.abs(p[:, 0] - 70.0) < 2.0) & (np.abs(p[:, 1]) < 2.0)
    assert at_mast.any() and p[at_mast, 2].min() >= 14.0 + CFG.min_clearance_m - 0.5, p[at_mast, 2].min()


def test_unknown_cells_just_before_the_hover_point_are_crossed_at_altitude_then_descended():
    """A survey at 24.5 m ends 40 m from the zone, flying away at 9 m/s; the straight descent crosses
    an unmapped 3 m patch (a vent's shaft) 2-5 m before the zone, whose floor (8 m house +
    unknown_clearance_m = 18 m) it would have to leave 15 m in a few seconds: infeasible on the
    straight path's floors (held-out vent_802).  On the floors of a transit at altitude, then a
    vertical leg, it plans, and crosses the patch above its floor."""
    h = np.zeros((160, 160))
    h[100:110, 10:20] = 8.0                       # the house, x, y in [-70, -60) x [20, 30)
    known = np.ones_like(h, bool)
    known[78:82, 112:115] = False                 # the patch, x in [32, 35), y in [-2, 2)
    grid = SimpleNamespace(x0=-80.0, y0=-80.0, res=1.0, height=h, known=known)
    start, vel, zone = np.array([70.0, 0.0, 24.5]), np.array([9.0, 0.0, 0.0]), _zone(0, [30.0, 0.0, 0.0])
    planner = DDTOPlanner(CFG, k_max=1)
    tr = planner.plan_single(start, vel, zone, grid).branches[0]
    check_trajectory(tr, CFG, lambda xy: np.zeros(xy.shape[:-1]), np.r_[start, vel], zone.xyz + [0, 0, CFG.hover_height_m])
    from planner.dynamics import sample_zoh
    _, p, _ = sample_zoh(tr.t, tr.pos, tr.vel, tr.acc, 20)
    over = (p[:, 0] >= 32.0) & (p[:, 0] < 35.0) & (np.abs(p[:, 1]) < 2.0)
    assert over.any() and p[over, 2].min() >= 8.0 + CFG.unknown_clearance_m - 0.5, p[over, 2].min()
    planner._transit_first = False
    with pytest.raises(LimitInfeasible):
        planner._plan_timed([zone], start, vel, grid, k=1)
