"""The landing-trajectory optimal control problem, built once per (K, N, Δt) and solved many times.

One CasADi ``nlpsol`` (IPOPT) of fixed structure holds K target *slots*, each a full trajectory of
N ZOH intervals from the current state to a hover point.  Every runtime quantity enters at solve
time: the initial state, hover points, altitude floors, speed/thrust/geofence limits, the ZOH
velocity and thrust boxes (all as variable or constraint bounds), the tilt cone, reference costs
and objective weights (as NLP parameters ``p``), the active-slot mask and the trunk-sharing pattern
(as constraint bounds).  Solves warm-start from the previous primal/dual solution and return the
solver's statistics.

Cost of slot j, time plus effort: ``J_j = Δt Σ_k ||u_jk||² + w_time Δt Σ_k d_jk`` — the **square**
of the commanded acceleration (thrust per unit mass minus gravity) integrated over the horizon, in
(m/s²)²·s, plus ``w_time`` times the distance still to go, ``d_jk = ||p_jk - p_jN||`` (smoothed as
``sqrt(d² + δ²) - δ``), integrated over time, in m·s.  The second term is what makes the horizon
free in effect: every second spent away from the hover point costs, so the vehicle heads straight
for it, arrives as early as the speed/thrust limits and the effort weight allow, and holds there
for the rest of the N·Δt knots (``w_time = 0`` is the old minimum-effort, fixed-arrival-time
problem, which swings wide to use the whole horizon).  Gravity is left out so that ``ε`` in
``J ≤ (1+ε) J*`` compares manoeuvring, not the (constant) hover load.
Thrust per mass ``T = u + g e_z`` obeys: ``T_z ≥ T_min`` (the convex form of the lower bound,
which implies ``||T|| ≥ T_min``), ``||T|| ≤ T_max``, ``||T_xy|| ≤ tan(θ) T_z`` (tilt cone).
Both terms are convex, so the problem stays convex and IPOPT's answer is the global optimum.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Literal

import casadi as ca
import numpy as np

from perception.config import PlannerConfig
from perception.errors import InputError
from planner.dynamics import GRAVITY_M_S2, zoh

__all__ = ["Limits", "SolverSettings", "SolveStats", "ProblemSolution", "TrajectoryProblem", "DIST_SMOOTH_M",
           "decaying_limit"]

_INF = np.inf

#: δ (m) smoothing the distance-to-go at the hover point, where ``||·||`` is not differentiable.
DIST_SMOOTH_M = 1.0


def decaying_limit(limit: float, now: float, brake_m_s2: float, t_s: np.ndarray) -> np.ndarray:
    """Bound per knot time ``t_s`` on a speed that is ``now`` at t = 0: ``limit``, or — when the
    vehicle is already faster (a survey flown at 8 m/s ends above a 6 m/s limit) — what braking at
    ``brake_m_s2`` leaves of ``now`` until it is back under the limit.  Without this the first knots'
    bound cannot be met from the current state and no trajectory exists."""
    return np.maximum(limit, now - brake_m_s2 * np.asarray(t_s, dtype=np.float64))


@dataclass(frozen=True)
class Limits:
    """Vehicle and safety limits in SI units (speeds m/s, thrust per mass m/s², radius m)."""

    max_speed_h_m_s: float
    max_ascent_m_s: float
    max_descent_m_s: float
    tan_tilt: float
    thrust_min_m_s2: float
    thrust_max_m_s2: float
    geofence_radius_m: float

    @classmethod
    def from_config(cls, cfg: PlannerConfig) -> Limits:
        return cls(
            max_speed_h_m_s=cfg.max_speed_h_m_s, max_ascent_m_s=cfg.max_ascent_m_s,
            max_descent_m_s=cfg.max_descent_m_s, tan_tilt=float(np.tan(np.radians(cfg.max_tilt_deg))),
            thrust_min_m_s2=cfg.min_thrust_g * GRAVITY_M_S2, thrust_max_m_s2=cfg.max_thrust_g * GRAVITY_M_S2,
            geofence_radius_m=cfg.geofence_radius_m,
        )


@dataclass(frozen=True)
class SolverSettings:
    """IPOPT options that the problem passes through (and that tests verify take effect)."""

    max_iter: int = 300
    tol: float = 1e-8
    print_level: int = 0
    linear_solver: str = "mumps"
    warm_start: bool = True

    def __post_init__(self) -> None:
        if self.max_iter < 1 or not self.tol > 0 or not 0 <= self.print_level <= 12:
            raise InputError(f"bad solver settings max_iter={self.max_iter} tol={self.tol} "
                             f"print_level={self.print_level}")


@dataclass(frozen=True)
class SolveStats:
    """One solver call: IPOPT's return status and iteration count, our wall time (s)."""

    solver: str
    success: bool
    return_status: str
    iter_count: int
    wall_s: float
    warm: bool
    objective: float


@dataclass(frozen=True)
class ProblemSolution:
    """Raw solution: states ``X`` (K, N+1, 6), controls ``U`` (K, N, 3), costs (K,), minimax t."""

    X: np.ndarray
    U: np.ndarray
    costs: np.ndarray
    t_minimax: float
    stats: SolveStats


class TrajectoryProblem:
    """K-slot trajectory NLP of fixed structure; see the module docstring for the model."""

    def __init__(self, K: int, N: int, dt_s: float, settings: SolverSettings | None = None) -> None:
        if K < 1 or N < 3:
            raise InputError(f"trajectory problem needs K >= 1 and N >= 3, got K={K} N={N}")
        self.K, self.N, self.dt_s = int(K), int(N), float(dt_s)
        self.settings = settings or SolverSettings()
        A, B = zoh(self.dt_s)
        g = GRAVITY_M_S2
        nx_slot = 6 * (N + 1) + 3 * N
        self.nx = K * nx_slot + 1
        w = ca.SX.sym("w", self.nx)
        p = ca.SX.sym("p", 3 + 2 * K)          # [tan_tilt, w_t, w_time, jref(K), weight(K)]
        tan_tilt, w_t, w_time, jref, weight = p[0], p[1], p[2], p[3:3 + K], p[3 + K:]
        t_var = w[-1]
        Xs, Us, costs = [], [], []
        for j in range(K):
            off = j * nx_slot
            Xs.append(ca.reshape(w[off:off + 6 * (N + 1)], 6, N + 1))
            Us.append(ca.reshape(w[off + 6 * (N + 1):off + nx_slot], 3, N))
        rows: list[ca.SX] = []
        kinds: list[tuple[str, int, int]] = []   # (kind, slot, count) in row order

        def add(kind: str, j: int, expr: ca.SX) -> None:
            rows.append(ca.vec(expr))
            kinds.append((kind, j, int(expr.numel())))

        for j in range(K):
            X, U = Xs[j], Us[j]
            T = U + ca.DM([0.0, 0.0, g])
            add("dyn", j, X[:, 1:] - (ca.DM(A) @ X[:, :-1] + ca.DM(B) @ U))
            add("thrust_max", j, ca.sum1(T**2))
            add("tilt", j, ca.sqrt(T[0, :] ** 2 + T[1, :] ** 2 + 1e-10) - tan_tilt * T[2, :])
            add("speed_h", j, X[3, 1:N] ** 2 + X[4, 1:N] ** 2)
            add("geofence", j, X[0, 1:N] ** 2 + X[1, 1:N] ** 2)
            togo = X[:3, 1:] - ca.repmat(X[:3, N], 1, N)
            dist = ca.sqrt(ca.sum1(togo**2) + DIST_SMOOTH_M**2) - DIST_SMOOTH_M
            J = self.dt_s * ca.sumsqr(U) + w_time * self.dt_s * ca.sum2(dist)
            costs.append(J)
            add("cost", j, J - t_var * jref[j])
        for j in range(K - 1):
            add("share", j, Us[j] - Us[j + 1])
        g_all = ca.vertcat(*rows)
        f = w_t * t_var + sum(weight[j] * costs[j] for j in range(K))
        nlp = {"x": w, "p": p, "f": f, "g": g_all}
        self._offsets = {}
        r = 0
        for kind, j, n in kinds:
            self._offsets[(kind, j)] = (r, r + n)
            r += n
        self.ng = r
        self._nx_slot = nx_slot
        self._cost_fn = ca.Function("costs", [w, p], [ca.vertcat(*costs)])
        s = self.settings
        base: dict[str, Any] = {  # casadi's option type is a private alias in its stub
            "ipopt.max_iter": s.max_iter, "ipopt.tol": s.tol, "ipopt.print_level": s.print_level,
            "ipopt.linear_solver": s.linear_solver, "ipopt.sb": "yes", "print_time": False,
            "ipopt.mu_strategy": "adaptive"}
        self.solver_options = dict(base)
        self._cold = ca.nlpsol("ddto_cold", "ipopt", nlp, base)
        warm = dict(base)
        warm.update({"ipopt.warm_start_init_point": "yes", "ipopt.warm_start_bound_push": 1e-8,
                     "ipopt.warm_start_mult_bound_push": 1e-8, "ipopt.warm_start_slack_bound_push": 1e-8,
                     "ipopt.mu_init": 1e-6})
        self.warm_solver_options = warm
        self._warm = ca.nlpsol("ddto_warm", "ipopt", nlp, warm)
        self._last: dict[str, np.ndarray] | None = None

    # -- layout helpers -------------------------------------------------------------------
    def _slot(self, a: np.ndarray, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Views (N+1, 6) states and (N, 3) controls of slot j inside a flat vector ``a``."""
        off = j * self._nx_slot
        N = self.N
        X = a[off:off + 6 * (N + 1)].reshape(N + 1, 6)
        U = a[off + 6 * (N + 1):off + self._nx_slot].reshape(N, 3)
        return X, U

    def reset_warm_start(self) -> None:
        """Forget the last solution; the next solve is cold."""
        self._last = None

    def initial_guess(self, x0: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """Straight-line constant-velocity primal guess (flat vector)."""
        w = np.zeros(self.nx)
        s = np.linspace(0.0, 1.0, self.N + 1)[:, None]
        T = self.N * self.dt_s
        for j in range(self.K):
            X, _ = self._slot(w, j)
            X[:, :3] = x0[:3] + s * (targets[j] - x0[:3])
            X[1:-1, 3:] = (targets[j] - x0[:3]) / T
            X[0, 3:] = x0[3:]
        return w

    # -- solve ----------------------------------------------------------------------------
    def solve(self, x0: np.ndarray, targets: np.ndarray, floors: np.ndarray, limits: Limits, *,
              active: np.ndarray | None = None, share: np.ndarray | None = None,
              mode: Literal["sum", "minimax", "capped"] = "sum", jref: np.ndarray | None = None,
              caps: np.ndarray | None = None, warm: bool | None = None,
              time_weight: float = 0.0) -> ProblemSolution:
        """Solve for all slots at once.

        ``x0`` (6,) current state; ``targets`` (K, 3) hover points; ``floors`` (K, N+1) lowest
        allowed z per knot (knots 1..N-1 used); ``active`` (K,) bool; ``share`` (K-1, N) bool —
        slot j and j+1 use identical controls at interval k where True.  ``mode``: ``sum``
        minimises Σ J_j; ``minimax`` minimises t with J_j ≤ t·jref_j; ``capped`` minimises
        Σ J_j/jref_j with J_j ≤ caps_j.  Inactive slots carry no coupling and a tiny weight.
        ``time_weight`` is ``w_time`` of the cost (0: minimum effort over the fixed horizon).
        """
        if not (np.isfinite(time_weight) and time_weight >= 0):
            raise InputError(f"time_weight must be finite and >= 0, got {time_weight}")
        K, N = self.K, self.N
        x0 = np.asarray(x0, dtype=np.float64).reshape(6)
        targets = np.asarray(targets, dtype=np.float64).reshape(K, 3)
        floors = np.asarray(floors, dtype=np.float64).reshape(K, N + 1)
        active = np.ones(K, bool) if active is None else np.asarray(active, bool).reshape(K)
        share = np.zeros((K - 1, N), bool) if share is None else np.asarray(share, bool).reshape(K - 1, N)
        jref = np.ones(K) if jref is None else np.asarray(jref, dtype=np.float64).reshape(K)
        g = GRAVITY_M_S2
        lbx, ubx = np.full(self.nx, -_INF), np.full(self.nx, _INF)
        lbg, ubg = np.full(self.ng, -_INF), np.full(self.ng, _INF)
        t_knots = self.dt_s * np.arange(1, N)
        brake = 0.5 * g * limits.tan_tilt  # m/s², half what the tilt limit allows at hover thrust
        speed_h_bound = decaying_limit(limits.max_speed_h_m_s, float(np.hypot(x0[3], x0[4])), brake, t_knots)
        ascent_bound = decaying_limit(limits.max_ascent_m_s, float(x0[5]), brake, t_knots)
        descent_bound = decaying_limit(limits.max_descent_m_s, float(-x0[5]), brake, t_knots)
        for j in range(K):
            for a in (lbx, ubx):
                X, U = self._slot(a, j)
                X[0] = x0
                X[N, :3], X[N, 3:] = targets[j], 0.0
            Xl, Ul = self._slot(lbx, j)
            Xu, Uu = self._slot(ubx, j)
            Xl[1:N, 2] = floors[j, 1:N]
            Xl[1:N, 5], Xu[1:N, 5] = -descent_bound, ascent_bound
            Ul[:, :2], Uu[:, :2] = -limits.thrust_max_m_s2, limits.thrust_max_m_s2
            Ul[:, 2], Uu[:, 2] = limits.thrust_min_m_s2 - g, limits.thrust_max_m_s2 - g
            self._set(lbg, ubg, "dyn", j, 0.0, 0.0)
            self._set(lbg, ubg, "thrust_max", j, -_INF, limits.thrust_max_m_s2**2)
            self._set(lbg, ubg, "tilt", j, -_INF, 0.0)
            r0, r1 = self._offsets[("speed_h", j)]
            lbg[r0:r1], ubg[r0:r1] = -_INF, speed_h_bound**2
            self._set(lbg, ubg, "geofence", j, -_INF, limits.geofence_radius_m**2)
            if active[j] and mode == "minimax":
                self._set(lbg, ubg, "cost", j, -_INF, 0.0)
            elif active[j] and mode == "capped" and caps is not None:
                self._set(lbg, ubg, "cost", j, -_INF, float(caps[j]))
        for j in range(K - 1):
            on = share[j] & active[j] & active[j + 1]
            r0, r1 = self._offsets[("share", j)]
            m = np.repeat(on, 3)   # rows are vec(3, N): column-major, 3 per interval
            lbg[r0:r1] = np.where(m, 0.0, -_INF)
            ubg[r0:r1] = np.where(m, 0.0, _INF)
        lbx[-1] = 0.0
        ubx[-1] = _INF if mode == "minimax" else 0.0
        weight = np.where(active, 1.0, 1e-3)
        if mode != "sum":
            weight = weight / np.maximum(jref, 1e-9)
        if mode == "minimax":
            weight = weight * 1e-3
        p = np.concatenate([[limits.tan_tilt, 1.0 if mode == "minimax" else 0.0, time_weight], jref, weight])
        use_warm = self.settings.warm_start if warm is None else warm
        args = dict(p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        if use_warm and self._last is not None:
            solver = self._warm
            args.update(x0=self._last["x"], lam_x0=self._last["lam_x"], lam_g0=self._last["lam_g"])
        else:
            solver = self._cold
            use_warm = False
            guess = self.initial_guess(x0, targets)
            guess[-1] = 1.0 if mode == "minimax" else 0.0
            args.update(x0=np.clip(guess, lbx, ubx))
        t0 = time.perf_counter()
        res = solver(**args)
        wall = time.perf_counter() - t0
        st = solver.stats()
        w = np.asarray(res["x"]).ravel()
        stats = SolveStats(solver="ipopt", success=bool(st["success"]), return_status=str(st["return_status"]),
                           iter_count=int(st["iter_count"]), wall_s=wall, warm=use_warm,
                           objective=float(res["f"]))
        if stats.success:
            self._last = {"x": w, "lam_x": np.asarray(res["lam_x"]).ravel(),
                          "lam_g": np.asarray(res["lam_g"]).ravel()}
        X = np.stack([self._slot(w, j)[0] for j in range(K)])
        U = np.stack([self._slot(w, j)[1] for j in range(K)])
        costs = np.asarray(self._cost_fn(w, p)).ravel()
        return ProblemSolution(X=X.copy(), U=U.copy(), costs=costs, t_minimax=float(w[-1]), stats=stats)

    def _set(self, lbg: np.ndarray, ubg: np.ndarray, kind: str, j: int, lo: float, hi: float) -> None:
        r0, r1 = self._offsets[(kind, j)]
        lbg[r0:r1], ubg[r0:r1] = lo, hi
