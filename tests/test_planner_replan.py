"""Adaptive replanning and its contingencies."""

import numpy as np

from perception.config import PlannerConfig
from perception.types import Zone
from planner.ddto import DDTOPlanner
from planner.replan import Replanner

CFG = PlannerConfig(N=12, dt_s=2.5)
START = np.array([0.0, 0.0, 20.0])


def _zone(rank, xyz):
    return Zone(rank=rank, xyz=np.asarray(xyz, float), T=0.9, J=0.8, reachable=True)


def test_replan_after_rejection_reuses_the_built_problem():
    planner = DDTOPlanner(CFG, k_max=3)
    multi = planner.multi
    rp = Replanner(planner, 0.0)
    zones = [_zone(0, [40.0, 5.0, 0.0]), _zone(1, [42.0, 9.0, 0.0]), _zone(2, [38.0, 0.0, 0.0])]
    first = rp.replan(START, np.zeros(3), zones)
    assert first.contingency == "" and len(first.plan.branches) == 3
    # fly part of the trunk, then perception rejects zone 0 and adds another
    k = max(1, first.plan.trunk_knots // 2)
    tr = first.trajectory
    zones2 = [zones[1], zones[2], _zone(3, [45.0, -5.0, 0.0])]
    second = rp.replan(tr.pos[k], tr.vel[k], zones2)
    assert planner.multi is multi and second.contingency == ""
    assert [z.rank for z in second.plan.zones] == [1, 2, 3]
    assert second.plan.stats[0].warm                      # warm-started from the previous solve
    np.testing.assert_allclose(second.trajectory.pos[0], tr.pos[k])


def test_failed_replan_keeps_last_branch_to_best_remaining_zone():
    planner = DDTOPlanner(CFG, k_max=2)
    rp = Replanner(planner, 0.0)
    zones = [_zone(0, [40.0, 5.0, 0.0]), _zone(1, [42.0, 9.0, 0.0])]
    first = rp.replan(START, np.zeros(3), zones)
    br1 = first.plan.branches[1]
    # 60 m/s cannot be braked within the horizon under the tilt limit: every new plan is infeasible
    # (9 m/s over a 6 m/s limit is not: the problem brakes it back, see test_planner_ddto)
    res = rp.replan(br1.pos[3], np.array([60.0, 0.0, 0.0]), [zones[1]])
    assert res.contingency == "kept_last" and "infeasible" in res.reason
    np.testing.assert_allclose(res.trajectory.pos, br1.pos[3:])
    assert res.trajectory.t[0] == 0.0


def test_failed_replan_without_history_holds_position():
    planner = DDTOPlanner(CFG, k_max=1)
    rp = Replanner(planner, 0.0)
    vel = np.array([4.0, -2.0, 0.5])
    res = rp.replan(START, vel, [_zone(0, [1000.0, 0.0, 0.0])])
    assert res.contingency == "hold" and res.plan is None and "geofence" in res.reason
    tr = res.trajectory
    np.testing.assert_allclose(tr.vel[-1], 0.0, atol=1e-12)
    assert np.linalg.norm(tr.pos[-1] - START) < 20.0
    dt = CFG.dt_s
    np.testing.assert_allclose(tr.pos[1:], tr.pos[:-1] + tr.vel[:-1] * dt + 0.5 * tr.acc[:-1] * dt**2, atol=1e-9)
    T = tr.acc[:-1] + np.array([0.0, 0.0, 9.80665])
    assert np.all(np.hypot(T[:, 0], T[:, 1]) <= np.tan(np.radians(CFG.max_tilt_deg)) * T[:, 2])


# ------------------------------------------------------------------ in-flight re-decision (branch switch)

def _three_zone_plan():
    planner = DDTOPlanner(CFG, k_max=3)
    zones = [_zone(0, [40.0, 5.0, 0.0]), _zone(1, [42.0, 9.0, 0.0]), _zone(2, [38.0, -6.0, 0.0])]
    return Replanner(planner, 0.0).replan(START, np.zeros(3), zones).plan


def test_branch_from_the_trunk_is_the_precomputed_branch_and_pickles():
    import pickle

    from planner.replan import branch_from_here, remaining_zones, shared_knots

    plan = pickle.loads(pickle.dumps(_three_zone_plan()))  # as it comes back from the worker process
    tau = plan.trunk_knots
    assert tau >= 2, plan.deferral_knots
    assert shared_knots(plan, 0, 1) >= tau and shared_knots(plan, 0, 2) >= tau
    assert [i for i, _ in remaining_zones(plan, {0})] == [1, 2]
    k = tau // 2
    # the vehicle between knots k and k+1 of the trunk, a little off the path
    here = 0.5 * (plan.branches[0].pos[k] + plan.branches[0].pos[k + 1]) + np.array([0.4, -0.3, 0.2])
    sw = branch_from_here(plan, 0, 1, here)
    assert sw is not None and sw.index == 1 and sw.zone.rank == 1 and sw.knot == k
    assert 0.0 < sw.off_track_m < 1.0
    np.testing.assert_allclose(sw.trajectory.pos, plan.branches[1].pos[k:])
    assert sw.trajectory.t[0] == 0.0
    np.testing.assert_allclose(sw.trajectory.pos[-1, :2], [42.0, 9.0], atol=0.5)  # ends over zone 1


def test_no_precomputed_branch_past_the_branch_point_or_off_track():
    from planner.replan import branch_from_here, shared_knots

    plan = _three_zone_plan()
    n = shared_knots(plan, 0, 1)
    past = plan.branches[0].pos[min(n + 2, len(plan.branches[0].pos) - 1)]
    assert branch_from_here(plan, 0, 1, past) is None                 # flown beyond where branch 1 leaves
    k = max(1, plan.trunk_knots // 2)
    off = plan.branches[0].pos[k] + np.array([0.0, 10.0, 0.0])
    assert branch_from_here(plan, 0, 1, off) is None                  # nowhere near the planned path
    assert branch_from_here(plan, 0, 1, plan.branches[0].pos[0]) is not None  # not yet started: fine
