"""Straightforward per-cell reference of the traversability layers (paper eqs. 8–15, the
geometric veto and the product fusion of issue 18).

Deliberately naive — Python loops over points and cells, two-pass statistics, ``np.linalg.eigh``
per cell, brute-force nearest occupied cell — so it shares no code path with the vectorised
:mod:`perception.traversability`.  Used by the tests (layer-by-layer agreement to 1e-6) and by
``bench_traversability.py`` as the speed baseline.  Same conventions: rows along +y, cols along +x,
slope in degrees, unknown cells NaN height/slope/roughness and 0 scores.
"""

from __future__ import annotations

import math

import numpy as np

from perception.config import TraversabilityConfig

__all__ = ["reference_layers"]


def _ramp_down(v: float, soft: float, hard: float) -> float:
    if math.isnan(v) or v >= hard:
        return 0.0
    if v <= soft:
        return 1.0
    return (hard - v) / (hard - soft)


def _ramp_up(v: float, hard: float, soft: float) -> float:
    if math.isnan(v) or v <= hard:
        return 0.0
    if v >= soft:
        return 1.0
    return (v - hard) / (soft - hard)


def reference_layers(
    xyz: np.ndarray,
    class_id: np.ndarray,
    conf: np.ndarray,
    x0: float,
    y0: float,
    rows: int,
    cols: int,
    cfg: TraversabilityConfig,
) -> dict[str, np.ndarray]:
    """Every ``maps.npz`` layer of the points ``xyz`` (N, 3) on the window (x0, y0, rows, cols) at cfg.d_res."""
    res = cfg.d_res
    cells: dict[tuple[int, int], list[int]] = {}
    for n in range(len(xyz)):
        j = math.floor((xyz[n, 0] - x0) / res)
        i = math.floor((xyz[n, 1] - y0) / res)
        if 0 <= i < rows and 0 <= j < cols:
            cells.setdefault((i, j), []).append(n)

    count = np.zeros((rows, cols), dtype=np.int64)
    height = np.full((rows, cols), np.nan)
    cls = np.zeros((rows, cols), dtype=np.uint8)
    pconf = np.zeros((rows, cols))
    for (i, j), idx in cells.items():
        count[i, j] = len(idx)
        height[i, j] = float(np.mean(xyz[idx, 2]))
        votes = np.bincount(class_id[idx], minlength=11)
        cls[i, j] = int(np.argmax(votes))
        pconf[i, j] = float(np.mean(conf[idx]))
    known = count > 0

    def neighbours(i: int, j: int, k: int) -> list[tuple[int, int]]:
        r = k // 2
        return [
            (a, b)
            for a in range(i - r, i + r + 1)
            for b in range(j - r, j + r + 1)
            if 0 <= a < rows and 0 <= b < cols and known[a, b]
        ]

    slope = np.full((rows, cols), np.nan)
    rough = np.full((rows, cols), np.nan)
    step = np.full((rows, cols), np.nan)
    for i in range(rows):
        for j in range(cols):
            if not known[i, j]:
                continue
            nb = neighbours(i, j, cfg.k)
            pts = np.array([[x0 + (b + 0.5) * res, y0 + (a + 0.5) * res, height[a, b]] for a, b in nb])
            centred_xy = pts[:, :2] - pts[:, :2].mean(axis=0)
            if len(nb) >= 3 and np.linalg.matrix_rank(centred_xy, tol=1e-9 * res) == 2:
                c = pts - pts.mean(axis=0)
                _, vecs = np.linalg.eigh(c.T @ c / len(pts))
                normal = vecs[:, 0] * (1.0 if vecs[2, 0] >= 0 else -1.0)
                slope[i, j] = math.degrees(math.atan2(math.hypot(normal[0], normal[1]), normal[2]))  # = arccos(n_z)
            hs = [height[a, b] for a, b in neighbours(i, j, cfg.k_prime)]
            rough[i, j] = float(np.std(hs))
            step[i, j] = max(abs(height[a, b] - height[i, j]) for a, b in neighbours(i, j, 3))

    occupied = np.zeros((rows, cols), dtype=bool)
    for i in range(rows):
        for j in range(cols):
            if known[i, j]:
                hazard = (not math.isnan(slope[i, j]) and slope[i, j] > cfg.s_hard_deg) or step[i, j] > cfg.step_m
                occupied[i, j] = int(cls[i, j]) in cfg.obstacle_classes or hazard
    occ = np.argwhere(occupied)
    hazards = np.argwhere(known & (np.nan_to_num(step) > cfg.step_m))
    clearance = np.full((rows, cols), np.inf)
    certified = np.zeros((rows, cols), dtype=bool)
    for i in range(rows):
        for j in range(cols):
            if len(occ):
                clearance[i, j] = res * float(np.sqrt(((occ - (i, j)) ** 2).sum(axis=1)).min())
            if not known[i, j] or math.isnan(slope[i, j]):
                continue
            nb3 = neighbours(i, j, 3)
            bump = abs(height[i, j] - float(np.mean([height[a, b] for a, b in nb3])))
            d_hazard = res * float(np.sqrt(((hazards - (i, j)) ** 2).sum(axis=1)).min()) if len(hazards) else np.inf
            certified[i, j] = (pconf[i, j] >= cfg.min_geo_conf and slope[i, j] <= cfg.certify_slope_deg
                               and bump <= cfg.max_bump_m and step[i, j] <= cfg.step_m and d_hazard >= cfg.d_hard_m)

    t_geo = np.zeros((rows, cols))
    t_sem = np.zeros((rows, cols))
    T = np.zeros((rows, cols))
    tau = cfg.tau
    for i in range(rows):
        for j in range(cols):
            if not known[i, j]:
                continue
            score = (
                cfg.w_s * _ramp_down(slope[i, j], cfg.s_soft_deg, cfg.s_hard_deg)
                + cfg.w_r * _ramp_down(rough[i, j], cfg.sigma_soft_m, cfg.sigma_hard_m)
                + cfg.w_c * _ramp_up(clearance[i, j], cfg.d_hard_m, cfg.d_soft_m)
            )
            share = min(1.0, pconf[i, j] / cfg.min_geo_conf) if cfg.min_geo_conf > 0 else 1.0
            # the geometric veto: what geometry does not certify stays below 0.5, ranked by S
            t_geo[i, j] = 0.5 * (1.0 + score) if certified[i, j] else cfg.uncertified_max * score * share
            t_sem[i, j] = tau[int(cls[i, j])]
            T[i, j] = t_geo[i, j] * t_sem[i, j] ** (1.0 - cfg.alpha) * pconf[i, j]
    return {
        "height": height, "slope": slope, "roughness": rough, "clearance": clearance,
        "T_geo": t_geo, "T_sem": t_sem, "conf": pconf, "T": T, "class": cls, "count": count,
        "known": known,
    }
