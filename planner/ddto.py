"""Single-target landing trajectories and the deferred-decision (DDTO) stack.

DDTO (Elango et al.; used by HALO, Hayner et al. 2023) plans to K ranked zones at once.  First each
zone's own optimum J*_j (one solve: the slots are uncoupled).  Then, in rank order least desirable
first, the deferral index τ_i — the number of ZOH intervals over which the remaining zones share
identical controls — is maximised by bisection, each candidate τ tested by a convex minimax solve
``min t s.t. J_j ≤ t (J*_j + δ)``: τ is feasible iff t ≤ 1+ε.  A final solve minimises Σ J_j/J*_j
under ``J_j ≤ (1+ε)(J*_j + δ)`` with the found τ's.  The cost J is time plus effort: the squared
commanded acceleration plus ``time_weight`` times the distance still to go, both integrated over
the horizon (see :mod:`planner.trajectory_problem`), so branches head for their zones instead of
spending the whole horizon.  Trajectories are in world ENU, time relative
to the plan's start (s).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from perception.config import PlannerConfig
from perception.errors import InputError
from perception.types import Trajectory, Zone
from planner.infeasible import LimitInfeasible, precheck_target
from planner.terrain import TerrainModel, as_terrain
from planner.trajectory_problem import Limits, ProblemSolution, SolverSettings, SolveStats, TrajectoryProblem

__all__ = ["DDTOPlan", "DDTOPlanner", "COST_FLOOR"]

log = logging.getLogger(__name__)

#: δ added to J* in the cost caps, (m/s²)²·s, so that a zone reachable for free still gets slack.
COST_FLOOR = 1e-3
_FLOOR_ROUNDS = 5
#: Share of the ascent limit at which a vehicle below the floor of unknown ground climbs out of it.
CLIMB_OUT_SHARE = 0.8


@dataclass(frozen=True)
class DDTOPlan:
    """A deferred-decision plan; per-zone tuples are in rank order (best zone first).

    ``branches[i]`` is the whole trajectory (trunk included) to ``zones[i]``'s hover point:
    ``t`` (N+1,) s from now, ``pos``/``vel`` (N+1, 3), ``acc`` (N+1, 3) the commanded acceleration
    held over each interval (last row 0).  ``deferral_knots[i]``: intervals over which zone i's
    controls equal those of the zones still undecided when it branches off (its branch point);
    ``trunk_knots`` τ = min of them: the intervals shared by all branches (N for a single zone).
    ``costs``/``optimal_costs`` are J and J* (time plus effort); ``independent_cost`` = Σ J* (K
    separate plans).  ``time_weight`` is the w_time the plan was solved with (0 after a fallback).
    """

    zones: tuple[Zone, ...]
    branches: tuple[Trajectory, ...]
    deferral_knots: tuple[int, ...]
    trunk_knots: int
    costs: tuple[float, ...]
    optimal_costs: tuple[float, ...]
    epsilon: float
    stats: tuple[SolveStats, ...]
    wall_s: float
    dropped: tuple[tuple[Zone, str], ...] = ()
    contingency: str = ""
    time_weight: float = 0.0

    @property
    def independent_cost(self) -> float:
        return float(sum(self.optimal_costs))

    @property
    def total_cost(self) -> float:
        return float(sum(self.costs))

    @property
    def n_solves(self) -> int:
        return len(self.stats)

    def trunk(self) -> Trajectory:
        """The shared prefix: knots 0..τ of any branch."""
        b, n = self.branches[0], self.trunk_knots + 1
        return Trajectory(t=b.t[:n], pos=b.pos[:n], vel=b.vel[:n], acc=b.acc[:n])


@dataclass
class _Targets:
    zones: list[Zone]
    hover: np.ndarray            # (n, 3)
    dropped: list[tuple[Zone, str]] = field(default_factory=list)


class DDTOPlanner:
    """Holds the built problems (one per K in {1, k_max}, fixed N and Δt) and plans with them."""

    def __init__(self, cfg: PlannerConfig, k_max: int = 3, settings: SolverSettings | None = None) -> None:
        if k_max < 1:
            raise InputError(f"k_max must be >= 1, got {k_max}")
        if cfg.solver != "ipopt":
            raise InputError(f"DDTO needs the NLP solver (quadratic cost caps); solver={cfg.solver!r} "
                             "is only available for single-target QP solves (planner.qp_problem)")
        self.cfg, self.k_max = cfg, int(k_max)
        self.limits = Limits.from_config(cfg)
        self.settings = settings or SolverSettings()
        self.horizon_s = cfg.N * cfg.dt_s
        self.single = TrajectoryProblem(1, cfg.N, cfg.dt_s, self.settings)
        self.multi = self.single if k_max == 1 else TrajectoryProblem(k_max, cfg.N, cfg.dt_s, self.settings)
        self._diag: TrajectoryProblem | None = None
        self._w = cfg.time_weight  # w_time of the plan being solved
        self._transit_first = False  # floors from _transit_then_vertical instead of a straight line

    # -- helpers --------------------------------------------------------------------------
    def _targets(self, pos: np.ndarray, vel: np.ndarray, zones: list[Zone], terrain: TerrainModel,
                 k: int) -> _Targets:
        ordered = sorted(zones, key=lambda z: z.rank)
        out = _Targets([], np.zeros((0, 3)))
        hovers = []
        for z in ordered:
            xyz = np.asarray(z.xyz, dtype=np.float64).reshape(3)
            if not np.all(np.isfinite(xyz)):
                raise InputError(f"zone rank {z.rank} has a non-finite position {xyz}")
            hover = xyz + np.array([0.0, 0.0, self.cfg.hover_height_m])
            err = precheck_target(pos, vel, hover, self.horizon_s, self.limits, terrain, self.cfg.min_clearance_m)
            if err is not None:
                out.dropped.append((z, str(err)))
                if not out.zones and len(out.dropped) == len(ordered):
                    raise err
                continue
            if len(out.zones) < k:
                out.zones.append(z)
                hovers.append(hover)
        if not out.zones:
            raise LimitInfeasible(*self._first_reason(out.dropped))
        out.hover = np.array(hovers)
        return out

    @staticmethod
    def _first_reason(dropped: list[tuple[Zone, str]]) -> tuple[str, str]:
        msg = dropped[0][1] if dropped else "no zone given"
        limit = msg.split("(", 1)[1].split(")", 1)[0] if "(" in msg else "solver"
        return limit, msg

    def _floors(self, terrain: TerrainModel, paths: np.ndarray) -> np.ndarray:
        """Altitude floors (K, N+1) from the terrain under each path's chords (K, N+1, ≥2).

        A vehicle that starts below its own floor (a survey ends a metre off the map, whose unknown
        ground reads ``unknown_clearance_m`` above the highest known terrain: above the survey's
        altitude over a yard with a house) cannot be there at once: the floors of unknown ground
        then rise from its altitude at ``CLIMB_OUT_SHARE`` of the ascent limit, while the floors
        of measured terrain stay as they are.  Refusing would leave it below them all the same."""
        floors = np.stack([terrain.knot_floor(p) for p in paths]) + self.cfg.min_clearance_m
        z0 = paths[:, 0, 2]
        below = z0 < floors[:, 0]
        if terrain.known_only is None or not below.any():
            return floors
        measured = np.stack([terrain.known_only.knot_floor(p) for p in paths[below]]) + self.cfg.min_clearance_m
        t = np.arange(paths.shape[1]) * self.cfg.dt_s
        climb = z0[below, None] + CLIMB_OUT_SHARE * self.limits.max_ascent_m_s * np.maximum(t - self.cfg.dt_s, 0.0)
        floors[below] = np.maximum(np.minimum(floors[below], climb), measured)
        return floors

    def _straight(self, pos: np.ndarray, hover: np.ndarray) -> np.ndarray:
        """Straight paths (K, N+1, 3) to each hover point (K, 3), timed as the cost will fly them: over
        the whole horizon for minimum effort, else at half the speed limits, then holding (so the
        first altitude floors sit at the knots where the solve will actually be)."""
        N, dt = self.cfg.N, self.cfg.dt_s
        if self._transit_first:
            return self._transit_then_vertical(pos, hover)
        s = np.linspace(0.0, 1.0, N + 1)[None, :]
        if self._w > 0:
            d = hover - pos[None, :]
            vz = np.where(d[:, 2] < 0, self.limits.max_descent_m_s, self.limits.max_ascent_m_s)
            t_arr = np.maximum(np.hypot(d[:, 0], d[:, 1]) / self.limits.max_speed_h_m_s, np.abs(d[:, 2]) / vz)
            t_arr = np.clip(2.0 * t_arr + 2.0 * dt, dt, N * dt)
            s = np.clip(np.arange(N + 1)[None, :] * dt / t_arr[:, None], 0.0, 1.0)
        return pos[None, None, :] + s[..., None] * (hover[:, None, :] - pos[None, None, :])

    def _transit_then_vertical(self, pos: np.ndarray, hover: np.ndarray) -> np.ndarray:
        """Reference paths (K, N+1, 3) that cross at the higher of the two altitudes and change height
        over the lower end, each leg at half its speed limit (both shortened to fit the horizon):
        across, then down to a hover point below; up, then across to one above."""
        N, dt = self.cfg.N, self.cfg.dt_s
        d = hover - pos[None, :]
        t_h = np.hypot(d[:, 0], d[:, 1]) / (0.5 * self.limits.max_speed_h_m_s)
        t_v = np.abs(d[:, 2]) / (0.5 * np.where(d[:, 2] < 0, self.limits.max_descent_m_s, self.limits.max_ascent_m_s))
        fit = np.minimum(1.0, N * dt / np.maximum(t_h + t_v, 1e-9))
        t_h, t_v = t_h * fit, t_v * fit
        t = np.arange(N + 1)[None, :] * dt
        first_h = d[:, 2] < 0
        h_start = np.where(first_h, 0.0, t_v)[:, None]
        v_start = np.where(first_h, t_h, 0.0)[:, None]
        sh = np.clip((t - h_start) / np.maximum(t_h, 1e-9)[:, None], 0.0, 1.0)
        sv = np.clip((t - v_start) / np.maximum(t_v, 1e-9)[:, None], 0.0, 1.0)
        out = np.empty((len(hover), N + 1, 3))
        out[..., :2] = pos[None, None, :2] + sh[..., None] * d[:, None, :2]
        out[..., 2] = pos[2] + sv * d[:, None, 2]
        return out

    def _solve(self, prob: TrajectoryProblem, x0: np.ndarray, hover: np.ndarray, floors: np.ndarray,
               terrain: TerrainModel, active: np.ndarray, stats: list[SolveStats],
               **kw: Any) -> tuple[ProblemSolution, np.ndarray]:
        """Solve, then raise floors to the terrain under the solved path until it clears (≤5 rounds)."""
        kw.setdefault("time_weight", self._w)
        sol = prob.solve(x0, hover, floors, self.limits, active=active, **kw)
        stats.append(sol.stats)
        if not sol.stats.success and sol.stats.warm and kw.get("mode", "sum") == "sum":
            # a warm start from an unrelated earlier plan (other zones) can stall IPOPT at its small
            # warm-start barrier: one cold retry before zones are dropped for it (the bisection's
            # minimax solves fail by design, so they are not retried)
            sol = prob.solve(x0, hover, floors, self.limits, active=active, **{**kw, "warm": False})
            stats.append(sol.stats)
        for _ in range(_FLOOR_ROUNDS):
            if not sol.stats.success:
                return sol, floors
            need = self._floors(terrain, sol.X[:, :, :3])
            low = (sol.X[:, 1:-1, 2] < need[:, 1:-1] - 1e-6) & active[:, None]
            if not low.any():
                return sol, floors
            floors = np.maximum(floors, need)
            sol = prob.solve(x0, hover, floors, self.limits, active=active, **kw)
            stats.append(sol.stats)
        fail = replace(sol.stats, success=False, return_status="altitude_floor_not_converged")
        return replace(sol, stats=fail), floors

    def _pad(self, K: int, hover: np.ndarray, floors: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = len(hover)
        idx = np.r_[np.arange(n), np.zeros(K - n, int)]
        active = np.arange(K) < n
        return hover[idx], floors[idx], active

    def _traj(self, X: np.ndarray, U: np.ndarray) -> Trajectory:
        t = np.arange(self.cfg.N + 1) * self.cfg.dt_s
        return Trajectory(t=t, pos=X[:, :3].copy(), vel=X[:, 3:].copy(), acc=np.vstack([U, np.zeros((1, 3))]))

    def diagnose(self, x0: np.ndarray, hover: np.ndarray, terrain: TerrainModel, status: str) -> LimitInfeasible:
        """Name the limit whose relaxation makes a failed single-target solve feasible."""
        if self._diag is None:
            self._diag = TrajectoryProblem(1, self.cfg.N, self.cfg.dt_s, self.settings)
        L = self.limits
        big = 1e3
        trials = (
            ("horizontal_speed", replace(L, max_speed_h_m_s=big), False),
            ("ascent_speed", replace(L, max_ascent_m_s=big), False),
            ("descent_speed", replace(L, max_descent_m_s=big), False),
            ("thrust_tilt", replace(L, tan_tilt=big, thrust_min_m_s2=1e-3, thrust_max_m_s2=big), False),
            ("altitude_floor", L, True),
            ("geofence", replace(L, geofence_radius_m=1e6), False),
        )
        floors = self._floors(terrain, self._straight(x0[:3], hover[None]))
        for name, lim, no_floor in trials:
            fl = np.full_like(floors, -np.inf) if no_floor else floors
            sol = self._diag.solve(x0, hover[None], fl, lim, warm=False, time_weight=self._w)
            if sol.stats.success:
                return LimitInfeasible(name, f"no trajectory to hover point {np.round(hover, 2).tolist()} within "
                                       f"{self.horizon_s:.1f} s under the {name.replace('_', ' ')} limit "
                                       f"(solver: {status})")
        return LimitInfeasible("solver", f"solver failed ({status}) even with each limit relaxed")

    # -- public ---------------------------------------------------------------------------
    def plan_single(self, pos_enu_m: np.ndarray, vel_enu_m_s: np.ndarray, zone: Zone, terrain: Any) -> DDTOPlan:
        """Minimum-effort trajectory to one zone's hover point (warm-started from the last solve)."""
        return self._plan([zone], pos_enu_m, vel_enu_m_s, terrain, k=1)

    def plan(self, pos_enu_m: np.ndarray, vel_enu_m_s: np.ndarray, zones: list[Zone], terrain: Any) -> DDTOPlan:
        """DDTO plan to the best ``k_max`` zones (by ``rank``); zones failing a limit are dropped."""
        return self._plan(list(zones), pos_enu_m, vel_enu_m_s, terrain, k=self.k_max)

    def _plan(self, zones: list[Zone], pos_enu_m: np.ndarray, vel_enu_m_s: np.ndarray, terrain: Any,
              k: int) -> DDTOPlan:
        """:meth:`_plan_timed` on the floors under straight paths; if no zone is left, on the floors
        under a transit at altitude, then a vertical leg (:meth:`_transit_then_vertical`): a straight
        descent that crosses unknown cells (a vent's shaft, a wall) seconds before the hover point
        pins a floor there the vehicle cannot descend from in time (held-out vent_802)."""
        try:
            return self._plan_timed(zones, pos_enu_m, vel_enu_m_s, terrain, k)
        except LimitInfeasible as exc:
            log.info("plan on straight-path floors failed (%s); floors of a transit, then a vertical leg", exc)
        self._transit_first = True
        try:
            return self._plan_timed(zones, pos_enu_m, vel_enu_m_s, terrain, k)
        finally:
            self._transit_first = False

    def _plan_timed(self, zones: list[Zone], pos_enu_m: np.ndarray, vel_enu_m_s: np.ndarray, terrain: Any,
                    k: int) -> DDTOPlan:
        """Time plus effort first; if that fails, minimum effort over the fixed horizon.

        The altitude floors are per knot (raised from the terrain under the last solved path), so a
        direct flight that meets a hill early can pin a floor the vehicle cannot climb to in time;
        the slower minimum-effort flight, whose timing the floors were built for, still clears it.
        """
        weights = (self.cfg.time_weight, 0.0) if self.cfg.time_weight > 0 else (0.0,)
        t_start = time.perf_counter()
        for i, w in enumerate(weights):
            self._w = w
            try:
                plan = self._plan_weighted(zones, pos_enu_m, vel_enu_m_s, terrain, k)
            except LimitInfeasible as exc:
                if i == len(weights) - 1:
                    raise
                log.info("time-plus-effort plan failed (%s); falling back to minimum effort", exc)
                continue
            finally:
                self._w = self.cfg.time_weight
            return replace(plan, time_weight=w, wall_s=time.perf_counter() - t_start)
        raise AssertionError("unreachable")  # the loop returns or raises

    def _plan_weighted(self, zones: list[Zone], pos_enu_m: np.ndarray, vel_enu_m_s: np.ndarray, terrain: Any,
                       k: int) -> DDTOPlan:
        t_start = time.perf_counter()
        pos = np.asarray(pos_enu_m, dtype=np.float64).reshape(3)
        vel = np.asarray(vel_enu_m_s, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))):
            raise InputError(f"vehicle state must be finite, got pos={pos} vel={vel}")
        if not zones:
            raise InputError("no zone to plan to")
        terr = as_terrain(terrain, unknown_margin_m=self.cfg.unknown_clearance_m - self.cfg.min_clearance_m)
        tg = self._targets(pos, vel, zones, terr, k)
        x0 = np.r_[pos, vel]
        stats: list[SolveStats] = []
        eps = self.cfg.ddto_epsilon
        N = self.cfg.N
        # J*: every zone on its own (slots uncoupled).  Failing zones are diagnosed and dropped.
        while True:
            n = len(tg.zones)
            prob = self.single if n == 1 else self.multi
            hover_br = tg.hover[::-1]                      # slot order: least desirable first
            floors0 = self._floors(terr, self._straight(pos, hover_br))
            hv, fl, active = self._pad(prob.K, hover_br, floors0)
            sol, fl = self._solve(prob, x0, hv, fl, terr, active, stats, mode="sum")
            if sol.stats.success:
                break
            bad = self._drop_failed(x0, tg, terr, stats, sol.stats.return_status)
            if not tg.zones:
                raise bad
        jstar = sol.costs[:n].copy()
        jref = np.r_[jstar + COST_FLOOR, np.ones(prob.K - n)]
        taus = np.zeros(max(n - 1, 0), int)
        best = sol

        def share_for(i: int, tau: int) -> np.ndarray:
            sh = np.zeros((prob.K - 1, N), bool)
            for m in range(n - 1):
                sh[m, : (taus[m] if m < i else tau)] = True
            return sh

        for i in range(n - 1):
            lo, hi = (taus[i - 1] if i else 0), N
            while hi - lo > 1:
                mid = (lo + hi) // 2
                cand, fl_c = self._solve(prob, x0, hv, fl, terr, active, stats, share=share_for(i, mid),
                                         mode="minimax", jref=jref)
                ok = cand.stats.success and bool(np.all(cand.costs[:n] <= (1 + eps) * jref[:n] * (1 + 1e-7)))
                if ok:
                    lo, best, fl = mid, cand, fl_c
                else:
                    hi = mid
            taus[i:] = lo
        if n > 1 and taus.any():
            caps = np.r_[(1 + eps) * jref[:n], np.full(prob.K - n, np.inf)]
            pol, fl_p = self._solve(prob, x0, hv, fl, terr, active, stats, share=share_for(n - 1, 0),
                                    mode="capped", jref=jref, caps=caps)
            if pol.stats.success and np.all(pol.costs[:n] <= caps[:n] * (1 + 1e-6)):
                best = pol
        elif n > 1:
            best = sol
        # back to rank order (best first): slot s holds rank-order index n-1-s
        branches, costs, defer = [], [], []
        for r in range(n):
            s = n - 1 - r
            branches.append(self._traj(best.X[s], best.U[s]))
            costs.append(float(best.costs[s]))
            defer.append(int(N if n == 1 else taus[min(s, n - 2)]))
        return DDTOPlan(
            zones=tuple(tg.zones), branches=tuple(branches), deferral_knots=tuple(defer),
            trunk_knots=int(N if n == 1 else taus[0]), costs=tuple(costs),
            optimal_costs=tuple(float(j) for j in jstar[::-1]), epsilon=eps, stats=tuple(stats),
            wall_s=time.perf_counter() - t_start, dropped=tuple(tg.dropped),
        )

    def _drop_failed(self, x0: np.ndarray, tg: _Targets, terr: TerrainModel, stats: list[SolveStats],
                     status: str) -> LimitInfeasible:
        """Solve each zone alone; drop those that fail, with the diagnosed limit. Returns the first error."""
        keep_z, keep_h, first = [], [], None
        for z, h in zip(tg.zones, tg.hover, strict=True):
            fl = self._floors(terr, self._straight(x0[:3], h[None]))
            sol, _ = self._solve(self.single, x0, h[None], fl, terr, np.ones(1, bool), stats, mode="sum", warm=False)
            if sol.stats.success:
                keep_z.append(z)
                keep_h.append(h)
                continue
            err = self.diagnose(x0, h, terr, sol.stats.return_status)
            log.info("dropping zone rank %d: %s", z.rank, err)
            tg.dropped.append((z, str(err)))
            first = first or err
        if first is None:   # all solve alone but not together: should not happen (uncoupled slots)
            first = LimitInfeasible("solver", f"joint solve failed ({status}) though each zone solves alone")
            keep_z, keep_h = keep_z[:1], keep_h[:1]
        tg.zones, tg.hover = keep_z, np.array(keep_h).reshape(-1, 3)
        return first
