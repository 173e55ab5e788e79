"""From ranked zones to a mission plan: DDTO over the reachable zones, then waypoints.

The DDTO stack keeps every reachable top-K zone open along a shared trunk; the mission flies the
trunk and the branch to the best zone, hovers at ``hover_height_m`` above it and performs the
deployment action.  The other branches stay in the report so a rejected zone can be replanned.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from perception.config import Config
from perception.errors import NoSafeZone
from perception.types import MissionPlan, Trajectory, TraversabilityMap, Zone
from planner.ddto import DDTOPlan, DDTOPlanner
from planner.waypoints import settle_index, trajectory_waypoints
from planner.zones import ZoneSelection

__all__ = ["LandingPlan", "plan_landing", "trajectory_report"]

#: Seconds to hold at the hover point before the deployment action.
HOVER_HOLD_S = 3.0


@dataclass(frozen=True)
class LandingPlan:
    """The DDTO plan, the mission it becomes, and its JSON summary for ``report.json``."""

    ddto: DDTOPlan
    plan: MissionPlan
    report: dict[str, Any]


def _arrival_s(traj: Trajectory, tol_m: float = 0.5) -> float:
    """Time (s) from which the branch stays within ``tol_m`` of its hover point."""
    return float(traj.t[settle_index(traj.pos, tol_m)])


def trajectory_report(ddto: DDTOPlan, branch: int = 0) -> dict[str, Any]:
    """JSON-ready trajectory summary: the flown branch sampled at the knots, the trunk, the stats, and
    ``branches``: every branch (zone rank, knot times and positions, the knot where it leaves the
    others, its arrival time) so the report can draw them and a rejection can switch to another."""
    b = ddto.branches[branch]
    return {
        "t": b.t.tolist(), "pos": b.pos.tolist(), "vel": b.vel.tolist(), "acc": b.acc.tolist(),
        "zone_rank": ddto.zones[branch].rank,
        "trunk_knots": ddto.trunk_knots,
        "trunk_s": float(b.t[ddto.trunk_knots]),
        "duration_s": float(b.t[-1]),
        "deferral_knots": list(ddto.deferral_knots),
        "costs": list(ddto.costs), "optimal_costs": list(ddto.optimal_costs),
        "independent_cost": ddto.independent_cost,
        "dropped": [{"rank": z.rank, "reason": r} for z, r in ddto.dropped],
        "solves": ddto.n_solves, "wall_s": ddto.wall_s,
        "time_weight": ddto.time_weight,
        "arrival_s": _arrival_s(b),
        "branches": [{"zone_rank": z.rank, "t": br.t.tolist(), "pos": br.pos.tolist(),
                      "leaves_knot": int(k), "arrival_s": _arrival_s(br), "flown": i == branch}
                     for i, (z, br, k) in enumerate(zip(ddto.zones, ddto.branches, ddto.deferral_knots, strict=True))],
        "solver_stats": [dataclasses.asdict(s) for s in ddto.stats],
    }


def plan_landing(
    pos_enu_m: np.ndarray, vel_enu_m_s: np.ndarray, selection: ZoneSelection, tmap: TraversabilityMap,
    config: Config,
) -> LandingPlan:
    """DDTO landing plan from the current state to the reachable zones of ``selection``."""
    zones: list[Zone] = list(selection.reachable)[: config.zones.top_k]
    if not zones:
        raise NoSafeZone(selection.reason or "no reachable zone to plan to")
    planner = DDTOPlanner(config.planner, k_max=len(zones))
    ddto = planner.plan(np.asarray(pos_enu_m, float), np.asarray(vel_enu_m_s, float), zones, tmap)
    branch = 0
    waypoints = trajectory_waypoints(ddto.branches[branch], config.planner.waypoint_tolerance_m, hold_s=HOVER_HOLD_S)
    mission = MissionPlan(waypoints=waypoints, action=config.mission.deploy_action, zone=ddto.zones[branch])
    report = trajectory_report(ddto, branch)
    report["waypoints"] = [{"pos": w.pos_enu_m.tolist(), "speed_m_s": w.speed_m_s, "hold_s": w.hold_s}
                           for w in waypoints]
    return LandingPlan(ddto, mission, report)
