"""Synthetic generator speed: 40 frames at 640x480 per scene kind, and the bundle size.

Baseline in the same run: the same renderer with a 8x finer march and 16 bisection steps (the
accuracy reference), so the figures show what the default step buys and costs.

    python benchmarks/bench_synth.py [--frames 40] [--altitude 20]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

from mission.sim.synth import SynthParams, synthesize_with_stats
from mission.sim.synth.generate import camera_for, plan_scene
from mission.sim.synth.render import Renderer, RenderOptions


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--altitude", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    print(f"{'scene':8} {'alt m':>6} {'render s':>9} {'s/frame':>8} {'total s':>8} {'MB':>6} "
          f"{'ref s/frame':>11} {'depth diff p99 m':>16} {'label agree':>11}")  # fmt: skip
    for kind in ("culvert", "vent", "field"):
        p = SynthParams(scene=kind, seed=args.seed, altitude=args.altitude, frames=args.frames)
        with tempfile.TemporaryDirectory() as tmp:
            r = synthesize_with_stats(p, tmp)
        scene, flight = plan_scene(p)
        cam = camera_for(p)
        renderer = Renderer(scene)
        fine = RenderOptions(z_step_m=0.01, bisect=16)
        diffs, agree, t_ref = [], [], 0.0
        for T in flight.T_wc[:: max(1, len(flight.T_wc) // 5)]:
            _, d, lab = renderer.render(T, cam)
            t0 = time.perf_counter()
            _, d_ref, lab_ref = renderer.render(T, cam, fine)
            t_ref += time.perf_counter() - t0
            both = (d > 0) & (d_ref > 0)
            diffs.append(np.abs(d - d_ref)[both])
            agree.append(np.mean(lab == lab_ref))
        n_ref = len(agree)
        print(f"{kind:8} {args.altitude:6.0f} {r.render_s:9.2f} {r.render_s / r.frames:8.3f} {r.total_s:8.2f} "
              f"{r.bytes / 1e6:6.1f} {t_ref / n_ref:11.3f} {np.percentile(np.concatenate(diffs), 99):16.4f} "
              f"{np.mean(agree):11.4f}")  # fmt: skip


if __name__ == "__main__":
    main()
