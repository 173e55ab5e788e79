"""``dropzone synth``: write a synthetic survey bundle with ground truth."""

from __future__ import annotations

import argparse

from tqdm import tqdm

from mission.sim.synth import SCENE_KINDS, SynthParams, synthesize_with_stats

__all__ = ["register", "run"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synth", help="write a synthetic survey bundle with ground truth")
    p.add_argument("--scene", choices=SCENE_KINDS, default="culvert", help="scene kind")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same bytes)")
    p.add_argument("--altitude", type=float, default=20.0, help="flight height above ground (m)")
    p.add_argument("--frames", type=int, default=40, help="number of frames (2 Hz)")
    p.add_argument("--out", required=True, help="output bundle folder")
    p.add_argument("--width", type=int, default=640, help="image width (px)")
    p.add_argument("--height", type=int, default=480, help="image height (px)")
    p.add_argument("--fov", type=float, default=70.0, help="horizontal field of view (deg)")
    p.add_argument("--wind", type=float, default=0.3, help="wind-driven position jitter std (m)")
    p.add_argument("--odom-noise", type=float, default=0.02, help="odometry white position noise std (m)")
    p.add_argument("--odom-bias", type=float, default=0.005, help="odometry bias random walk (m/sqrt(s))")
    p.add_argument("--time-offset", type=float, default=0.0, help="odometry clock offset (s)")
    p.add_argument(
        "--pattern", choices=("serpentine", "line", "lawnmower"), default="serpentine", help="flight pattern"
    )
    p.add_argument("--format", choices=("png", "jpg"), default="png", help="frame image format")
    p.add_argument("--no-safe-area", action="store_true", help="no traversable ground near the entrance")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    params = SynthParams(
        scene=args.scene,
        seed=args.seed,
        altitude=args.altitude,
        frames=args.frames,
        width=args.width,
        height=args.height,
        fov_deg=args.fov,
        wind=args.wind,
        odom_noise=args.odom_noise,
        odom_bias=args.odom_bias,
        time_offset=args.time_offset,
        pattern=args.pattern,
        image_format=args.format,
        safe_area=not args.no_safe_area,
    )
    with tqdm(total=params.frames, desc="render", unit="frame") as bar:
        result = synthesize_with_stats(params, args.out, progress=lambda done, total: bar.update(done - bar.n))
    print(result.root)
    print(
        f"rendered {result.frames} frames {params.width}x{params.height} in {result.render_s:.1f} s "
        f"({result.render_s / result.frames:.2f} s/frame); scene {result.scene_s:.1f} s; total {result.total_s:.1f} s; "
        f"bundle {result.bytes / 1e6:.1f} MB"
    )
    return 0
