"""Training data for the terrain classifier from survey bundles with ``groundtruth/labels/``.

Every ``frame_step``-th frame of each bundle is processed like the classical backend does
(``working_scale``, the same region proposals); each region is labelled with its majority
ground-truth class (nearest-neighbour downsampled labels).  With ``height`` the regions also
get height cues from the bundle's ground-truth depth and poses (``groundtruth/depth/``,
``poses.csv``), standing in for the metric reconstruction the pipeline passes at run time.
With ``depth_noise`` (:mod:`~perception.segmentation.depth_noise`) that depth is first given the
reconstruction's blur, noise and holes on all but ``clean_share`` of the frames, so the cues the
model learns look like the ones a survey computes.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from perception.bundle import read_bundle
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


def bundle_samples(bundles: Sequence[str | Path], params: ClassicalParams | None = None, frame_step: int = 2,
                   height: bool = True, patches: PatchSpec | None = None, seed: int = 0,
                   depth_noise: DepthNoise | None = None) -> Samples:
    """Descriptors, class ids and patches (:class:`PatchSpec`, random centres from ``seed``) of
    the labelled regions of ``bundles``; ``depth_noise`` perturbs the true depth of the height
    cues (per frame from ``seed``, the bundle's position and the frame's)."""
    params = params or ClassicalParams()
    rng = np.random.default_rng([seed, 22])
    if frame_step < 1:
        raise InputError(f"train-terrain: frame_step must be >= 1, got {frame_step}")
    parts: list[Samples] = []
    pp = params.proposer
    if not isinstance(pp, RegionProposer):
        raise InputError("train-terrain: training regions come from the classical RegionProposer")
    for bi, b in enumerate(bundles):
        bundle = read_bundle(b, check_images=False)
        gt = bundle.groundtruth
        if gt is None or not (gt / "labels").is_dir():
            raise InputError(f"train-terrain: {bundle.root} has no groundtruth/labels/")
        poses = None
        if height:
            if not (gt / "poses.csv").is_file() or not (gt / "depth").is_dir():
                raise InputError(f"train-terrain: {bundle.root} has no groundtruth/depth/ + poses.csv for height cues")
            pidx, T = read_poses_csv(gt / "poses.csv")
            poses = dict(zip(pidx.tolist(), T, strict=True))
        for pos in range(0, len(bundle.frames), frame_step):
            frame = bundle.load_frame(pos)
            rec = bundle.frames[pos]
            small = working_image(frame.image, params.scale_for(*frame.image.shape[:2]))
            truth = read_label(gt / "labels" / f"{rec.index:06d}.png")
            if truth.shape != frame.image.shape[:2]:
                raise InputError(f"train-terrain: {gt}/labels/{rec.index:06d}.png is {truth.shape}, "
                                 f"frame {frame.image.shape[:2]}")
            truth_small = resize_labels(truth, *small.shape[:2])
            cues: HeightCues | None = None
            if poses is not None:
                if rec.index not in poses:
                    raise InputError(f"train-terrain: {gt}/poses.csv has no pose of frame {rec.index}")
                depth = read_depth(gt / "depth" / f"{rec.index:06d}.npy")
                if depth_noise is not None:
                    frame_rng = np.random.default_rng([seed, 23, bi, pos])
                    if frame_rng.random() >= depth_noise.clean_share:
                        depth = perturb_depth(depth, frame_rng, depth_noise)
                cues = height_cues(depth, bundle.camera.K, poses[rec.index], small.shape[:2], params.height)
            regions = pp.labels(small, None if cues is None else cues.above)
            parts.append(training_samples(small, regions, truth_small, cues=cues, patches=patches, rng=rng))
        log.info("train-terrain: %s: %d regions so far", bundle.root, sum(len(p.labels) for p in parts))
    if not parts:
        raise InputError("train-terrain: no bundles")
    return Samples.concat(parts)
