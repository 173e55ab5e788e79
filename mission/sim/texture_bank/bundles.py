"""Survey bundles of photo-textured scenes with domain randomisation, for training and held-out tests.

Each bundle is a project scene layout (culvert, vent, field in turn) repainted from the texture
bank, flown at a random altitude with a focal length giving a ground sample distance of 2-10 cm,
every frame passed through :func:`~mission.sim.texture_bank.sensor.randomise_frame`.

    python -m mission.sim.texture_bank.bundles --data ../shared/data --split train --count 12 --out DIR
"""

from __future__ import annotations

import argparse
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mission.sim.synth.generate import SynthParams, synthesize_with_stats
from mission.sim.synth.scene import SCENE_KINDS
from mission.sim.texture_bank.bank import Split, TextureBank, load_bank
from mission.sim.texture_bank.retexture import retexture
from mission.sim.texture_bank.sensor import randomise_frame

__all__ = ["BundleSpec", "bundle_spec", "write_bundle", "write_bundles"]

log = logging.getLogger("dropzone.synth")


@dataclass(frozen=True)
class BundleSpec:
    """The randomised flight of one bundle: scene kind, seed, altitude (m), ground sample distance (m)."""

    kind: str
    seed: int
    altitude_m: float
    gsd_m: float

    def params(self, width: int, height: int, frames: int) -> SynthParams:
        return SynthParams(scene=self.kind, seed=self.seed, altitude=self.altitude_m, frames=frames, width=width,
                           height=height, fx=self.altitude_m / self.gsd_m,
                           path_m=float(np.clip(0.3 * frames * width * self.gsd_m, 4.0, 40.0)), scene_res=0.1,
                           sensor_noise=0.0)


def bundle_spec(seed: int) -> BundleSpec:
    """A deterministic random :class:`BundleSpec` for ``seed``."""
    rng = np.random.default_rng([seed, 18])
    kind = SCENE_KINDS[seed % len(SCENE_KINDS)]
    return BundleSpec(kind, seed, float(rng.uniform(15, 45)), float(rng.uniform(0.02, 0.10)))


def write_bundle(spec: BundleSpec, bank: TextureBank, out_dir: str | Path, width: int = 320, height: int = 240,
                 frames: int = 6) -> Path:
    """Write one photo-textured bundle (see module docstring) and return its folder."""
    rng = np.random.default_rng([spec.seed, 19])

    def frame_hook(rgb: np.ndarray, i: int) -> np.ndarray:
        return randomise_frame(rgb, np.random.default_rng([spec.seed, 20, i]))

    res = synthesize_with_stats(spec.params(width, height, frames), out_dir,
                                scene_hook=lambda s: retexture(s, bank, rng), frame_hook=frame_hook)
    return res.root


def write_bundles(data_root: str | Path, split: Split, seeds: list[int], out_root: str | Path, **kw: int) -> list[Path]:
    """:func:`write_bundle` for each seed into ``out_root/<kind>_<seed>``."""
    bank = load_bank(data_root, split)
    out = []
    for s in seeds:
        spec = bundle_spec(s)
        out.append(write_bundle(spec, bank, Path(out_root) / f"{spec.kind}_{s}", **kw))
        log.info("texture bundle %s: %s", out[-1], spec)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="the shared data folder holding brighton_beach/ and caliterra/")
    ap.add_argument("--split", choices=("train", "test"), default="train")
    ap.add_argument("--count", type=int, default=12)
    ap.add_argument("--first-seed", type=int, default=100)
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    paths = write_bundles(a.data, a.split, list(range(a.first_seed, a.first_seed + a.count)), a.out,
                          width=a.width, height=a.height, frames=a.frames)
    print(json.dumps([str(p) for p in paths]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
