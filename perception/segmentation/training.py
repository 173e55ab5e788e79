"""Training data for the terrain classifier from survey bundles with ``groundtruth/labels/``.

Every ``frame_step``-th frame of each bundle is processed like the classical backend does
(``working_scale``, the same region proposals); each region is labelled with its majority
ground-truth class (nearest-neighbour downsampled labels).  With ``height`` the regions also
get height cues from the bundle's ground-truth depth and poses (``groundtruth/depth/``,
``poses.csv``), standing in for the metric reconstruction the pipeline passes at run time.
With ``depth_noise`` (:mod:`~perception.segmentation.depth_noise`) that depth is first given the
reconstruction's blur, noise and holes on all but ``clean_share`` of the frames, so the cues the
model learns look like the ones a survey computes.  ``surveys`` go one better: outputs of
``dropzone survey`` of labelled bundles, whose regions get the cues of the survey's own metric
reconstruction (``depth.npz`` with its ``K``, ``poses.csv``; depth below ``min_conf`` ignored, no
cues on a frame it did not register), exactly as the pipeline computes them at run time.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from perception.bundle import SurveyBundle, read_bundle
from perception.errors import InputError
from perception.groundtruth import read_depth, read_label, read_poses_csv
from perception.segmentation.classical import ClassicalParams, working_image
from perception.segmentation.depth_noise import DepthNoise, perturb_depth
from perception.segmentation.height_cues import HeightCues, height_cues
from perception.segmentation.masks import resize_labels
from perception.segmentation.proposals import RegionProposer
from perception.segmentation.terrain_classifier import PatchSpec, Samples, training_samples

__all__ = ["bundle_samples"]

log = logging.getLogger("dropzone.segmentation")


CueSource = Callable[[int, tuple[int, int]], HeightCues | None]


def bundle_samples(bundles: Sequence[str | Path], params: ClassicalParams | None = None, frame_step: int = 2,
                   height: bool = True, patches: PatchSpec | None = None, seed: int = 0,
                   depth_noise: DepthNoise | None = None, surveys: Sequence[str | Path] = (),
                   min_conf: float = 0.5) -> Samples:
    """Descriptors, class ids and patches (:class:`PatchSpec`, random centres from ``seed``) of
    the labelled regions of ``bundles`` (true-depth cues; ``depth_noise`` perturbs that depth per
    frame from ``seed``, the bundle's position and the frame's) and of the bundles behind
    ``surveys`` (the survey's reconstructed cues)."""
    params = params or ClassicalParams()
    rng = np.random.default_rng([seed, 22])
    if frame_step < 1:
        raise InputError(f"train-terrain: frame_step must be >= 1, got {frame_step}")
    pp = params.proposer
    if not isinstance(pp, RegionProposer):
        raise InputError("train-terrain: training regions come from the classical RegionProposer")
    sources: list[tuple[SurveyBundle, CueSource | None]] = []
    for bi, b in enumerate(bundles):
        bundle = read_bundle(b, check_images=False)
        sources.append((bundle, _truth_cues(bundle, params, seed, bi, depth_noise) if height else None))
    for out in surveys:
        root, survey_cues = _survey_cues(Path(out), params, min_conf)
        sources.append((read_bundle(root, check_images=False), survey_cues))
    parts: list[Samples] = []
    for bundle, cue_source in sources:
        gt = bundle.groundtruth
        if gt is None or not (gt / "labels").is_dir():
            raise InputError(f"train-terrain: {bundle.root} has no groundtruth/labels/")
        for pos in range(0, len(bundle.frames), frame_step):
            frame = bundle.load_frame(pos)
            rec = bundle.frames[pos]
            small = working_image(frame.image, params.scale_for(*frame.image.shape[:2]))
            truth = read_label(gt / "labels" / f"{rec.index:06d}.png")
            if truth.shape != frame.image.shape[:2]:
                raise InputError(f"train-terrain: {gt}/labels/{rec.index:06d}.png is {truth.shape}, "
                                 f"frame {frame.image.shape[:2]}")
            truth_small = resize_labels(truth, *small.shape[:2])
            cues = None if cue_source is None else cue_source(rec.index, small.shape[:2])
            regions = pp.labels(small, None if cues is None else cues.above)
            parts.append(training_samples(small, regions, truth_small, cues=cues, patches=patches, rng=rng))
        log.info("train-terrain: %s: %d regions so far", bundle.root, sum(len(p.labels) for p in parts))
    if not parts:
        raise InputError("train-terrain: no bundles")
    return Samples.concat(parts)


def _truth_cues(bundle: SurveyBundle, params: ClassicalParams, seed: int, bi: int,
                noise: DepthNoise | None) -> CueSource:
    """Cues from the bundle's true depth and poses (``noise`` perturbing the depth)."""
    gt = bundle.groundtruth
    if gt is None or not (gt / "poses.csv").is_file() or not (gt / "depth").is_dir():
        raise InputError(f"train-terrain: {bundle.root} has no groundtruth/depth/ + poses.csv for height cues")
    pidx, T = read_poses_csv(gt / "poses.csv")
    poses = dict(zip(pidx.tolist(), T, strict=True))
    positions = {rec.index: pos for pos, rec in enumerate(bundle.frames)}

    def cues(index: int, hw: tuple[int, int]) -> HeightCues:
        if index not in poses:
            raise InputError(f"train-terrain: {gt}/poses.csv has no pose of frame {index}")
        depth = read_depth(gt / "depth" / f"{index:06d}.npy")
        if noise is not None:
            frame_rng = np.random.default_rng([seed, 23, bi, positions[index]])
            if frame_rng.random() >= noise.clean_share:
                depth = perturb_depth(depth, frame_rng, noise)
        return height_cues(depth, bundle.camera.K, poses[index], hw, params.height)

    return cues


def _survey_cues(out: Path, params: ClassicalParams, min_conf: float) -> tuple[Path, CueSource]:
    """The bundle a survey output was made from, and cues from its reconstruction."""
    try:
        bundle_dir = Path(json.loads((out / "report.json").read_text())["inputs"]["bundle"])
        d = np.load(out / "depth.npz")
        depth, conf, K = d["depth"], d["depth_conf_u8"].astype(np.float32) / 255.0, d["K"]
        at = {int(i): k for k, i in enumerate(d["frame_indices"])}
    except (OSError, KeyError, ValueError, json.JSONDecodeError) as exc:
        raise InputError(f"train-terrain: {out} is not a survey output with depth.npz (and K) and report.json: "
                         f"{exc}") from exc
    pidx, T = read_poses_csv(out / "poses.csv")
    poses = dict(zip(pidx.tolist(), T, strict=True))

    def cues(index: int, hw: tuple[int, int]) -> HeightCues | None:
        k = at.get(index)
        if k is None or index not in poses:  # not registered: no cues, as at run time
            return None
        return height_cues(np.where(conf[k] >= min_conf, depth[k], 0), K[k], poses[index], hw, params.height)

    return bundle_dir, cues
