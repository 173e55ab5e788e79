"""Openings from evidence: entrance error, confidence and false positives, ours against a baseline, in one run.

Scenes the project did not only generate itself: photo-textured bundles
(:mod:`mission.sim.texture_bank.bundles`, TEST split crops, altitude 20-60 m, ground sample
distance tied to altitude) of culvert, vent and field layouts; the same layouts with the opening
painted over (negatives); procedural bundles (:mod:`mission.sim.synth`); and, with ``--real``,
the full-resolution ``brighton_beach`` photos (no opening).  Each scene runs the real pipeline to
the end of segmentation (oracle geometry on synthetic bundles, whose truth holds depth; the CPU
reconstruction and scale on brighton_beach); its reconstruction, frames and semantic cloud are
cached under ``--work``, then both detectors judge the same inputs:

* **baseline**: ``perception/segmentation/openings.py`` at ``--baseline-rev`` (loaded from git);
* **ours**: the working tree's :func:`perception.segmentation.openings.best_opening` with views.

Printed per scene: horizontal error (m) of the chosen opening against the truth's entrance (or
``FP`` where the scene has none), its confidence, and the number of credible candidates; then
the hit rate (within 1 m) on scenes with an opening, false positives on scenes without, and the
per-frame cost of the view evidence.

Run: ``python benchmarks/bench_openings.py --work /tmp/bench_open [--count 12] [--real]``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import pickle
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from types import ModuleType

import numpy as np
from scipy import ndimage

from mission import pipeline
from mission.sim.synth.generate import SynthParams, synthesize_with_stats
from mission.sim.synth.scene import SynthScene
from mission.sim.texture_bank.bank import load_bank
from mission.sim.texture_bank.bundles import BundleSpec
from mission.sim.texture_bank.retexture import retexture
from mission.sim.texture_bank.sensor import randomise_frame
from perception.errors import DropzoneError
from perception.segmentation import openings

REPO = Path(__file__).resolve().parents[1]
KINDS = ("culvert", "vent", "field")


def erase_opening(scene: SynthScene) -> SynthScene:
    """``scene`` with its opening (and the structure framing it) filled to the surrounding ground
    and painted as that ground, unshaded: a layout with no entrance."""
    op = scene.class_id == 10
    frame = ndimage.binary_dilation(op, iterations=max(1, round(0.5 / scene.res))) & np.isin(scene.class_id, (8, 10))
    ring = ndimage.binary_dilation(frame, iterations=max(2, round(1.0 / scene.res))) & ~frame
    cls, height = scene.class_id.copy(), scene.height.copy()
    vals, cnt = np.unique(cls[ring], return_counts=True)
    cls[frame] = vals[np.argmax(cnt)] if len(vals) else 3
    height[frame] = np.median(height[ring])
    albedo, radiance = scene.albedo.copy(), scene.radiance.copy()
    albedo[frame] = np.median(albedo[ring], axis=0)
    radiance[frame] = np.median(radiance[ring], axis=0)
    return replace(scene, class_id=cls, height=height, albedo=albedo, radiance=radiance)


def scene_list(count: int, first_seed: int) -> list[dict]:
    """Specs: for each seed a texture bundle (kind in turn); every third seed also its erased
    twin; two textured culverts from 60 m at 10 cm per pixel; and one procedural bundle per kind."""
    out = []
    for k in range(count):
        seed = first_seed + k
        rng = np.random.default_rng([seed, 18, 3])
        alt = float(rng.uniform(20, 60))
        gsd = float(np.clip(alt / rng.uniform(600, 1000), 0.02, 0.10))
        kind = KINDS[k % 3]
        out.append({"name": f"tex_{kind}_{seed}", "kind": kind, "seed": seed, "alt": alt, "gsd": gsd,
                    "texture": True, "erase": False})
        if k % 3 == 2:
            out.append({"name": f"tex_{kind}_{seed}_none", "kind": kind, "seed": seed, "alt": alt, "gsd": gsd,
                        "texture": True, "erase": True})
    for k in range(2):  # culvert mouths from 60 m at the coarsest ground sample distance: few pixels
        seed = first_seed + 50 + k
        out.append({"name": f"tex_culvert60_{seed}", "kind": "culvert", "seed": seed, "alt": 60.0, "gsd": 0.10,
                    "texture": True, "erase": False})
    for k, kind in enumerate(KINDS):
        alt = (25.0, 40.0, 60.0)[k]
        out.append({"name": f"proc_{kind}_{first_seed + k}", "kind": kind, "seed": first_seed + k, "alt": alt,
                    "gsd": alt / 800, "texture": False, "erase": False})
    return out


def write_scene(spec: dict, data: Path, root: Path, frames: int) -> Path:
    out = root / spec["name"]
    if (out / "frames.csv").exists():
        return out
    bank = load_bank(data, "test") if spec["texture"] else None
    rng = np.random.default_rng([spec["seed"], 19])

    def scene_hook(s: SynthScene) -> SynthScene:
        s = erase_opening(s) if spec["erase"] else s
        return retexture(s, bank, rng) if bank is not None else s

    def frame_hook(rgb: np.ndarray, i: int) -> np.ndarray:
        return randomise_frame(rgb, np.random.default_rng([spec["seed"], 20, i])) if bank is not None else rgb

    params = BundleSpec(spec["kind"], spec["seed"], spec["alt"], spec["gsd"]).params(320, 240, frames)
    if not spec["texture"]:
        params = SynthParams(**{**params.__dict__, "sensor_noise": 2.0})
    synthesize_with_stats(params, out, scene_hook=scene_hook, frame_hook=frame_hook)
    return out


def run_to_segment(bundle: Path, work: Path, oracle: str | None) -> dict:
    """The pipeline to the end of segmentation, capturing its reconstruction and cloud (cached)."""
    cache = work / "cache" / f"{bundle.name}.pkl"
    if cache.exists():
        return pickle.loads(cache.read_bytes())
    got: dict = {}
    real = pipeline._segment

    def spy(run: pipeline._Run, recon, *rest):  # type: ignore[no-untyped-def]  # rest: the views dict
        cloud = real(run, recon, *rest)
        got.update(recon=recon, cloud=cloud)
        return cloud

    pipeline._segment = spy  # type: ignore[assignment]
    t0 = time.perf_counter()
    try:
        pipeline.run_survey(bundle, work / "out" / bundle.name, oracle=oracle, stop_after="segment")  # type: ignore[arg-type]
    except DropzoneError as exc:
        got["error"] = f"{type(exc).__name__}: {exc}"
    finally:
        pipeline._segment = real  # type: ignore[assignment]
    got["seconds"] = time.perf_counter() - t0
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_bytes(pickle.dumps(got))
    return got


def baseline_module(rev: str) -> ModuleType:
    src = subprocess.run(["git", "-C", str(REPO), "show", f"{rev}:perception/segmentation/openings.py"],
                         check=True, capture_output=True, text=True).stdout
    spec = importlib.util.spec_from_loader("openings_baseline", loader=None)
    assert spec is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    exec(compile(src, f"{rev}:openings.py", "exec"), mod.__dict__)
    return mod


def truth_xyz(bundle: Path) -> np.ndarray | None:
    f = bundle / "groundtruth" / "scene.json"
    if not f.exists():
        return None
    ent = json.loads(f.read_text()).get("entrance")
    return np.asarray(ent["xyz"] if isinstance(ent, dict) else ent, np.float64) if ent is not None else None


def _cell(found, truth: np.ndarray | None) -> tuple[str, float | None, float | None]:  # type: ignore[no-untyped-def]
    """Printed cell, horizontal error (m; None without truth) and confidence of a chosen opening."""
    if found is None:
        return "none", None, None
    err = float(np.hypot(*(found.target.xyz[:2] - truth[:2]))) if truth is not None else None
    return (f"{err:.2f} m" if err is not None else "FP"), err, found.confidence


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="scratch folder (bundles and cached stages)")
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--count", type=int, default=12, help="photo-textured bundles (kinds in turn)")
    ap.add_argument("--first-seed", type=int, default=700)
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--baseline-rev", default="8c36a0a")
    ap.add_argument("--real", action="store_true", help="also brighton_beach at full resolution (slow: CPU recon)")
    ap.add_argument("--json", type=Path, help="write the per-scene rows here")
    a = ap.parse_args(argv)
    base = baseline_module(a.baseline_rev)
    runs: list[tuple[str, Path, str | None, bool]] = []
    for spec in scene_list(a.count, a.first_seed):
        b = write_scene(spec, a.data, a.work / "bundles", a.frames)
        runs.append((spec["name"], b, "geometry", not spec["erase"]))
    if a.real:
        runs.append(("brighton_beach", a.data / "brighton_beach", None, False))
    rows, view_s, base_s, view_frames = [], 0.0, 0.0, 0
    print(f"{'scene':28s} {'baseline err/conf':>20s} {'ours err/conf':>20s}  ours credible/candidates, cost")
    for name, bundle, oracle, has_opening in runs:
        got = run_to_segment(bundle, a.work, oracle)
        if "cloud" not in got:
            print(f"{name:28s} pipeline refused before segmentation: {got.get('error')}")
            continue
        cloud, recon = got["cloud"], got["recon"]
        truth = truth_xyz(bundle) if has_opening else None
        from perception.bundle import read_bundle  # lazily: only scenes that reached segmentation
        frames = pipeline._LazyFrames(read_bundle(bundle), list(range(len(recon.frame_indices))))
        t0 = time.perf_counter()
        b_found, _ = base.best_opening(cloud, 5000)
        base_s += time.perf_counter() - t0
        t0 = time.perf_counter()
        views = openings.views_from(recon, frames)
        o_found, o_judged = openings.best_opening(cloud, 5000, views=views)
        dt = time.perf_counter() - t0
        view_s += dt
        view_frames += len(views)
        bs, be, bc = _cell(b_found, truth)
        os_, oe, oc = _cell(o_found, truth)
        n_cred = sum(e.credible for e in o_judged)
        print(f"{name:28s} {bs:>10s} {bc if bc is not None else 0:8.2f}  {os_:>10s} {oc if oc is not None else 0:8.2f}"
              f"  {n_cred}/{len(o_judged)}  {1000 * dt / max(1, len(views)):.0f} ms/frame ({len(views)} frames)")
        rows.append({"scene": name, "has_opening": has_opening, "baseline": {"found": b_found is not None,
                     "err_m": be, "conf": bc}, "ours": {"found": o_found is not None, "err_m": oe, "conf": oc},
                     "ours_candidates": [openings.evidence_report(e) for e in o_judged[:5]]})
    for who in ("baseline", "ours"):
        pos = [r for r in rows if r["has_opening"]]
        neg = [r for r in rows if not r["has_opening"]]
        hit = sum(r[who]["err_m"] is not None and r[who]["err_m"] <= 1.0 for r in pos)
        fp = sum(r[who]["found"] for r in neg)
        print(f"{who:9s}: entrance within 1 m on {hit}/{len(pos)} scenes with one; "
              f"invented on {fp}/{len(neg)} scenes without")
    if view_frames:
        print(f"cost per frame over all {view_frames} frames: ours (views + judging) "
              f"{1000 * view_s / view_frames:.1f} ms, baseline (the cloud alone) {1000 * base_s / view_frames:.1f} ms")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
