"""The ``classical`` reconstruction backend: SIFT → verified pairs → incremental SfM + BA →
plane-sweep depth with confidence, on the CPU and without model weights.

Result conventions (same as every backend): ``T_wc`` camera-to-world in the first registered
camera's frame (that camera is the identity), arbitrary scale (normalised so that the median
depth of the sparse points seen by that camera is 1), ``metric=False``; depth z along the optical
axis and confidence in [0, 1] at the dense resolution (``config.working_width`` x
``ClassicalParams.dense_scale`` wide), ``K`` (3, 3) per frame in pixels of those depth maps;
unregistered frames have ``registered = False``, identity pose and zero depth/confidence.

Memory is bounded by the working resolution, not the frames' size: one frame's image at a time
while features are extracted (``frames`` may be a lazy sequence that decodes on access), then per
frame its working-width gray image, features and dense depth (all O(frames x working pixels)).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import cv2
import numpy as np

from perception.backends.classical.confidence import ConfidenceParams, combine_confidence, consistency
from perception.backends.classical.dense import SweepParams, SweepResult, choose_neighbours, plane_sweep
from perception.backends.classical.features import Features, extract_features, match_pair, select_pairs, to_gray
from perception.backends.classical.pair_geometry import PairGeometry, verify_pair
from perception.backends.classical.registration import RegistrationParams, register_incremental
from perception.backends.classical.tracks import build_tracks
from perception.config import ReconstructionConfig
from perception.errors import InputError, ReconstructionFailed
from perception.types import CameraModel, Frame, Reconstruction

__all__ = ["ClassicalParams", "reconstruct_classical"]

log = logging.getLogger("perception.backends.classical")

Progress = Callable[[float, str], None]


@dataclass(frozen=True)
class ClassicalParams:
    """Backend settings beyond :class:`ReconstructionConfig` (working pixels, frames)."""

    max_features: int = 3000
    min_features: int = 50
    ratio: float = 0.8
    window: int = 3
    strides: tuple[int, ...] = (4, 8, 16)
    all_pairs_up_to: int = 20
    verify_px: float = 1.5
    min_pair_inliers: int = 30
    registration: RegistrationParams = field(default_factory=RegistrationParams)
    sweep: SweepParams = field(default_factory=SweepParams)
    confidence: ConfidenceParams = field(default_factory=ConfidenceParams)
    depth_margin: float = 0.15  # sweep range widened by this share beyond the sparse depths
    median_filter: int = 3
    dense_scale: float = 0.5  # dense stereo runs at this fraction of the working resolution
    threads: int = 2


def _working_size(camera: CameraModel, width: int) -> tuple[int, int]:
    ww = min(int(width), camera.width)
    wh = max(8, int(round(camera.height * ww / camera.width)))
    return ww, wh


def _check_frame(f: Frame, camera: CameraModel) -> None:
    h, w = f.image.shape[:2]
    if (w, h) != (camera.width, camera.height):
        raise InputError(f"frame {f.index}: size {w}x{h} differs from the camera's {camera.width}x{camera.height}")


def reconstruct_classical(frames: Sequence[Frame], camera: CameraModel, config: ReconstructionConfig | None = None,
                          progress: Progress | None = None, params: ClassicalParams | None = None) -> Reconstruction:
    """Poses, depth and confidence of ``frames`` taken by ``camera`` (see module docstring)."""
    cfg = config or ReconstructionConfig.model_validate({})
    prm = params or ClassicalParams()
    say = progress or (lambda f, m: None)
    n = len(frames)
    if n == 0:
        raise ReconstructionFailed("no frames to reconstruct (need at least 3)")
    ww, wh = _working_size(camera, cfg.working_width)
    cam_w = camera.scaled(ww, wh)
    K = cam_w.K
    t0 = time.perf_counter()

    def load(k: int) -> tuple[int, Features]:
        f = frames[k]  # a lazy sequence decodes the frame here: one image per worker in memory
        _check_frame(f, camera)
        return f.index, extract_features(to_gray(f.image, ww, wh), prm.max_features)

    # OpenCV and BLAS release the GIL: two worker threads keep both cores busy.
    indices: list[int] = []
    with ThreadPoolExecutor(max_workers=prm.threads) as pool:
        feats: list[Features] = []
        for k, (index, ft) in enumerate(pool.map(load, range(n))):
            indices.append(index)
            feats.append(ft)
            say(0.15 * (k + 1) / n, f"features {k + 1}/{n}")
    usable = np.array([len(ft) >= prm.min_features for ft in feats])
    log.info("features: %s per frame (%.1f s)", [len(ft) for ft in feats], time.perf_counter() - t0)

    pairs = [(i, j) for i, j in select_pairs(n, prm.window, prm.strides, prm.all_pairs_up_to)
             if usable[i] and usable[j]]

    def match(ij: tuple[int, int]) -> PairGeometry | None:
        i, j = ij
        m = match_pair(feats[i], feats[j], prm.ratio)
        return verify_pair(i, j, feats[i].xy, feats[j].xy, m, K, thr_px=prm.verify_px,
                           min_inliers=prm.min_pair_inliers)

    verified: list[PairGeometry] = []
    with ThreadPoolExecutor(max_workers=prm.threads) as pool:
        for k, g in enumerate(pool.map(match, pairs)):
            if g is not None:
                verified.append(g)
            if k % 8 == 0:
                say(0.15 + 0.25 * (k + 1) / max(len(pairs), 1), f"matching {k + 1}/{len(pairs)}")
    n_h = sum(g.model == "H" for g in verified)
    log.info("pairs: %d verified of %d (%d homography-dominant) (%.1f s)", len(verified), len(pairs), n_h,
             time.perf_counter() - t0)

    tracks = build_tracks([len(ft) for ft in feats], {(g.i, g.j): g.matches for g in verified},
                          [ft.xy for ft in feats])
    state, gauge = register_incremental(n, K, tracks, verified, prm.registration,
                                        lambda fr: say(0.4 + 0.2 * fr, "registration"))
    n_reg = int(state.registered.sum())
    if n_reg < 3:
        bad = [indices[k] for k in range(n) if not state.registered[k]]
        reason = (f"{int((~usable).sum())} frames have fewer than {prm.min_features} features, "
                  f"{len(verified)} of {len(pairs)} pairs verified")
        raise ReconstructionFailed(f"only {n_reg} of {n} frames registered (need 3): {reason}; "
                                   f"unregistered frame indices {bad}")
    log.info("registered %d/%d frames, BA RMS %.2f px (%.1f s)", n_reg, n, state.ba_rms_px, time.perf_counter() - t0)

    # Scale: median sparse depth in the gauge camera = 1.
    obs = np.flatnonzero((tracks.image == gauge) & state.point_ok[tracks.track])
    z_g = (state.points[tracks.track[obs]] @ state.R[gauge].T + state.t[gauge])[:, 2]
    s = 1.0 / float(np.median(z_g[z_g > 0])) if np.any(z_g > 0) else 1.0
    state.t *= s
    state.points *= s
    Kf = state.Kf

    # Per-frame sparse depth ranges and co-visibility.
    ok_obs = state.point_ok[tracks.track] & state.registered[tracks.image]
    oi = np.flatnonzero(ok_obs)
    img, tid = tracks.image[oi], tracks.track[oi]
    zc = np.einsum("nij,nj->ni", state.R[img], state.points[tid])[:, 2] + state.t[img, 2]
    inc = np.zeros((n, tracks.n_tracks), bool)
    inc[img, tid] = True
    covis = inc.astype(np.int32) @ inc.T.astype(np.int32)
    centres = -np.einsum("nji,nj->ni", state.R, state.t)
    view_dirs = state.R[:, 2, :]  # camera z axis in world

    dw = max(16, int(round(ww * prm.dense_scale)))
    dh = max(16, int(round(wh * dw / ww)))
    sx, sy = dw / ww, dh / wh
    Kd = np.array([[Kf[0, 0] * sx, 0.0, (Kf[0, 2] + 0.5) * sx - 0.5],
                   [0.0, Kf[1, 1] * sy, (Kf[1, 2] + 0.5) * sy - 0.5], [0.0, 0.0, 1.0]])
    gray_d = [cv2.resize(ft.gray, (dw, dh), interpolation=cv2.INTER_AREA) if (dw, dh) != (ww, wh) else ft.gray
              for ft in feats]
    depth_w = np.zeros((n, dh, dw), np.float32)
    stats = {}
    reg_idx = np.flatnonzero(state.registered)

    def sweep(r: int) -> tuple[np.ndarray, SweepResult, list[int]] | None:
        zr = zc[(img == r) & (zc > 0)]
        if len(zr) < 10:
            return None
        d_lo, d_hi = np.percentile(zr, [1, 99])
        d_lo, d_hi = d_lo * (1 - prm.depth_margin), d_hi * (1 + prm.depth_margin)
        nb = choose_neighbours(int(r), centres, view_dirs, state.registered, covis, float(np.median(zr)),
                               prm.sweep.n_neighbours)
        if not nb:
            return None
        R_nr = [state.R[c] @ state.R[r].T for c in nb]
        t_nr = [state.t[c] - R_nr[q] @ state.t[r] for q, c in enumerate(nb)]
        log.debug("frame %d: neighbours %s, depth %.3f..%.3f", r, nb, d_lo, d_hi)
        res = plane_sweep(gray_d[r], [gray_d[c] for c in nb], Kd, R_nr, t_nr, d_lo, d_hi, prm.sweep)
        d = cv2.medianBlur(res.depth, prm.median_filter) if prm.median_filter > 1 else res.depth
        return np.where(res.textured, d, 0.0), res, nb

    # One frame's sweep per thread (OpenCV's remap and box filters release the GIL).
    with ThreadPoolExecutor(max_workers=prm.threads) as pool:
        for k, (r, out) in enumerate(zip(reg_idx, pool.map(sweep, reg_idx), strict=True)):
            if out is not None:
                depth_w[r], res, nb = out
                stats[r] = (res, nb)
            say(0.6 + 0.3 * (k + 1) / len(reg_idx), f"depth {k + 1}/{len(reg_idx)}")

    conf_w = np.zeros_like(depth_w)
    for r, (res, nb) in stats.items():
        others = [(depth_w[c], state.R[c], state.t[c]) for c in nb]
        agree, checked = consistency(depth_w[r], Kd, state.R[r], state.t[r], others, prm.confidence.rel_tol)
        conf_w[r] = combine_confidence(res.score, res.margin, res.textured & (depth_w[r] > 0), agree, checked,
                                       prm.confidence)

    # Depth stays at the resolution it was computed at (K below is in its pixels): memory is
    # O(frames x dense pixels), independent of the frames' size.
    conf_w = np.clip(np.where(depth_w > 0, conf_w, 0.0), 0.0, 1.0).astype(np.float32)

    T_wc = np.tile(np.eye(4), (n, 1, 1))
    T_wc[:, :3, :3] = np.transpose(state.R, (0, 2, 1))
    T_wc[:, :3, 3] = centres
    T_wc[~state.registered] = np.eye(4)
    say(1.0, f"registered {n_reg}/{n}")
    log.info("classical reconstruction done in %.1f s", time.perf_counter() - t0)
    return Reconstruction(
        T_wc=T_wc, K=np.repeat(Kd[None], n, axis=0), depth=depth_w, depth_conf=conf_w,
        frame_indices=np.array(indices, dtype=np.int64), registered=state.registered.copy(),
        backend="classical", metric=False,
    )
