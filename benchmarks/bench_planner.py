"""Planner speed: single-target IPOPT (cold/warm) vs the OSQP QP approximation, and the DDTO stack.

Run: ``python benchmarks/bench_planner.py``.  Prints wall times (median / p95 over repeats), IPOPT
iterations, the DDTO deferral indices and its total cost against K independent single-target plans
(Σ J*, the baseline).  Targets on 2 cores: warm single ≤ 50 ms, whole DDTO stack K=3 ≤ 1 s.

First it prints path directness: path length (the exact ZOH path, start → final hover point) over
the straight-line distance, for the standard cases, with today's time-plus-effort cost against the
fixed-horizon minimum-effort solution (``time_weight = 0``, the baseline) in the same run, plus the
arrival time (the path stays within 0.5 m of the hover point from then on).  Target ≤ 1.3 in the
normal case (a DDTO plan to 3 zones from the end of a survey leg).
"""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np

from perception.config import PlannerConfig
from perception.types import Zone
from planner.ddto import DDTOPlanner
from planner.dynamics import sample_zoh
from planner.qp_problem import QPTrajectoryProblem
from planner.terrain import as_terrain
from planner.trajectory_problem import Limits, TrajectoryProblem
from planner.waypoints import settle_index


def _grid() -> SimpleNamespace:
    xs = -100 + (np.arange(600) + 0.5) * 0.5
    X, Y = np.meshgrid(xs, xs)
    h = 14.0 * np.exp(-((X - 40) ** 2 + (Y - 10) ** 2) / (2 * 8.0**2)) + 0.02 * X
    return SimpleNamespace(x0=-100.0, y0=-100.0, res=0.5, height=h, known=np.ones_like(h, bool))


def _zones(k: int) -> list[Zone]:
    rng = np.random.default_rng(7)
    base = np.array([85.0, 20.0])
    out = []
    for r in range(k):
        xy = base + rng.uniform(-12, 12, 2)
        out.append(Zone(rank=r, xyz=np.r_[xy, 0.02 * xy[0]], T=0.9, J=0.9 - 0.05 * r, reachable=True))
    return out


def _flat() -> SimpleNamespace:
    h = np.zeros((400, 400))
    return SimpleNamespace(x0=-100.0, y0=-100.0, res=0.5, height=h, known=np.ones_like(h, bool))


def directness(traj, hover: np.ndarray) -> tuple[float, float]:
    """``(path length / straight-line distance, arrival s)`` of a branch to ``hover`` (3,)."""
    t, p, _ = sample_zoh(traj.t, traj.pos, traj.vel, traj.acc, 20)
    length = float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
    return length / float(np.linalg.norm(hover - p[0])), float(t[settle_index(p, 0.5)])


#: (name, terrain, start position, start velocity, zones): the standard cases.
CASES = (
    ("at rest, zone 25 m S", _flat, (0, 0, 20), (0, 0, 0), ((3, -25, 0),)),
    ("leg 3 m/s N, zone 23 m S", _flat, (0, 0, 20), (0, 3, 0), ((0, -23, 0),)),
    ("over 14 m hill, 85 m E", _grid, (0, 0, 30), (0, 0, 0), ((85, 20, 1.7),)),
    ("normal: DDTO K=3, leg 3 m/s E", _flat, (0, 0, 20), (3, 0, 0), ((3, -25, 0), (-6, -20, 0), (8, -18, 0))),
    # as the culvert synth scene (seed 3) leaves its survey: close zones 2 m apart, 10 m behind
    ("DDTO K=3 2 m apart, 3.3 m/s N", _flat, (3.2, 12.6, 19.8), (-0.6, 3.3, 0.4),
     ((1.4, 2.4, 2.9), (1.4, 4.4, 3.0), (1.6, 0.4, 2.8))),
)


def bench_directness() -> None:
    print("path length / straight line (start -> hover point), arrival s: fixed horizon (w_time 0) vs "
          f"time + effort (w_time {PlannerConfig().time_weight})")
    for name, terrain, p0, v0, zs in CASES:
        zones = [Zone(rank=i + 1, xyz=np.asarray(z, float), T=0.9, J=0.9, reachable=True) for i, z in enumerate(zs)]
        cols = []
        for w in (0.0, PlannerConfig().time_weight):
            cfg = PlannerConfig(time_weight=w)
            plan = DDTOPlanner(cfg, k_max=len(zones)).plan(np.asarray(p0, float), np.asarray(v0, float), zones,
                                                           terrain())
            d = [directness(b, z.xyz + [0, 0, cfg.hover_height_m]) for b, z in zip(plan.branches, plan.zones,
                                                                                  strict=True)]
            cols.append(" ".join(f"{r:.3f}@{a:4.1f}s" for r, a in d)
                        + (f" (fell back to w {plan.time_weight})" if plan.time_weight != w else "")
                        + f" {1e3 * plan.wall_s:5.0f} ms")
        print(f"  {name:31s} fixed {cols[0]:44s} | direct {cols[1]}")


def _ms(a: list[float]) -> str:
    a = np.asarray(a) * 1e3
    return f"median {np.median(a):7.1f} ms  p95 {np.percentile(a, 95):7.1f} ms"


def bench_single(N: int = 30, reps: int = 30) -> None:
    cfg = PlannerConfig(N=N, dt_s=1.0)
    lim = Limits.from_config(cfg)
    terr = as_terrain(_grid())
    zone = _zones(1)[0]
    hover = zone.xyz + [0, 0, cfg.hover_height_m]
    t0 = time.perf_counter()
    planner = DDTOPlanner(cfg, k_max=1)
    print(f"single target N={N}: build {1e3 * (time.perf_counter() - t0):.0f} ms (IPOPT cold+warm solvers)")
    cold, warm, it_c, it_w = [], [], [], []
    rng = np.random.default_rng(0)
    for i in range(reps):
        pos = np.array([0.0, 0.0, 30.0]) + rng.normal(0, 1.0, 3) * (i > 0)
        planner.single.reset_warm_start()
        p = planner.plan_single(pos, np.zeros(3), zone, terr)
        cold.append(p.wall_s)
        it_c.append(sum(s.iter_count for s in p.stats))
        p = planner.plan_single(pos + [0.5, 0.2, 0.0], [0.5, 0.2, 0.0], zone, terr)   # replan a step later
        warm.append(p.wall_s)
        it_w.append(sum(s.iter_count for s in p.stats))
    print(f"  IPOPT plan cold : {_ms(cold)}  iters {np.mean(it_c):.1f}")
    print(f"  IPOPT plan warm : {_ms(warm)}  iters {np.mean(it_w):.1f}   (target <= 50 ms)")
    # raw solver, flat floors, IPOPT vs OSQP on the same inputs
    ip = TrajectoryProblem(1, N, cfg.dt_s)
    qp = QPTrajectoryProblem(N, cfg.dt_s)
    fl = np.full(N + 1, 3.0)
    res = {"ipopt cold": [], "ipopt warm": [], "osqp cold": [], "osqp warm": []}
    costs = {"ipopt": [], "osqp": []}
    for _ in range(reps):
        x0 = np.r_[0.0, 0.0, 30.0, rng.normal(0, 1.5, 3)]
        for warm_flag in (False, True):
            tag = "warm" if warm_flag else "cold"
            if not warm_flag:
                ip.reset_warm_start()
                qp._last = None
            s = ip.solve(x0, hover[None], fl[None], lim, warm=warm_flag)
            res[f"ipopt {tag}"].append(s.stats.wall_s)
            _, _, J, st = qp.solve(x0, hover, fl, lim, warm=warm_flag)
            res[f"osqp {tag}"].append(st.wall_s)
            if warm_flag:
                costs["ipopt"].append(float(s.costs[0]))
                costs["osqp"].append(J)
    for k, v in res.items():
        print(f"  raw {k:10s}: {_ms(v)}")
    gap = np.array(costs["osqp"]) / np.array(costs["ipopt"]) - 1
    print(f"  OSQP (8-gon inner cones) cost vs IPOPT (exact cones): mean {100 * gap.mean():+.3f} %, "
          f"max {100 * gap.max():+.3f} %")


def bench_ddto(K: int, N: int = 35, reps: int = 8, time_weight: float | None = None) -> None:
    cfg = PlannerConfig(N=N, dt_s=1.0)
    if time_weight is not None:
        cfg = cfg.model_copy(update={"time_weight": time_weight})
    terr = as_terrain(_grid())
    zones = _zones(K)
    t0 = time.perf_counter()
    planner = DDTOPlanner(cfg, k_max=K)
    build = time.perf_counter() - t0
    walls, solves = [], []
    rng = np.random.default_rng(1)
    plan = None
    for i in range(reps):
        pos = np.array([0.0, 0.0, 30.0]) + rng.normal(0, 0.5, 3) * (i > 0)
        plan = planner.plan(pos, np.zeros(3), zones, terr)
        walls.append(plan.wall_s)
        solves.append(plan.n_solves)
    assert plan is not None
    t_ind = time.perf_counter()
    for z in zones:
        planner.plan_single(np.array([0.0, 0.0, 30.0]), np.zeros(3), z, terr)
    t_ind = time.perf_counter() - t_ind
    print(f"DDTO K={K} N={N} dt={cfg.dt_s}s eps={cfg.ddto_epsilon} w_time={cfg.time_weight}: "
          f"build {1e3 * build:.0f} ms; "
          f"first (cold) {1e3 * walls[0]:.0f} ms; then {_ms(walls[1:])}; solves/plan {np.mean(solves):.1f}"
          + ("   (target <= 1 s)" if K == 3 else ""))
    print(f"  deferral (trunk) tau = {plan.trunk_knots} of {N} intervals = {plan.trunk_knots * cfg.dt_s:.0f} s; "
          f"per zone (rank order) {plan.deferral_knots}")
    print(f"  cost DDTO sum {plan.total_cost:.3f} vs {K} independent plans sum J* {plan.independent_cost:.3f} "
          f"(+{100 * (plan.total_cost / plan.independent_cost - 1):.1f} %); K independent solves {1e3 * t_ind:.0f} ms")
    print("  per zone J/J*: " + ", ".join(f"{c / j:.3f}" for c, j in zip(plan.costs, plan.optimal_costs, strict=True)))


if __name__ == "__main__":
    bench_directness()
    bench_single()
    bench_ddto(3, time_weight=0.0)  # the fixed-horizon baseline
    bench_ddto(3)
    bench_ddto(5)
