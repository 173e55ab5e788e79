"""Adaptive replanning: re-solve from the current state when the zone set changes, with contingencies.

Reuses the :class:`~planner.ddto.DDTOPlanner`'s built problems (warm-started).  When no plan exists
the replanner keeps the remainder of the last feasible branch to the best zone still offered
(``"kept_last"``), or else brakes to a hover at the current position (``"hold"``).

In-flight re-decision (a zone rejected while the vehicle flies a DDTO plan): while the vehicle is
still on the part of its branch that the next zone's branch shares, the precomputed branch is the
answer (:func:`branch_from_here`: no solve, and the plan's deferral is what it was built for);
past the branch point only a fresh solve from the current state (:meth:`Replanner.replan`) can say.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from perception.errors import PlanInfeasible
from perception.types import Trajectory, Zone
from planner.ddto import DDTOPlan, DDTOPlanner
from planner.dynamics import GRAVITY_M_S2, propagate

__all__ = ["ReplanResult", "Replanner", "hold_trajectory", "BranchSwitch", "MAX_OFF_TRACK_M", "shared_knots",
           "remaining_zones", "branch_from_here"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ReplanResult:
    """``trajectory`` is what to fly now (world ENU, t from now); ``plan`` is None when holding."""

    plan: DDTOPlan | None
    trajectory: Trajectory
    contingency: str = ""       # "", "kept_last" or "hold"
    reason: str = ""


def hold_trajectory(pos_m: np.ndarray, vel_m_s: np.ndarray, planner: DDTOPlanner) -> Trajectory:
    """Brake at constant deceleration (half the tilt/thrust authority) and hover; (N+1) knots."""
    L, dt, N = planner.limits, planner.cfg.dt_s, planner.cfg.N
    a_h = 0.5 * GRAVITY_M_S2 * L.tan_tilt
    a_z = 0.5 * min(GRAVITY_M_S2 - L.thrust_min_m_s2, L.thrust_max_m_s2 - GRAVITY_M_S2)
    v = np.asarray(vel_m_s, dtype=np.float64)
    t_stop = max(np.hypot(v[0], v[1]) / a_h, abs(v[2]) / a_z)
    n = min(N, max(1, int(np.ceil(t_stop / dt - 1e-9))))
    u = np.zeros((N, 3))
    u[:n] = -v / (n * dt)
    x = propagate(np.r_[pos_m, v], u, dt)
    return Trajectory(t=np.arange(N + 1) * dt, pos=x[:, :3], vel=x[:, 3:], acc=np.vstack([u, np.zeros((1, 3))]))


#: How far (m) the vehicle may be from its planned path and still count as flying it: the waypoint
#: decimation tolerance plus the autopilot's tracking error.  Farther off, the branch is re-solved.
MAX_OFF_TRACK_M = 3.0
#: Two branches' knots closer than this (m) are the same knot (the solver's shared controls).
_SAME_KNOT_M = 0.05


@dataclass(frozen=True)
class BranchSwitch:
    """The rest of a precomputed branch, from where the vehicle is on the shared part of its path.

    ``trajectory`` starts at knot ``knot`` of branch ``index`` (world ENU, ``t`` re-timed from 0 at
    that knot); ``off_track_m`` is the vehicle's distance to the flown branch's shared part.
    """

    index: int
    zone: Zone
    trajectory: Trajectory
    knot: int
    off_track_m: float


def shared_knots(plan: DDTOPlan, a: int, b: int) -> int:
    """Intervals (from knot 0) over which branches ``a`` and ``b`` of ``plan`` coincide."""
    pa, pb = plan.branches[a].pos, plan.branches[b].pos
    differ = np.flatnonzero(np.linalg.norm(pa - pb, axis=1) > _SAME_KNOT_M)
    return len(pa) - 1 if differ.size == 0 else max(0, int(differ[0]) - 1)


def remaining_zones(plan: DDTOPlan, rejected: frozenset[int] | set[int]) -> list[tuple[int, Zone]]:
    """(branch index, zone) of the plan's zones not rejected, best rank first."""
    return sorted(((i, z) for i, z in enumerate(plan.zones) if z.rank not in rejected), key=lambda iz: iz[1].rank)


def branch_from_here(plan: DDTOPlan, flown: int, target: int, pos_enu_m: np.ndarray,
                     max_off_track_m: float = MAX_OFF_TRACK_M) -> BranchSwitch | None:
    """Branch ``target`` from the vehicle's place on branch ``flown``, or None when it is past their branch point.

    ``pos_enu_m`` (3,) the vehicle's position (world ENU m).  The vehicle is placed on the flown
    branch's knot polyline; None when it is farther than ``max_off_track_m`` from it or at (or
    beyond) the end of the knots both branches share — then only a fresh solve can reach
    ``target``'s zone.
    """
    n = shared_knots(plan, flown, target)
    if n < 1:
        return None
    pos = np.asarray(pos_enu_m, dtype=np.float64).reshape(3)
    d, s = _to_segments(plan.branches[flown].pos, pos)  # placed on the whole flown path, then judged
    k = int(np.argmin(d))
    if d[k] > max_off_track_m or k >= n or (k == n - 1 and s[k] >= 1.0 - 1e-9):
        return None
    br = plan.branches[target]
    rest = Trajectory(t=br.t[k:] - br.t[k], pos=br.pos[k:], vel=br.vel[k:], acc=br.acc[k:])
    return BranchSwitch(target, plan.zones[target], rest, k, float(d[k]))


def _to_segments(poly: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (M-1,) of ``p`` (3,) to each segment of ``poly`` (M, 3) and the segment parameter s in [0, 1]."""
    a, ab = poly[:-1], np.diff(poly, axis=0)
    L2 = np.einsum("ij,ij->i", ab, ab)
    s = np.where(L2 > 0, np.clip(np.einsum("ij,ij->i", p - a, ab) / np.where(L2 > 0, L2, 1.0), 0.0, 1.0), 1.0)
    return np.linalg.norm(a + s[:, None] * ab - p, axis=1), s


def _same_zone(a: Zone, b: Zone, tol_m: float = 0.5) -> bool:
    return bool(np.linalg.norm(np.asarray(a.xyz) - np.asarray(b.xyz)) <= tol_m)


class Replanner:
    """Stateful wrapper: ``replan(pos, vel, zones)`` whenever perception changes the zone set."""

    def __init__(self, planner: DDTOPlanner, terrain: Any) -> None:
        self.planner, self.terrain = planner, terrain
        self.last: DDTOPlan | None = None

    def replan(self, pos_enu_m: np.ndarray, vel_enu_m_s: np.ndarray, zones: list[Zone]) -> ReplanResult:
        """New DDTO plan from the current state, or a contingency when none exists."""
        pos = np.asarray(pos_enu_m, dtype=np.float64)
        vel = np.asarray(vel_enu_m_s, dtype=np.float64)
        try:
            plan = self.planner.plan(pos, vel, zones, self.terrain)
        except PlanInfeasible as exc:
            return self._contingency(pos, vel, zones, str(exc))
        self.last = plan
        return ReplanResult(plan=plan, trajectory=plan.branches[0])

    def _contingency(self, pos: np.ndarray, vel: np.ndarray, zones: list[Zone], reason: str) -> ReplanResult:
        if self.last is not None:
            for z in sorted(zones, key=lambda z: z.rank):
                for lz, br in zip(self.last.zones, self.last.branches, strict=True):
                    if _same_zone(z, lz):
                        k = int(np.argmin(np.linalg.norm(br.pos - pos, axis=1)))
                        rest = Trajectory(t=br.t[k:] - br.t[k], pos=br.pos[k:], vel=br.vel[k:], acc=br.acc[k:])
                        log.warning("replan failed (%s); keeping last branch to zone rank %d", reason, z.rank)
                        return ReplanResult(plan=self.last, trajectory=rest, contingency="kept_last", reason=reason)
        log.warning("replan failed (%s); holding position", reason)
        return ReplanResult(plan=None, trajectory=hold_trajectory(pos, vel, self.planner), contingency="hold",
                            reason=reason)
