"""Classical segmentation speed per 640x480 frame: keyframe discovery + flow propagation versus
per-frame segmentation without propagation (proposals + classification on every frame), in the
same run, on 2 threads.

    python benchmarks/bench_segmentation.py [--bundle DIR] [--frames 40]

Without ``--bundle`` a synthetic culvert bundle is written to a temporary folder.  Wall time
depends on what else runs on the machine; CPU time (process_time) is printed too.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from perception.bundle import read_bundle
from perception.config import SegmentationConfig
from perception.segmentation.classical import ClassicalBackend, working_image


def per_frame_baseline(backend: ClassicalBackend, images: list[np.ndarray]) -> int:
    """Proposals and classification of every frame, no propagation; returns the region count."""
    regions = 0
    p = backend.params
    for img in images:
        small = working_image(img, p.scale_for(*img.shape[:2]))
        props = p.proposer(small)
        labels = np.full(small.shape[:2], -1, np.int32)
        for k, m in enumerate(props.masks):
            labels[m] = k
        backend.classifier.classify_regions(small, labels)
        regions += len(props)
    return regions


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", type=Path, default=None)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    torch.set_num_threads(args.threads)
    root = args.bundle
    if root is None:
        from mission.sim.synth.generate import SynthParams, synthesize

        root = Path(tempfile.mkdtemp(prefix="bench_seg_")) / "culvert"
        synthesize(SynthParams(scene="culvert", seed=0, altitude=20, frames=args.frames), root)
    b = read_bundle(root, check_images=False)
    frames = list(b.iter_frames())[: args.frames]
    h, w = frames[0].image.shape[:2]
    backend = ClassicalBackend(SegmentationConfig())
    images = [f.image for f in frames]

    t0, c0 = time.perf_counter(), time.process_time()
    res = backend.segment(frames)
    prop_wall, prop_cpu = time.perf_counter() - t0, time.process_time() - c0
    t0, c0 = time.perf_counter(), time.process_time()
    regions = per_frame_baseline(backend, images)
    base_wall, base_cpu = time.perf_counter() - t0, time.process_time() - c0
    n = len(frames)
    print(f"frames {n} at {w}x{h}, threads {args.threads}")
    print(f"classical (keyframes + DIS propagation): {prop_wall / n:.3f} s/frame wall, {prop_cpu / n:.3f} s/frame CPU, "
          f"{len(res.keyframes)} keyframes ({res.keyframe_ratio:.0%}), {res.n_instances} instances")
    print(f"per-frame segmentation, no propagation:  {base_wall / n:.3f} s/frame wall, {base_cpu / n:.3f} s/frame CPU, "
          f"{regions / n:.0f} regions/frame (ids not linked across frames)")
    print(f"speed-up (wall): {base_wall / prop_wall:.2f}x; target <= 0.5 s/frame: "
          f"{'met' if prop_wall / n <= 0.5 else 'NOT met'}")


if __name__ == "__main__":
    main()
