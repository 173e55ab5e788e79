"""Zone selection + UGV paths on a 400x400 grid (K = 5) against a naive baseline, in one run.

Ours: :func:`planner.zones.rank_zones` — footprint erosion with a disk kernel (OpenCV), J ranking,
greedy separation, one scikit-image MCP search from the entrance, tracebacks, smoothing, checks.
Baseline: the same rules written the obvious way — a Python loop over candidate cells checking
every footprint offset, a Python greedy suppression, and a scipy.sparse.csgraph Dijkstra (one
multi-source run) over an explicitly built 8-connected graph.  Target: ours <= 0.2 s on 2 cores.

Run: ``python benchmarks/bench_zones.py [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse import csgraph

from perception.bev import BevGrid
from perception.config import TraversabilityConfig, ZoneConfig
from perception.traversability import traversability_from_grid
from perception.types import TraversabilityMap
from planner.reachability import (
    _inflation_m,
    blocked_cells,
    entrance_distance_m,
    passable_cells,
    path_length_m,
    smooth_path,
    ugv_cost,
)
from planner.zones import rank_zones, zone_score


def scene(n: int = 400, res: float = 0.25, seed: int = 0) -> tuple[TraversabilityMap, np.ndarray]:
    """A 100 m field: rolling grass/soil, scattered rocks and bushes, a creek with a ford, and a
    culvert opening in a headwall near the middle."""
    rng = np.random.default_rng(seed)
    h = ndimage.gaussian_filter(rng.normal(size=(n, n)), 25) * 40.0
    cls = np.where(ndimage.gaussian_filter(rng.normal(size=(n, n)), 8) > 0, 3, 2).astype(np.uint8)
    ii, jj = np.mgrid[:n, :n]
    for _ in range(60):
        ci, cj, r = rng.integers(0, n), rng.integers(0, n), rng.uniform(1.0, 5.0)
        cls[np.hypot(ii - ci, jj - cj) < r] = rng.choice([5, 7])
    creek = np.abs(jj - 260 - 15 * np.sin(ii / 30.0)) < 6
    creek &= ~((ii > 300) & (ii < 320))  # a ford
    cls[creek] = 6
    cls[195:205, 185:215] = 8  # headwall
    cls[195:201, 197:203] = 10  # culvert opening
    grid = BevGrid(0.0, 0.0, res, np.ones((n, n), dtype=np.int64), h, cls, np.full((n, n), 0.95))
    target = np.array([50.0, 49.4, 0.0])
    return traversability_from_grid(grid, TraversabilityConfig()), target


def naive(tmap: TraversabilityMap, target: np.ndarray, cfg: ZoneConfig) -> tuple[list, int]:
    """The baseline: Python footprint loop, Python greedy suppression, csgraph Dijkstra, same checks."""
    res = tmap.res
    rows, cols = tmap.shape
    R = int(np.floor(cfg.footprint_radius_m / res + 1e-9))
    offs = [(di, dj) for di in range(-R, R + 1) for dj in range(-R, R + 1)
            if np.hypot(di * res, dj * res) <= cfg.footprint_radius_m + 1e-9]
    xc, yc = tmap.cell_centres()
    cands = []
    for i in range(rows):
        for j in range(cols):
            d = float(np.hypot(xc[j] - target[0], yc[i] - target[1]))
            if d > cfg.r_max_m or tmap.clearance[i, j] < cfg.footprint_radius_m + 0.5 * res:
                continue
            ok, total = True, 0.0
            for di, dj in offs:
                a, b = i + di, j + dj
                if not (0 <= a < rows and 0 <= b < cols) or not tmap.known[a, b] or tmap.T[a, b] < cfg.T_th:
                    ok = False
                    break
                total += tmap.T[a, b]
            if ok:
                t = total / len(offs)
                cands.append((-float(zone_score(t, d, cfg)), d, i, j, t))
    cands.sort()
    picks: list[tuple] = []
    for c in cands:
        if len(picks) == cfg.top_k:
            break
        if all(np.hypot(xc[c[3]] - xc[p[3]], yc[c[2]] - yc[p[2]]) >= cfg.separation_m for p in picks):
            picks.append(c)
    # Dijkstra over an explicit 8-connected graph, edge weight = mean cell cost x step length.
    blocked = blocked_cells(tmap, cfg)
    passable, dist = passable_cells(blocked, res, cfg)
    cost = ugv_cost(tmap.T, passable, dist, _inflation_m(cfg, res)) * res
    idx = np.arange(rows * cols).reshape(rows, cols)
    src, dst, w = [], [], []
    for di, dj in ((0, 1), (1, 0), (1, 1), (1, -1)):
        i0, i1, j0, j1 = max(0, -di), rows - max(0, di), max(0, -dj), cols - max(0, dj)
        a = idx[i0:i1, j0:j1].ravel()
        b = idx[i0 + di:i1 + di, j0 + dj:j1 + dj].ravel()
        ww = 0.5 * (cost.ravel()[a] + cost.ravel()[b]) * np.hypot(di, dj)
        ok = np.isfinite(ww)
        src += [a[ok], b[ok]]
        dst += [b[ok], a[ok]]
        w += [ww[ok], ww[ok]]
    g = sparse.csr_matrix((np.concatenate(w), (np.concatenate(src), np.concatenate(dst))), shape=(rows * cols,) * 2)
    goal = passable & (entrance_distance_m(tmap, target[:2]) <= cfg.entrance_approach_m)
    distances, pred, _ = csgraph.dijkstra(g, indices=idx[goal], min_only=True, return_predecessors=True)
    out = []
    for _, _, i, j, _ in picks:
        node = idx[i, j]
        if not np.isfinite(distances[node]):
            out.append((i, j, False, float("nan")))
            continue
        cells = [node]
        while pred[cells[-1]] >= 0:
            cells.append(pred[cells[-1]])
        rc = np.array(np.unravel_index(cells, (rows, cols))).T
        xy = np.stack([xc[rc[:, 1]], yc[rc[:, 0]]], axis=1)
        s = smooth_path(xy, 0.5, 0.5 * res)
        out.append((i, j, path_length_m(s) <= cfg.ugv_max_path_m, path_length_m(s)))
    return out, len(cands)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    tmap, target = scene()
    cfg = ZoneConfig(top_k=5)
    rank_zones(tmap, target, cfg)  # warm-up (imports, allocations)
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        sel = rank_zones(tmap, target, cfg)
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    base, n_base = naive(tmap, target, cfg)
    t_base = time.perf_counter() - t0
    ours = np.median(times)
    print(f"grid {tmap.shape[0]}x{tmap.shape[1]} @ {tmap.res} m, K={cfg.top_k}, r_max={cfg.r_max_m} m, "
          f"{sel.n_candidates} candidates (baseline {n_base})")
    print(f"ours     : {ours * 1e3:8.1f} ms (median of {args.repeats}; "
          + ", ".join(f"{k} {v * 1e3:.1f}" for k, v in sel.timings_s.items()) + " ms)")
    print(f"baseline : {t_base * 1e3:8.1f} ms (Python footprint loop + csgraph Dijkstra)")
    print(f"speed-up : {t_base / ours:8.1f}x   target <= 200 ms: {'met' if ours <= 0.2 else 'MISSED'}")
    for z in sel.zones:
        print(f"  rank {z.rank}: xyz ({z.xyz[0]:.2f}, {z.xyz[1]:.2f}) T {z.T:.3f} J {z.J:.3f} "
              f"reachable {z.reachable} path {z.ugv_path_m:.1f} m {z.reason}")
    same = [(int(np.floor(z.xyz[1] / tmap.res)), int(np.floor(z.xyz[0] / tmap.res))) for z in sel.zones[: cfg.top_k]]
    print(f"  baseline picks the same top-{cfg.top_k} cells: {same == [(b[0], b[1]) for b in base]}")


if __name__ == "__main__":
    main()
