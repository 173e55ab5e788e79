"""Confidence-aware geometric–semantic BEV traversability (paper Sec. IV-B, eqs. 8–16).

A classified cloud in world ENU metres is gridded (:mod:`perception.bev`) and every layer is
computed for all cells at once: neighbourhood moments are separable box correlations over the
known-cell mask (empty cells contribute nothing rather than height 0), the PCA normal is a
closed-form batched 3x3 eigen-solve, clearance is scipy's exact Euclidean distance transform.
Layout: layers are ``[row, col]``, rows along +y, columns along +x (DESIGN.md ``maps.npz``).

Units: ``height`` m, ``slope`` degrees, ``roughness`` m, ``clearance`` m (``inf`` when nothing
is occupied), scores in [0, 1].  Unknown cells (no points) have T = T_geo = T_sem = conf = 0,
NaN height/slope/roughness, class 0 and ``known = False``.  A known cell whose k-neighbourhood
holds fewer than 3 known cells, or only collinear ones, has no defined plane: its slope is NaN
and T_slope = 0 (conservative — such an isolated cell is no place to land).

Geometric veto and fusion (issue 18).  Geometry's verdict is a certification
(:func:`geometry_certified`: confident depth, slope below ``certify_slope_deg``, wheel-scale
bumps below ``max_bump_m``, no height step, and ``d_hard_m`` of clearance from height steps);
the paper's weighted score ``S = w_s T_slope + w_r T_rough + w_c T_clear`` only ranks certified
cells: ``T_geo = (1 + S) / 2`` where certified, at most ``uncertified_max`` (< 0.5) elsewhere
(:func:`geometric_score`: a ranking score for the metrics, never a verdict), so geometry
alone calls a cell traversable (T > 0.5) exactly when it certifies it and S > 0.  The paper's S
alone is no veto (a cell whose roughness score is 0 still reaches 0.7), and its k' roughness is
none either: its 2 m window's height std also counts slope and the foot of a neighbouring wall
(it failed 8–22 % of truly traversable cells on synthetic scenes); the bump is the wheel-scale
measure.  Fusion is a product, ``T = T_geo · T_sem^(1 − α) · p_conf``: τ <= 1, so semantics may
lower T (τ = 0 vetoes) but never lift it above geometry's verdict, and α = 1 is geometry alone.
The blend of eq. 16 could lift a cell geometry rejects (T_geo = 0.2, τ = 0.9 gives 0.55) and let a
τ = 0 class pass once T_geo > 0.1 at α < 0.5.

p_conf holds the classifier's confidence too: a cloud with class probabilities gives each cell
the mean share of its points' probability on classes a UGV may cross (τ > 0, not unknown;
:func:`semantic_confidence`), and ``conf`` = depth confidence × that share.  A cell labelled
grass at 60 % with 40 % on water gets T <= 0.6 T_geo and cannot pass T_th; a paved/soil mix
keeps its confidence.  The geometric certification itself reads depth confidence alone.
"""

from __future__ import annotations

import logging

import numpy as np
from scipy import ndimage

from perception.bev import N_CLASSES, BevGrid, GridWindow, grid_cloud
from perception.config import TraversabilityConfig
from perception.errors import InputError
from perception.maps_io import load_maps_npz, save_maps_npz
from perception.types import SemanticCloud, TraversabilityMap

__all__ = [
    "traversability_map",
    "traversability_from_grid",
    "slope_deg",
    "roughness_m",
    "height_step_m",
    "bump_m",
    "geometry_certified",
    "geometry_verdict",
    "geometric_score",
    "occupied_cells",
    "clearance_m",
    "ramp_down",
    "ramp_up",
    "tau_lookup",
    "fuse",
    "semantic_confidence",
    "with_alpha",
    "smallest_eigenvector_sym3",
    "save_maps_npz",
    "load_maps_npz",
]

log = logging.getLogger(__name__)


def _box(a: np.ndarray, w_rows: np.ndarray, w_cols: np.ndarray) -> np.ndarray:
    """Separable correlation ``sum_{dy,dx} w_rows[dy] w_cols[dx] a[i+dy, j+dx]``, zero outside."""
    out = ndimage.correlate1d(a, w_rows, axis=0, mode="constant", cval=0.0)
    return ndimage.correlate1d(out, w_cols, axis=1, mode="constant", cval=0.0)


def smallest_eigenvector_sym3(
    a11: np.ndarray, a12: np.ndarray, a13: np.ndarray, a22: np.ndarray, a23: np.ndarray, a33: np.ndarray
) -> np.ndarray:
    """Unit eigenvector (M, 3) of the smallest eigenvalue of symmetric 3x3 matrices given by entries (M,).

    Closed form (trigonometric eigenvalues, then the largest cross product of two rows of
    ``A - λ_min I``): an order of magnitude faster than batched LAPACK for millions of 3x3s,
    with the same ``eps·|A| / gap`` accuracy.  A multiple of the identity returns +z.
    """
    q = (a11 + a22 + a33) / 3.0
    b11, b22, b33 = a11 - q, a22 - q, a33 - q
    p2 = (b11 * b11 + b22 * b22 + b33 * b33 + 2.0 * (a12 * a12 + a13 * a13 + a23 * a23)) / 6.0
    p = np.sqrt(p2)
    det_b = b11 * (b22 * b33 - a23 * a23) - a12 * (a12 * b33 - a23 * a13) + a13 * (a12 * a23 - b22 * a13)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(p > 0, det_b / (2.0 * p * p2), 0.0)
    phi = np.arccos(np.clip(r, -1.0, 1.0)) / 3.0
    lam = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    r0 = np.stack([a11 - lam, a12, a13], axis=-1)
    r1 = np.stack([a12, a22 - lam, a23], axis=-1)
    r2 = np.stack([a13, a23, a33 - lam], axis=-1)
    cands = np.stack([np.cross(r0, r1), np.cross(r0, r2), np.cross(r1, r2)], axis=0)  # (3, M, 3)
    norms = np.einsum("cmk,cmk->cm", cands, cands)
    best = norms.argmax(axis=0)
    v = np.take_along_axis(cands, best[None, :, None], axis=0)[0]
    nrm = np.sqrt(np.take_along_axis(norms, best[None, :], axis=0)[0])
    out = np.zeros_like(v)
    out[:, 2] = 1.0
    ok = nrm > 0
    out[ok] = v[ok] / nrm[ok, None]
    return out


def slope_deg(height: np.ndarray, known: np.ndarray, k: int, res: float) -> np.ndarray:
    """PCA slope (rows, cols) in degrees over the k x k neighbourhood of known cells (eq. 11).

    Each known neighbour contributes the point (x_g, y_g, h̄_g) at its cell centre; the normal is
    the covariance's smallest eigenvector with n_z >= 0 and s = arccos(n_z).  NaN where the cell
    is unknown or its known neighbours are fewer than 3 or collinear.
    """
    r = k // 2
    off = np.arange(-r, r + 1, dtype=np.float64)
    one = np.ones(k)
    m = known.astype(np.float64)
    h_ref = float(height[known].mean()) if known.any() else 0.0
    hm = np.where(known, height - h_ref, 0.0)  # centred: keeps the moment differences exact-ish
    n = _box(m, one, one)
    sx, sy = _box(m, one, off), _box(m, off, one)
    sxx, syy, sxy = _box(m, one, off * off), _box(m, off * off, one), _box(m, off, off)
    # Integer moments of the cell offsets are exact, so this collinearity test is exact too.
    degenerate = (n * sxx - sx * sx) * (n * syy - sy * sy) - (n * sxy - sx * sy) ** 2 < 0.5
    sel = known & (n >= 3) & ~degenerate
    out = np.full(height.shape, np.nan)
    if not sel.any():
        return out
    ns = n[sel]
    mx, my = sx[sel] / ns, sy[sel] / ns
    mh = _box(hm, one, one)[sel] / ns
    cxx = (sxx[sel] / ns - mx * mx) * res * res
    cyy = (syy[sel] / ns - my * my) * res * res
    cxy = (sxy[sel] / ns - mx * my) * res * res
    cxh = (_box(hm, one, off)[sel] / ns - mx * mh) * res
    cyh = (_box(hm, off, one)[sel] / ns - my * mh) * res
    chh = _box(hm * hm, one, one)[sel] / ns - mh * mh
    v = smallest_eigenvector_sym3(cxx, cxy, cxh, cyy, cyh, chh)
    out[sel] = np.degrees(np.arctan2(np.hypot(v[:, 0], v[:, 1]), np.abs(v[:, 2])))
    return out


def roughness_m(height: np.ndarray, known: np.ndarray, k_prime: int) -> np.ndarray:
    """Roughness (rows, cols) in metres: population std of h̄ over the k' x k' known neighbours (eqs. 12–13).

    NaN where the cell is unknown.
    """
    one = np.ones(k_prime)
    m = known.astype(np.float64)
    h_ref = float(height[known].mean()) if known.any() else 0.0
    hm = np.where(known, height - h_ref, 0.0)
    n = _box(m, one, one)
    out = np.full(height.shape, np.nan)
    ns = n[known]
    mean = _box(hm, one, one)[known] / ns
    var = _box(hm * hm, one, one)[known] / ns - mean * mean
    out[known] = np.sqrt(np.maximum(var, 0.0))
    return out


def height_step_m(height: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Largest |h̄ - h̄_neighbour| (rows, cols) over the known 8-neighbours of each known cell (m).

    0 for a known cell without known neighbours, NaN for unknown cells.
    """
    hi = ndimage.maximum_filter(np.where(known, height, -np.inf), size=3, mode="constant", cval=-np.inf)
    lo = ndimage.minimum_filter(np.where(known, height, np.inf), size=3, mode="constant", cval=np.inf)
    out = np.full(height.shape, np.nan)
    h = height[known]
    out[known] = np.maximum(hi[known] - h, h - lo[known])
    return out


def bump_m(height: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Wheel-scale roughness (rows, cols) in metres: ``|h̄ − mean of the known 3x3 neighbourhood|``.

    A plane gives 0 whatever its slope (the 3x3 mean of a plane is its centre value), so this
    isolates rocks, kerbs and holes of about a cell, the scale of a UGV wheel.  NaN on unknown cells.
    """
    one = np.ones(3)
    m = known.astype(np.float64)
    h_ref = float(height[known].mean()) if known.any() else 0.0
    hm = np.where(known, height - h_ref, 0.0)
    out = np.full(height.shape, np.nan)
    out[known] = np.abs(hm[known] - _box(hm, one, one)[known] / _box(m, one, one)[known])
    return out


def geometry_certified(
    known: np.ndarray, conf: np.ndarray, slope: np.ndarray, bump: np.ndarray, step: np.ndarray, res: float,
    cfg: TraversabilityConfig,
) -> np.ndarray:
    """Cells (rows, cols) bool that geometry alone certifies for a UGV, semantics ignored.

    Known with depth confidence >= ``min_geo_conf``, a defined slope <= ``certify_slope_deg``,
    wheel-scale bump (:func:`bump_m`) <= ``max_bump_m``, not a step > ``step_m``, and at least
    ``d_hard_m`` from every height-step cell (step > ``step_m``; the PCA slope is no hazard source
    here: its k window smears a wall over cells that are flat, and a steep cell is already
    uncertified itself; an unknown cell is never certified).  NaN compares False: not certified.
    """
    with np.errstate(invalid="ignore"):
        hazard = known & (step > cfg.step_m)
        ok = (known & (conf >= cfg.min_geo_conf) & (slope <= cfg.certify_slope_deg) & (bump <= cfg.max_bump_m)
              & (step <= cfg.step_m))
    return ok & (clearance_m(hazard, res) >= cfg.d_hard_m)


def geometry_verdict(tmap: TraversabilityMap) -> np.ndarray:
    """Cells (rows, cols) bool that geometry alone calls traversable: known and T_geo > 0.5, i.e.
    certified (:func:`geometry_certified`) with a positive score.  The zone veto of the planner."""
    return tmap.known & (np.nan_to_num(tmap.T_geo, nan=0.0) > 0.5)


def occupied_cells(
    class_id: np.ndarray, known: np.ndarray, slope: np.ndarray, step: np.ndarray, cfg: TraversabilityConfig
) -> np.ndarray:
    """Cells (rows, cols) bool that block clearance (eq. 14): known and an obstacle class, or steeper
    than ``s_hard_deg``, or with a height step above ``step_m`` to a neighbour."""
    obstacle = np.isin(class_id, np.asarray(cfg.obstacle_classes, dtype=np.int64))
    with np.errstate(invalid="ignore"):
        hazard = (slope > cfg.s_hard_deg) | (step > cfg.step_m)
    return known & (obstacle | hazard)


def clearance_m(occupied: np.ndarray, res: float) -> np.ndarray:
    """Exact Euclidean distance (rows, cols) in metres from each cell centre to the nearest occupied
    cell centre (0 on occupied cells, ``inf`` everywhere when none is occupied)."""
    if not occupied.any():
        return np.full(occupied.shape, np.inf)
    return ndimage.distance_transform_edt(~occupied) * res


def ramp_down(value: np.ndarray, soft: float, hard: float) -> np.ndarray:
    """1 at or below ``soft``, 0 at or above ``hard``, linear between; NaN -> 0 (eq. 15, slope/roughness)."""
    with np.errstate(invalid="ignore"):
        out = np.clip((hard - value) / (hard - soft), 0.0, 1.0)
    return np.nan_to_num(out, nan=0.0)


def ramp_up(value: np.ndarray, hard: float, soft: float) -> np.ndarray:
    """0 at or below ``hard``, 1 at or above ``soft``, linear between; NaN -> 0 (eq. 15, clearance)."""
    with np.errstate(invalid="ignore"):
        out = np.clip((value - hard) / (soft - hard), 0.0, 1.0)
    return np.nan_to_num(out, nan=0.0)


def tau_lookup(cfg: TraversabilityConfig) -> np.ndarray:
    """τ per class id as an array (N_CLASSES,)."""
    lut = np.zeros(N_CLASSES)
    for cid, value in cfg.tau.items():
        lut[int(cid)] = value
    return lut


def geometric_score(S: np.ndarray, certified: np.ndarray, known: np.ndarray, depth_conf: np.ndarray,
                    cfg: TraversabilityConfig) -> np.ndarray:
    """T_geo (rows, cols): ``(1 + S) / 2`` in (0.5, 1] on certified cells (the veto: only they pass
    0.5), ``uncertified_max · S · min(1, depth_conf / min_geo_conf)`` in [0, uncertified_max] on the
    other known cells, 0 on unknown ones.

    The second branch ranks what geometry rejects (a 16 deg slope above a wall's foot, a grass cell
    rejected for one noisy bump above a riprap cell): the paper's S is informative there too (held-out
    photo-textured scenes, benchmarks/trav_decompose.py).  It is a ranking score, never a verdict:
    it stays below 0.5 (:func:`geometry_verdict`, the zone veto) and, with the fused T it bounds,
    below ``zones.ugv_min_T`` (Config checks it), so the UGV planner still treats such cells as impassable.
    """
    if cfg.min_geo_conf > 0:
        share = np.clip(np.nan_to_num(depth_conf / cfg.min_geo_conf, nan=0.0), 0.0, 1.0)
    else:
        share = np.ones_like(depth_conf)
    ranked = cfg.uncertified_max * np.clip(S, 0.0, 1.0) * share
    return np.where(certified, 0.5 * (1.0 + S), np.where(known, ranked, 0.0))


def fuse(T_geo: np.ndarray, T_sem: np.ndarray, conf: np.ndarray, known: np.ndarray, alpha: float) -> np.ndarray:
    """T = T_geo · T_sem^(1 − α) · p_conf on known cells, 0 elsewhere (module docstring).

    T_sem in [0, 1], so T <= T_geo p_conf cell by cell: semantics never lifts T above geometry's
    verdict; α = 1 is geometry alone.  (Replaces eq. 16's blend, which could.)
    """
    sem = np.power(np.clip(T_sem, 0.0, 1.0), 1.0 - alpha)
    return np.where(known, T_geo * sem * conf, 0.0)


def semantic_confidence(class_prob: np.ndarray, cfg: TraversabilityConfig) -> np.ndarray:
    """(N,) share of each point's class probabilities (N, C) on classes with τ > 0 other than unknown."""
    safe = tau_lookup(cfg) > 0
    safe[0] = False
    if np.ndim(class_prob) != 2 or np.shape(class_prob)[1] != len(safe):
        raise InputError(f"cloud class_prob must be (N, {len(safe)}), got {np.shape(class_prob)}")
    return np.clip(np.asarray(class_prob, np.float64)[:, safe].sum(1), 0.0, 1.0)


def with_alpha(tmap: TraversabilityMap, alpha: float) -> np.ndarray:
    """The fused T (rows, cols) of ``tmap`` recomputed for another α (α = 1: geometry only)."""
    return fuse(tmap.T_geo, tmap.T_sem, tmap.conf, tmap.known, alpha)


def traversability_from_grid(grid: BevGrid, cfg: TraversabilityConfig | None = None,
                             sem_conf: np.ndarray | None = None) -> TraversabilityMap:
    """Every traversability layer of a gridded cloud (or of a ground-truth height/class grid);
    ``sem_conf`` (rows, cols) is the classifier's confidence per cell (:func:`semantic_confidence`),
    None when the classes are given as certain."""
    cfg = cfg or TraversabilityConfig()
    known = grid.known
    height = np.where(known, grid.height, np.nan)
    slope = slope_deg(height, known, cfg.k, grid.res)
    rough = roughness_m(height, known, cfg.k_prime)
    step = height_step_m(height, known)
    occ = occupied_cells(grid.class_id, known, slope, step, cfg)
    clear = clearance_m(occ, grid.res)
    conf = np.where(known, grid.conf, 0.0)
    certified = geometry_certified(known, conf, slope, bump_m(height, known), step, grid.res, cfg)
    t_geo = (
        cfg.w_s * ramp_down(slope, cfg.s_soft_deg, cfg.s_hard_deg)
        + cfg.w_r * ramp_down(rough, cfg.sigma_soft_m, cfg.sigma_hard_m)
        + cfg.w_c * ramp_up(clear, cfg.d_hard_m, cfg.d_soft_m)
    )
    t_geo = geometric_score(t_geo, certified, known, conf, cfg)
    t_sem = np.where(known, tau_lookup(cfg)[grid.class_id], 0.0)
    if sem_conf is not None:
        conf = conf * np.where(known, np.clip(sem_conf, 0.0, 1.0), 0.0)  # p_conf: depth x classifier
    T = fuse(t_geo, t_sem, conf, known, cfg.alpha)
    log.debug("traversability: %d of %d cells known, %d occupied", int(known.sum()), known.size, int(occ.sum()))
    return TraversabilityMap(
        x0=grid.x0, y0=grid.y0, res=grid.res,
        height=height, slope=slope, roughness=rough, clearance=clear,
        T_geo=t_geo, T_sem=t_sem, conf=conf, T=T,
        class_id=np.where(known, grid.class_id, 0).astype(np.uint8),
        count=grid.count, known=known,
    )


def traversability_map(
    source: SemanticCloud | tuple[np.ndarray, ...],
    cfg: TraversabilityConfig | None = None,
    window: GridWindow | tuple[float, float, int, int] | None = None,
) -> TraversabilityMap:
    """Traversability map of a cloud in world ENU metres at ``cfg.d_res``.

    ``source`` is a :class:`SemanticCloud` or ``(xyz (N, 3), class_id (N,)[, confidence (N,)])``;
    ``window`` is ``(x0, y0, rows, cols)`` (or a :class:`GridWindow`); default: the cloud's extent
    with the origin snapped to a multiple of ``d_res``.  NaN points raise :class:`InputError`.
    """
    cfg = cfg or TraversabilityConfig()
    grid = grid_cloud(source, cfg.d_res, window)
    sem_conf = None
    if isinstance(source, SemanticCloud) and source.class_prob is not None:
        rows, cols = grid.known.shape
        q = semantic_confidence(source.class_prob, cfg)
        sem_conf = grid_cloud((source.xyz, source.class_id, q), cfg.d_res, (grid.x0, grid.y0, rows, cols)).conf
    return traversability_from_grid(grid, cfg, sem_conf)
