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
from pathlib import Path

import numpy as np

from perception.backends.classical.cache import ReconstructionCache, frame_digest
from perception.backends.classical.checkpoints import (
    PrefixInputs,
    checkpoint_key,
    checkpoint_sizes,
    checkpoint_sweeper,
    depth_due,
    register_prefix,
    reuse_swept,
)
from perception.backends.classical.confidence import ConfidenceParams, combine_confidence, consistency
from perception.backends.classical.dense import SweepParams
from perception.backends.classical.features import (
    Features,
    extract_features,
    match_pair,
    pair_gaps,
    select_pairs,
    to_gray,
)
from perception.backends.classical.frame_depth import DepthSweeper, FrameDepth, dense_camera, dense_gray
from perception.backends.classical.pair_geometry import PairGeometry, verify_pair
from perception.backends.classical.registration import RegistrationParams, RegistrationStart, register_incremental
from perception.backends.classical.tracks import build_tracks
from perception.config import ReconstructionConfig
from perception.errors import InputError, ReconstructionFailed
from perception.threads import single_kernel_threads
from perception.types import CameraModel, Frame, Reconstruction

__all__ = ["ClassicalParams", "reconstruct_classical", "frame_features", "pair_geometry", "prefix_checkpoint",
           "prefix_depths", "open_cache", "working_camera"]

log = logging.getLogger("perception.backends.classical")

Progress = Callable[[float, str], None]


@dataclass(frozen=True)
class ClassicalParams:
    """Backend settings beyond :class:`ReconstructionConfig` (working pixels, frames)."""

    #: 2000 (was 3000): a third of the SIFT and half of the matching CPU on 40 x 640x480, ATE and
    #: depth unchanged (issue 20; benchmarks/bench_speed.py)
    max_features: int = 2000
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


def working_camera(camera: CameraModel, config: ReconstructionConfig) -> CameraModel:
    """``camera`` scaled to the working width features are extracted at."""
    return camera.scaled(*_working_size(camera, config.working_width))


def open_cache(cache_dir: Path, camera: CameraModel, config: ReconstructionConfig,
               params: ClassicalParams) -> ReconstructionCache:
    """The feature/pair cache under ``cache_dir`` for these settings (see :mod:`.cache`)."""
    cam_w = working_camera(camera, config)
    return ReconstructionCache(cache_dir, {
        "size": [cam_w.width, cam_w.height], "K": np.round(cam_w.K, 9).tolist(), "max_features": params.max_features,
        "ratio": params.ratio, "verify_px": params.verify_px, "min_pair_inliers": params.min_pair_inliers})


FrameFeatures = tuple[int, str, Features]  # bundle index, pixel digest, features


def frame_features(f: Frame, camera: CameraModel, config: ReconstructionConfig, params: ClassicalParams,
                   cache: ReconstructionCache | None = None) -> FrameFeatures:
    """Features of one frame, from ``cache`` when it holds them (stored there when computed)."""
    _check_frame(f, camera)
    cam_w = working_camera(camera, config)
    digest = frame_digest(f.image) if cache is not None else ""
    if cache is not None:
        hit = cache.get_features(f.index, digest, (cam_w.height, cam_w.width))
        if hit is not None:
            return f.index, digest, hit
    ft = extract_features(to_gray(f.image, cam_w.width, cam_w.height), params.max_features)
    if cache is not None:
        cache.put_features(f.index, digest, ft)
    return f.index, digest, ft


def pair_geometry(i: int, j: int, a: FrameFeatures, b: FrameFeatures, K: np.ndarray, params: ClassicalParams,
                  cache: ReconstructionCache | None = None) -> PairGeometry | None:
    """Matches of frames ``a`` (at position i) and ``b`` (j), verified; from ``cache`` when it holds them."""
    fa, fb = a[2], b[2]
    if cache is not None:
        found, g = cache.get_pair(a[:2], b[:2], (i, j), (len(fa), len(fb)))
        if found:
            return g
    m = match_pair(fa, fb, params.ratio)
    g = verify_pair(i, j, fa.xy, fb.xy, m, K, thr_px=params.verify_px, min_inliers=params.min_pair_inliers)
    if cache is not None:
        cache.put_pair(a[:2], b[:2], g)
    return g


def prefix_checkpoint(m: int, inputs: PrefixInputs, K: np.ndarray, params: ClassicalParams,
                      start: RegistrationStart | None, cache: ReconstructionCache | None = None,
                      ) -> RegistrationStart | None:
    """Registration checkpoint of the first ``m`` frames (:mod:`.checkpoints`), from ``cache`` when it holds it."""
    gaps = sorted(pair_gaps(params.window, params.strides))
    key = checkpoint_key(inputs.digests[:m], params.registration, gaps)
    if cache is not None:
        found, cp = cache.get_checkpoint(m, key)
        if found:
            return cp
    cp = register_prefix(m, inputs, K, params.registration, gaps, start)
    if cache is not None:
        cache.put_checkpoint(m, key, cp)
    return cp


def prefix_depths(cp: RegistrationStart, inputs: PrefixInputs, grays: Sequence[np.ndarray], K: np.ndarray,
                  size: tuple[int, int], params: ClassicalParams, cache: ReconstructionCache | None = None,
                  threads: int | None = None) -> dict[int, FrameDepth | None]:
    """Depth of the frames checkpoint ``cp`` sweeps (:func:`~.checkpoints.depth_due`), with its
    poses and in its scale; from ``cache`` when it holds them.  ``K`` and ``size`` (width, height)
    are the working camera's, ``grays`` the dense-size grey images of at least the checkpoint's frames."""
    m = cp.n_frames
    due = [r for r in depth_due(m) if cp.registered[r]]
    gaps = sorted(pair_gaps(params.window, params.strides))
    key = checkpoint_key(inputs.digests[:m], params.registration, gaps)
    shape = grays[0].shape[:2] if len(grays) else (0, 0)
    out: dict[int, FrameDepth | None] = {}
    for r in due:
        if cache is not None:
            found, fd = cache.get_depth(m, key, r, shape)
            if found:
                out[r] = fd
    missing = [r for r in due if r not in out]
    if not missing:
        return out
    Kf = K.astype(np.float64).copy()
    Kf[0, 0] *= cp.focal_factor
    Kf[1, 1] *= cp.focal_factor
    Kd, _ = dense_camera(Kf, size, params.dense_scale)
    sweeper = checkpoint_sweeper(cp, inputs, K, params.registration, gaps, Kd, grays, params.sweep,
                                 params.depth_margin, params.median_filter)
    with ThreadPoolExecutor(max_workers=threads or params.threads) as pool:
        for r, fd in zip(missing, pool.map(sweeper, missing), strict=True):
            out[r] = fd
            if cache is not None:
                cache.put_depth(m, key, r, fd)
    return out


def reconstruct_classical(frames: Sequence[Frame], camera: CameraModel, config: ReconstructionConfig | None = None,
                          progress: Progress | None = None, params: ClassicalParams | None = None,
                          cache: ReconstructionCache | Path | None = None) -> Reconstruction:
    """Poses, depth and confidence of ``frames`` taken by ``camera`` (see module docstring).

    With ``cache`` (a folder or an open cache) the features and verified pairs are looked up there first (what the live
    worker computed while capturing) and stored there when computed; the result is the same.
    The two worker threads are the parallelism: every numerical kernel runs on one thread
    (:mod:`perception.threads`).
    """
    with single_kernel_threads():
        return _reconstruct(frames, camera, config, progress, params, cache)


def _reconstruct(frames: Sequence[Frame], camera: CameraModel, config: ReconstructionConfig | None,
                 progress: Progress | None, params: ClassicalParams | None,
                 cache: ReconstructionCache | Path | None) -> Reconstruction:
    cfg = config or ReconstructionConfig.model_validate({})
    prm = params or ClassicalParams()
    say = progress or (lambda f, m: None)
    n = len(frames)
    if n == 0:
        raise ReconstructionFailed("no frames to reconstruct (need at least 3)")
    cam_w = working_camera(camera, cfg)
    ww, wh = cam_w.width, cam_w.height
    K = cam_w.K
    if cache is not None and not isinstance(cache, ReconstructionCache):
        cache = open_cache(Path(cache), camera, cfg, prm)
    t0 = time.perf_counter()
    c0 = time.process_time()
    phases: dict[str, tuple[float, float]] = {}

    def phase(name: str) -> None:
        """Wall and process CPU seconds since the previous phase (logged at the end)."""
        w, c = time.perf_counter() - t0, time.process_time() - c0
        phases[name] = (w - sum(v[0] for v in phases.values()), c - sum(v[1] for v in phases.values()))

    def load(k: int) -> FrameFeatures:
        # a lazy sequence decodes the frame here: one image per worker in memory
        return frame_features(frames[k], camera, cfg, prm, cache)

    # OpenCV and BLAS release the GIL: two worker threads keep both cores busy.
    indices: list[int] = []
    with ThreadPoolExecutor(max_workers=prm.threads) as pool:
        loaded: list[FrameFeatures] = []
        for k, ff in enumerate(pool.map(load, range(n))):
            indices.append(ff[0])
            loaded.append(ff)
            say(0.15 * (k + 1) / n, f"features {k + 1}/{n}")
    feats = [ff[2] for ff in loaded]
    phase("features")
    usable = np.array([len(ft) >= prm.min_features for ft in feats])
    log.info("features: %s per frame (%.1f s)", [len(ft) for ft in feats], time.perf_counter() - t0)

    pairs = [(i, j) for i, j in select_pairs(n, prm.window, prm.strides, prm.all_pairs_up_to)
             if usable[i] and usable[j]]

    def match(ij: tuple[int, int]) -> PairGeometry | None:
        return pair_geometry(ij[0], ij[1], loaded[ij[0]], loaded[ij[1]], K, prm, cache)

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

    phase("matching")
    tracks = build_tracks([len(ft) for ft in feats], {(g.i, g.j): g.matches for g in verified},
                          [ft.xy for ft in feats])
    inputs = PrefixInputs([ft.xy for ft in feats], [ff[1] for ff in loaded], verified)
    _, dsize = dense_camera(K, (ww, wh), prm.dense_scale)
    gray_d = [dense_gray(ft.gray, dsize) for ft in feats]
    start: RegistrationStart | None = None
    swept: dict[int, tuple[FrameDepth, RegistrationStart]] = {}  # frame -> depth at a checkpoint, its poses
    # What the live worker did during the capture, or the same now.  A survey that matches every
    # pair (at most all_pairs_up_to frames) registers from scratch with them all: the checkpoints
    # hold the gap pairs only, and starting from them lost brighton_beach's scale fit (18 frames).
    for m in checkpoint_sizes(n) if n > prm.all_pairs_up_to else []:
        start = prefix_checkpoint(m, inputs, K, prm, start, cache)
        if start is not None:
            for r, fd in prefix_depths(start, inputs, gray_d, K, (ww, wh), prm, cache).items():
                if fd is not None:
                    swept[r] = (fd, start)
    state, gauge = register_incremental(n, K, tracks, verified, prm.registration,
                                        lambda fr: say(0.4 + 0.2 * fr, "registration"), start=start)
    n_reg = int(state.registered.sum())
    if n_reg < 3:
        bad = [indices[k] for k in range(n) if not state.registered[k]]
        reason = (f"{int((~usable).sum())} frames have fewer than {prm.min_features} features, "
                  f"{len(verified)} of {len(pairs)} pairs verified")
        raise ReconstructionFailed(f"only {n_reg} of {n} frames registered (need 3): {reason}; "
                                   f"unregistered frame indices {bad}")
    phase("registration")
    log.info("registered %d/%d frames, BA RMS %.2f px (%.1f s)", n_reg, n, state.ba_rms_px, time.perf_counter() - t0)

    # Scale: median sparse depth in the gauge camera = 1.
    obs = np.flatnonzero((tracks.image == gauge) & state.point_ok[tracks.track])
    z_g = (state.points[tracks.track[obs]] @ state.R[gauge].T + state.t[gauge])[:, 2]
    s = 1.0 / float(np.median(z_g[z_g > 0])) if np.any(z_g > 0) else 1.0
    state.t *= s
    state.points *= s
    Kd, _ = dense_camera(state.Kf, (ww, wh), prm.dense_scale)
    dw, dh = dsize
    depth_w = np.zeros((n, dh, dw), np.float32)
    stats: dict[int, FrameDepth] = reuse_swept(swept, state, Kd)
    reg_idx = np.flatnonzero(state.registered)
    todo = [int(r) for r in reg_idx if int(r) not in stats]
    sweeper = DepthSweeper(state.R, state.t, state.registered, state.points, state.point_ok, tracks, Kd, gray_d,
                           prm.sweep, prm.depth_margin, prm.median_filter)
    log.info("depth: %d frames swept at registration checkpoints, %d now", len(stats), len(todo))
    # One frame's sweep per thread (OpenCV's remap and box filters release the GIL).
    with ThreadPoolExecutor(max_workers=prm.threads) as pool:
        for k, (r, out) in enumerate(zip(todo, pool.map(sweeper, todo), strict=True)):
            if out is not None:
                stats[r] = out
            say(0.6 + 0.3 * (k + 1) / max(len(todo), 1), f"depth {k + 1}/{len(todo)}")
    for r, fd in stats.items():
        depth_w[r] = fd.depth

    conf_w = np.zeros_like(depth_w)
    phase("depth")
    for r, fd in stats.items():
        others = [(depth_w[c], state.R[c], state.t[c]) for c in fd.neighbours]
        agree, checked = consistency(depth_w[r], Kd, state.R[r], state.t[r], others, prm.confidence.rel_tol)
        conf_w[r] = combine_confidence(fd.score, fd.margin, fd.textured & (depth_w[r] > 0), agree, checked,
                                       prm.confidence)

    # Depth stays at the resolution it was computed at (K below is in its pixels): memory is
    # O(frames x dense pixels), independent of the frames' size.
    conf_w = np.clip(np.where(depth_w > 0, conf_w, 0.0), 0.0, 1.0).astype(np.float32)

    T_wc = np.tile(np.eye(4), (n, 1, 1))
    T_wc[:, :3, :3] = np.transpose(state.R, (0, 2, 1))
    T_wc[:, :3, 3] = -np.einsum("nji,nj->ni", state.R, state.t)  # camera centres
    T_wc[~state.registered] = np.eye(4)
    say(1.0, f"registered {n_reg}/{n}")
    phase("confidence")
    log.info("classical reconstruction done in %.1f s (wall/CPU s: %s)%s", time.perf_counter() - t0,
             ", ".join(f"{k} {w:.1f}/{c:.1f}" for k, (w, c) in phases.items()),
             f"; cache {cache.stats.to_report()}" if cache is not None else "")
    return Reconstruction(
        T_wc=T_wc, K=np.repeat(Kd[None], n, axis=0), depth=depth_w, depth_conf=conf_w,
        frame_indices=np.array(indices, dtype=np.int64), registered=state.registered.copy(),
        backend="classical", metric=False,
    )
