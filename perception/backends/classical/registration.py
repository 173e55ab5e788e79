"""Incremental registration: initial pair → triangulate → PnP (RANSAC) → triangulate → BA.

Camera state is world-to-camera ``X_c = R X_w + t`` with the world frame of the initial pair's
first camera; callers re-express it as ``T_wc`` in the first registered frame's camera.  Points
are triangulated as the least-squares intersection of all registered viewing rays (vectorised
midpoint), then kept when they are in front of every camera, reproject within tolerance and see
enough parallax.  Bundle adjustment runs after geometric growth steps and at the end.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

from perception.backends.classical.bundle_adjust import bundle_adjust
from perception.backends.classical.pair_geometry import PairGeometry
from perception.backends.classical.tracks import Tracks

__all__ = ["SfMState", "RegistrationParams", "RegistrationStart", "register_incremental", "ba_counts"]

log = logging.getLogger("perception.backends.classical")


@dataclass(frozen=True)
class RegistrationParams:
    """Thresholds in working pixels / degrees."""

    reproj_px: float = 3.0
    pnp_px: float = 4.0
    min_pnp_inliers: int = 25
    min_tri_angle_deg: float = 1.0
    min_init_angle_deg: float = 2.0
    #: 2000 (was 4000): the held-out photo scene's ATE 0.0572 -> 0.0575 m for 2 s less CPU (issue 20)
    ba_max_points: int = 2000
    ba_max_nfev: int = 20
    refine_focal: bool = False


@dataclass
class SfMState:
    """Mutable state of one registration run (private to this backend)."""

    n_images: int
    K: np.ndarray
    R: np.ndarray = field(init=False)
    t: np.ndarray = field(init=False)
    registered: np.ndarray = field(init=False)
    points: np.ndarray = field(init=False)
    point_ok: np.ndarray = field(init=False)
    focal_factor: float = 1.0
    ba_rms_px: float = float("nan")

    def init_arrays(self, n_tracks: int) -> None:
        self.R = np.tile(np.eye(3), (self.n_images, 1, 1))
        self.t = np.zeros((self.n_images, 3))
        self.registered = np.zeros(self.n_images, bool)
        self.points = np.zeros((n_tracks, 3))
        self.point_ok = np.zeros(n_tracks, bool)

    @property
    def Kf(self) -> np.ndarray:
        K = self.K.copy()
        K[0, 0] *= self.focal_factor
        K[1, 1] *= self.focal_factor
        return K


def _rays(state: SfMState, tr: Tracks, sel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit world rays (M, 3) and camera centres (M, 3) of observations ``sel``."""
    Kinv = np.linalg.inv(state.Kf)
    xy = tr.xy[sel]
    d_c = np.hstack([xy, np.ones((len(xy), 1))]) @ Kinv.T
    Rm = state.R[tr.image[sel]]
    d_w = np.einsum("nji,nj->ni", Rm, d_c)  # R^T d
    d_w /= np.linalg.norm(d_w, axis=1, keepdims=True)
    c = -np.einsum("nji,nj->ni", Rm, state.t[tr.image[sel]])
    return d_w, c


def triangulate(state: SfMState, tr: Tracks, params: RegistrationParams, only_new: bool = True) -> int:
    """(Re)triangulate tracks with ≥ 2 registered observations; returns how many are valid after."""
    sel = np.flatnonzero(state.registered[tr.image])
    if only_new:
        sel = sel[~state.point_ok[tr.track[sel]]]
    if len(sel) == 0:
        return int(state.point_ok.sum())
    tid = tr.track[sel]
    cnt = np.bincount(tid, minlength=tr.n_tracks)
    sel = sel[cnt[tid] >= 2]
    tid = tr.track[sel]
    if len(sel) == 0:
        return int(state.point_ok.sum())
    d, c = _rays(state, tr, sel)
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    A = np.zeros((tr.n_tracks, 3, 3))
    b = np.zeros((tr.n_tracks, 3))
    np.add.at(A, tid, P)
    np.add.at(b, tid, np.einsum("nij,nj->ni", P, c))
    ut = np.unique(tid)
    good_A = np.linalg.cond(A[ut]) < 1e8
    ut = ut[good_A]
    X = np.zeros((tr.n_tracks, 3))
    X[ut] = np.linalg.solve(A[ut], b[ut][..., None])[..., 0]
    # Parallax: max angle between any ray and the mean ray of the track.
    mean_d = np.zeros((tr.n_tracks, 3))
    np.add.at(mean_d, tid, d)
    mean_d /= np.maximum(np.linalg.norm(mean_d, axis=1, keepdims=True), 1e-12)
    cosang = np.einsum("ij,ij->i", d, mean_d[tid])
    max_ang = np.zeros(tr.n_tracks)
    np.maximum.at(max_ang, tid, np.degrees(np.arccos(np.clip(cosang, -1, 1))))
    cand = np.zeros(tr.n_tracks, bool)
    cand[ut] = True
    cand &= 2.0 * max_ang >= params.min_tri_angle_deg
    # Reprojection and cheirality over every registered observation of the candidates.
    Xc = np.einsum("nij,nj->ni", state.R[tr.image[sel]], X[tid]) + state.t[tr.image[sel]]
    Kf = state.Kf
    z = np.where(np.abs(Xc[:, 2]) < 1e-9, 1e-9, Xc[:, 2])
    uv = np.stack([Kf[0, 0] * Xc[:, 0] / z + Kf[0, 2], Kf[1, 1] * Xc[:, 1] / z + Kf[1, 2]], axis=1)
    err = np.linalg.norm(uv - tr.xy[sel], axis=1)
    bad = (Xc[:, 2] <= 0) | (err > params.reproj_px)
    bad_t = np.zeros(tr.n_tracks, bool)
    bad_t[tid[bad]] = True
    cand &= ~bad_t
    state.points[cand] = X[cand]
    state.point_ok[cand] = True
    return int(state.point_ok.sum())


def _pnp(state: SfMState, tr: Tracks, img: int, params: RegistrationParams) -> tuple[np.ndarray, np.ndarray, int]:
    sel = np.flatnonzero((tr.image == img) & state.point_ok[tr.track])
    if len(sel) < params.min_pnp_inliers:
        return np.eye(3), np.zeros(3), 0
    obj = state.points[tr.track[sel]].astype(np.float64)
    ipt = tr.xy[sel].astype(np.float64)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, ipt, state.Kf, None, iterationsCount=2000,
                                             reprojectionError=params.pnp_px, confidence=0.999,
                                             flags=cv2.SOLVEPNP_SQPNP)
    if not ok or inl is None or len(inl) < params.min_pnp_inliers:
        return np.eye(3), np.zeros(3), 0
    inl = np.asarray(inl, np.int64).ravel()
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl], ipt[inl], state.Kf, None, rvec, tvec)
    return cv2.Rodrigues(rvec)[0], tvec.ravel(), len(inl)


def run_ba(state: SfMState, tr: Tracks, params: RegistrationParams, gauge: int, final: bool = False) -> None:
    """Global BA over registered cameras and (a subsample of) valid points, then outlier pruning."""
    obs = np.flatnonzero(state.registered[tr.image] & state.point_ok[tr.track])
    if len(obs) == 0:
        return
    tid_all = np.unique(tr.track[obs])
    if len(tid_all) > params.ba_max_points:
        lengths = np.bincount(tr.track[obs], minlength=tr.n_tracks)[tid_all]
        rng = np.random.default_rng(0)
        key = lengths + rng.random(len(tid_all))
        tid_all = np.sort(tid_all[np.argsort(-key)[: params.ba_max_points]])
    in_ba = np.zeros(tr.n_tracks, bool)
    in_ba[tid_all] = True
    obs = obs[in_ba[tr.track[obs]]]
    pslot = np.full(tr.n_tracks, -1)
    pslot[tid_all] = np.arange(len(tid_all))
    cams = np.flatnonzero(state.registered)
    cslot = np.full(state.n_images, -1)
    cslot[cams] = np.arange(len(cams))
    rvec = np.array([cv2.Rodrigues(state.R[c])[0].ravel() for c in cams])
    fixed = cams == gauge
    c0 = time.process_time()
    res = bundle_adjust(rvec, state.t[cams].copy(), state.points[tid_all].copy(), cslot[tr.image[obs]],
                        pslot[tr.track[obs]], tr.xy[obs], state.Kf, fixed,
                        refine_focal=params.refine_focal and final, max_nfev=params.ba_max_nfev)
    for k, c in enumerate(cams):
        state.R[c] = cv2.Rodrigues(res.rvec[k])[0]
        state.t[c] = res.t[k]
    state.points[tid_all] = res.points
    state.focal_factor *= res.focal_factor
    state.ba_rms_px = res.rms_px
    log.debug("BA%s: %d cameras, %d points, %d observations, %d evaluations, RMS %.2f px, %.2f s CPU",
              " (final)" if final else "", len(cams), len(tid_all), len(obs), res.n_eval, res.rms_px,
              time.process_time() - c0)
    # Drop tracks whose observations no longer fit, then retriangulate everything else.
    state.point_ok[:] = False
    triangulate(state, tr, params, only_new=False)


def _normalise(state: SfMState, gauge: int) -> None:
    """Re-express the state in the gauge camera's frame."""
    Rg, tg = state.R[gauge].copy(), state.t[gauge].copy()
    # X_g = Rg X_w + tg  →  X_w = Rg^T (X_g - tg); camera c: R_c X_w + t_c = R_c Rg^T X_g + (t_c - R_c Rg^T tg)
    state.R = state.R @ Rg.T
    state.t = state.t - np.einsum("nij,j->ni", state.R, tg)
    state.points = state.points @ Rg.T + tg


def _initial_pairs(pairs: list[PairGeometry], params: RegistrationParams) -> list[PairGeometry]:
    """Candidate initial pairs, best first (inliers x parallax, then parallax alone)."""
    good = sorted((p for p in pairs if p.median_angle_deg >= params.min_init_angle_deg),
                  key=lambda p: (-p.n_inliers * min(p.median_angle_deg, 8.0), p.i))
    rest = sorted((p for p in pairs if p.median_angle_deg < params.min_init_angle_deg),
                  key=lambda p: -p.median_angle_deg)
    return good + rest


#: Bundle adjustment runs when the registered count reaches 4, then 1.7x the previous count.
FIRST_BA, BA_GROWTH = 4, 1.7


def ba_counts(up_to: int) -> list[int]:
    """Registered counts at which growth adjusts: 4, 7, 12, 21, 36, 62, ... (at most ``up_to``)."""
    out, k = [], FIRST_BA
    while k <= up_to:
        out.append(k)
        k = int(np.ceil(k * BA_GROWTH))
    return out


@dataclass(frozen=True)
class RegistrationStart:
    """Registered poses of the first ``n_frames`` frames (normalised: the first registered camera
    is the identity) to continue from — a :mod:`~.checkpoints` checkpoint."""

    n_frames: int
    R: np.ndarray
    t: np.ndarray
    registered: np.ndarray
    focal_factor: float


def _initialise(state: SfMState, tr: Tracks, pairs: list[PairGeometry], params: RegistrationParams) -> int:
    """Initial pair's first camera (the gauge) with both registered and points triangulated; -1 if none works.

    A pair can verify without a usable baseline (a hovering camera that only yaws gives an E of
    noise): when the best one triangulates too few points, the next candidates are tried.
    """
    for init in _initial_pairs(pairs, params)[:8]:
        i, j = init.i, init.j
        state.init_arrays(tr.n_tracks)
        state.registered[[i, j]] = True
        state.R[j], state.t[j] = init.R, init.t
        n_pts = triangulate(state, tr, params)
        log.info("initial pair %d-%d (%s, %d inliers, %.1f deg): %d points", i, j, init.model, init.n_inliers,
                 init.median_angle_deg, n_pts)
        if n_pts >= params.min_pnp_inliers:
            run_ba(state, tr, params, gauge=i)
            return i
    state.init_arrays(tr.n_tracks)
    return -1


def _resume(state: SfMState, tr: Tracks, start: RegistrationStart, params: RegistrationParams) -> int:
    """``start``'s poses with this run's tracks triangulated from them; the gauge camera, -1 if none."""
    m = min(start.n_frames, state.n_images)
    state.R[:m], state.t[:m], state.registered[:m] = start.R[:m], start.t[:m], start.registered[:m]
    state.focal_factor = float(start.focal_factor)
    if state.registered.sum() < 2:
        return -1
    triangulate(state, tr, params, only_new=False)
    return int(np.flatnonzero(state.registered)[0])


def register_incremental(n_images: int, K: np.ndarray, tr: Tracks, pairs: list[PairGeometry],
                         params: RegistrationParams,
                         progress: Callable[[float], None] | None = None,
                         start: RegistrationStart | None = None) -> tuple[SfMState, int]:
    """Register as many images as possible; returns the state and the gauge image.

    With ``start`` the images it registered keep its poses and growth continues from there (the
    live worker's checkpoints); bundle adjustment then runs as it would have in one run.
    """
    state = SfMState(n_images, K.astype(np.float64))
    state.init_arrays(tr.n_tracks)
    if tr.n_tracks == 0:
        return state, -1
    i = _resume(state, tr, start, params) if start is not None else _initialise(state, tr, pairs, params)
    if i < 0:
        state.init_arrays(tr.n_tracks)
        return state, -1
    pending = [k for k in ba_counts(n_images) if k > state.registered.sum()]
    since_ba = start is not None  # a resumed state was adjusted with other tracks
    failed: set[int] = set()
    while True:
        cand = np.flatnonzero(~state.registered)
        cand = np.array([c for c in cand if c not in failed], dtype=np.int64)
        if len(cand) == 0:
            break
        vis = state.point_ok[tr.track] & np.isin(tr.image, cand)
        counts = np.bincount(tr.image[vis], minlength=n_images)[cand]
        c = int(cand[np.argmax(counts)])
        if counts.max() < params.min_pnp_inliers:
            break
        R, t, n_in = _pnp(state, tr, c, params)
        if n_in < params.min_pnp_inliers:
            failed.add(c)
            continue
        state.R[c], state.t[c] = R, t
        state.registered[c] = True
        since_ba = True
        failed.clear()
        triangulate(state, tr, params)
        if pending and state.registered.sum() >= pending[0]:
            run_ba(state, tr, params, gauge=i)
            since_ba = False
            pending = [k for k in pending if k > state.registered.sum()]
        if progress is not None:
            progress(float(state.registered.sum()) / n_images)
    if since_ba or params.refine_focal:  # nothing registered since the last adjustment: it is final
        run_ba(state, tr, params, gauge=i, final=True)
    gauge = int(np.flatnonzero(state.registered)[0])
    _normalise(state, gauge)
    return state, gauge
