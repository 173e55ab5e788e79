"""Benchmark: a real survey at real size — ``../shared/data/caliterra`` (75 photos, 1280x960).

Two runs of :func:`mission.pipeline.run_survey` in the same process, each printing wall time,
CPU time and peak RSS per stage (the pipeline's own figures) and the outcome:

1. ``as recorded``: the bundle as it is.  Its odometry is the camera's 1 Hz GPS (metres of noise,
   1 s stamps, altitude flattened), and the metric-scale stage is expected to refuse with
   ScaleInconsistent: the fit disagrees with the photos beyond the GPS noise (residuals grow with
   the stride).  A refusal is the correct answer here; it still writes report.json/report.html.
2. ``photo-consistent odometry``: the same photos with the GPS track replaced by the
   reconstruction's own camera centres, mapped onto the GPS frame by their best Sim(3)
   (closed-form Umeyama on absolute positions).  This is a measuring device, not a product path:
   it lets every stage after scale (segmentation, lifting, traversability, zones, planning, the
   ortho and the report) run at this size, so their time and memory are measured.  The first
   run's reconstruction cache is reused, so the second run's reconstruct stage is cheap.

When pycolmap is installed (the ``bench`` extra), COLMAP's incremental mapper runs on the same
photos (``bench_reconstruction``'s baseline, 640 px) and the three tracks are compared after their
best Sim(3): ours against the GPS, COLMAP's against the GPS, and ours against COLMAP's.  Two
independent reconstructions that agree with each other and not with the GPS say the GPS is at fault.

    python benchmarks/bench_caliterra.py [--data ../shared/data] [--work /tmp/bench_caliterra] [--no-colmap]
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
#: The bounds the figures are compared with: a real survey in 3 minutes and 2 GB (issue 20).
BOUND_S, BOUND_MB = 180.0, 2048.0


def _survey(bundle: Path, out: Path, label: str, target: tuple[float, float, float] | None = None) -> dict:
    from mission.pipeline import run_survey
    from perception.config import Config
    from perception.errors import DropzoneError

    t0, c0 = time.monotonic(), time.process_time()
    outcome = "complete"
    try:
        run_survey(bundle, out, Config(), target_xyz=target)
    except DropzoneError as exc:
        outcome = f"{type(exc).__name__}: {str(exc)[:160]}"
    wall, cpu = time.monotonic() - t0, time.process_time() - c0
    report = json.loads((out / "report.json").read_text())
    rss, cpu_s = report.get("peak_rss_mb", {}), report.get("cpu_s", {})
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\n== {label}: {outcome}")
    print(f"   total {wall:.1f} s wall (issue 20's bound {BOUND_S:.0f} s), {cpu:.1f} s CPU (this process); "
          f"peak RSS {peak_mb:.0f} MB (bound {BOUND_MB:.0f} MB); report.html "
          f"{'written' if (out / 'report.html').exists() else 'MISSING'}")
    maps = out / "maps.npz"
    if maps.exists():
        with np.load(maps) as m:
            print(f"   map {m['known'].shape[1]}x{m['known'].shape[0]} cells, {100 * m['known'].mean():.0f} % known")
    for stage, sec in report.get("timings_s", {}).items():
        print(f"   {stage:<15} {sec:7.2f} s wall {cpu_s.get(stage, float('nan')):7.2f} s CPU   "
              f"peak RSS so far {rss.get(stage, float('nan')):6.0f} MB")
    return report


def _photo_consistent_bundle(src: Path, poses_csv: Path, dst: Path) -> Path:
    """A copy of ``src`` whose odometry follows the reconstruction's camera centres (see module doc)."""
    from perception.sim3 import umeyama

    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    for name in ("camera.json", "survey.json", "frames.csv"):
        shutil.copy(src / name, dst / name)
    (dst / "frames").symlink_to((src / "frames").resolve())
    poses = np.loadtxt(poses_csv, delimiter=",", skiprows=1)
    idx, centres = poses[:, 0].astype(int), poses[:, 1:].reshape(-1, 4, 4)[:, :3, 3]
    frames = np.loadtxt(src / "frames.csv", delimiter=",", skiprows=1, usecols=(0, 1))
    odo = np.loadtxt(src / "odometry.csv", delimiter=",", skiprows=1)
    gps = np.stack([np.interp(frames[idx, 1], odo[:, 0], odo[:, k]) for k in (1, 2, 3)], axis=1)
    s, R, t = umeyama(centres, gps)
    fitted = s * centres @ R.T + t
    print(f"   Sim(3) of the camera centres onto the GPS: s = {s:.3f}, residual RMS "
          f"{np.sqrt(np.mean(np.sum((fitted - gps) ** 2, axis=1))):.1f} m over {len(idx)} frames")
    rows = []
    for k, i in enumerate(idx):  # the attitude of the nearest GPS row; velocities are not used by the fit
        q = odo[np.argmin(np.abs(odo[:, 0] - frames[i, 1])), 4:8]
        rows.append([frames[i, 1], *fitted[k], *q, 0.0, 0.0, 0.0])
    np.savetxt(dst / "odometry.csv", np.asarray(rows), delimiter=",", fmt="%.6f",
               header="t,x,y,z,qw,qx,qy,qz,vx,vy,vz", comments="")
    return dst


def _horizontal_rms_m(a: np.ndarray, b: np.ndarray) -> float:
    """Horizontal RMS (m) of ``a`` (n, 3) mapped onto ``b`` (n, 3) by their best Sim(3)."""
    from perception.sim3 import umeyama

    s, R, t = umeyama(a, b)
    e = s * a @ R.T + t - b
    return float(np.sqrt(np.mean(np.sum(e[:, :2] ** 2, axis=1))))


def _colmap_check(src: Path, poses_csv: Path) -> None:
    """Our track, COLMAP's and the GPS against each other (see module doc)."""
    from bench_reconstruction import _colmap, _run

    from perception.sim3 import umeyama

    res = _run(_colmap, str(src), 640)
    if isinstance(res, str):
        print(f"\n== pycolmap: {res}")
        return
    poses = np.loadtxt(poses_csv, delimiter=",", skiprows=1)
    ours = dict(zip(poses[:, 0].astype(int), poses[:, 1:].reshape(-1, 4, 4)[:, :3, 3], strict=True))
    theirs = {int(i): T[:3, 3] for i, T, ok in zip(res["index"], res["T_wc"], res["registered"], strict=True) if ok}
    common = sorted(set(ours) & set(theirs))
    frames = np.loadtxt(src / "frames.csv", delimiter=",", skiprows=1, usecols=(0, 1))
    odo = np.loadtxt(src / "odometry.csv", delimiter=",", skiprows=1)
    gps = np.stack([np.interp(frames[common, 1], odo[:, 0], odo[:, k]) for k in (1, 2, 3)], axis=1)
    a, b = np.stack([ours[i] for i in common]), np.stack([theirs[i] for i in common])
    s, R, t = umeyama(b, gps)
    print(f"\n== pycolmap: {len(theirs)}/{len(res['index'])} registered in {res['wall']:.1f} s wall, "
          f"{res['cpu']:.1f} s CPU")
    print(f"   horizontal RMS after the best Sim(3) over {len(common)} frames: ours vs GPS "
          f"{_horizontal_rms_m(a, gps):.2f} m, COLMAP vs GPS {_horizontal_rms_m(b, gps):.2f} m, ours vs COLMAP "
          f"{_horizontal_rms_m(a, s * b @ R.T + t):.2f} m (in the GPS's metres)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_caliterra"))
    ap.add_argument("--no-colmap", action="store_true", help="skip the pycolmap cross-check")
    args = ap.parse_args()
    src = args.data / "caliterra"
    if not src.is_dir():
        print(f"skip: {src} not found")
        return 0
    args.work.mkdir(parents=True, exist_ok=True)
    as_recorded = args.work / "as_recorded"
    _survey(src, as_recorded, "as recorded (GPS odometry)")
    consistent = _photo_consistent_bundle(src, as_recorded / "poses_unscaled.csv", args.work / "consistent")
    out = args.work / "consistent_out"
    if (as_recorded / "cache").is_dir():  # the reconstruction cache: same frames, same features
        shutil.rmtree(out, ignore_errors=True)
        shutil.copytree(as_recorded / "cache", out / "cache")
    _survey(consistent, out, "photo-consistent odometry (measuring every stage)")
    try:
        import pycolmap  # noqa: F401
    except ImportError:
        print("\npycolmap not installed: the cross-check is skipped (pip install -e '.[bench]')")
        return 0
    if not args.no_colmap:
        _colmap_check(src, as_recorded / "poses_unscaled.csv")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
