"""``dropzone survey``: the offline pipeline on a survey bundle."""

from __future__ import annotations

import argparse
import json

from tqdm import tqdm

from perception.config import ORACLES, load_config


def _xyz(text: str) -> tuple[float, float, float]:
    parts = [float(v) for v in text.split(",")]
    if len(parts) not in (2, 3):
        raise argparse.ArgumentTypeError("target must be x,y or x,y,z (world ENU metres)")
    return (parts[0], parts[1], parts[2] if len(parts) == 3 else 0.0)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("survey", help="run the offline pipeline on a survey bundle")
    p.add_argument("bundle", help="survey bundle folder (DESIGN.md format)")
    p.add_argument("--out", required=True, help="output folder (report.json, maps.npz, ...)")
    p.add_argument("--config", help="YAML or TOML config file")
    p.add_argument("--oracle", choices=ORACLES, help="replace perception stages with the bundle's ground truth")
    p.add_argument("--backend", help="reconstruction backend (overrides the config)")
    p.add_argument("--target", type=_xyz, help="entrance position x,y[,z] in world ENU metres (overrides segmentation)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    overrides = {"reconstruction": {"backend": args.backend}} if args.backend else {}
    cfg = load_config(args.config, **overrides)
    bars: dict[str, tqdm] = {}

    def progress(stage: str, fraction: float) -> None:
        bar = bars.get(stage)
        if bar is None:
            bar = bars[stage] = tqdm(total=100, desc=f"{stage:>14}", unit="%", leave=True,
                                     bar_format="{desc} |{bar}| {n:3.0f}% {elapsed}")
        bar.update(round(100 * fraction) - bar.n)
        if fraction >= 1.0:
            bar.close()

    from mission.pipeline import run_survey

    try:
        result = run_survey(args.bundle, args.out, cfg, oracle=args.oracle, progress=progress, target_xyz=args.target)
    finally:
        # Closed before the CLI prints an error line, so that line starts on a line of its own.
        for bar in bars.values():
            bar.close()
    summary = {k: result.report.get(k) for k in ("stopped_after", "selected_zone", "timings_s")}
    print(json.dumps(summary, indent=2))
    print(f"report: {result.out_dir / 'report.json'}")
    return 0
