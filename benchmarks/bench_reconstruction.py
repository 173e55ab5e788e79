"""Benchmark: the classical backend against pycolmap's incremental mapper on the same frames.

For each bundle (default: the real ``brighton_beach`` set; pass synth bundles as arguments) the
classical backend with its defaults, the classical backend with the previous defaults (the
baseline of the same run: 64 sweep planes) and, whenever it is installed (``pip install
.[bench]``), pycolmap run, each in its own spawned process (so peak RSS is each one's own), on the frames resized
to ``--width`` with the known intrinsics of ``camera.json`` held fixed.  Printed per method:
registered frames, Sim(3)-aligned ATE against ``groundtruth/poses.csv`` (m and % of path), wall
and CPU time and peak RSS; for ours also the depth metrics where ``groundtruth/depth`` exists
(depth scaled by the Sim(3) fit, so it measures shape, not the metric grounding).

    python benchmarks/bench_reconstruction.py [BUNDLE ...] [--width 640] [--no-colmap] [--no-previous]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DEFAULT = ROOT.parent / "shared" / "data" / "brighton_beach"


def _peak_rss_mb() -> float:
    """This process's peak resident set (VmHWM, MB); unlike ru_maxrss it restarts at exec."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


#: The classical backend's settings before this benchmark's last tuning (issue 20), run as the baseline.
PREVIOUS = {"n_planes": 64}


def _ours(bundle: str, width: int, q: mp.Queue, sweep: dict | None = None) -> None:
    from dataclasses import replace

    from perception.backends.classical.backend import ClassicalParams, reconstruct_classical
    from perception.bundle import read_bundle
    from perception.config import ReconstructionConfig

    b = read_bundle(bundle)
    frames = list(b.iter_frames())
    prm = ClassicalParams()
    if sweep:
        prm = replace(prm, sweep=replace(prm.sweep, **sweep))
    t0, c0 = time.perf_counter(), time.process_time()
    rec = reconstruct_classical(frames, b.camera, ReconstructionConfig(working_width=width), params=prm)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    q.put({"index": rec.frame_indices, "T_wc": rec.T_wc, "registered": rec.registered, "wall": wall, "cpu": cpu,
           "depth": rec.depth, "conf": rec.depth_conf,
           "rss_mb": _peak_rss_mb()})


def _colmap(bundle: str, width: int, q: mp.Queue) -> None:
    import cv2
    import pycolmap

    from perception.bundle import read_bundle

    b = read_bundle(bundle)
    cam = b.camera.scaled(width, int(round(b.camera.height * width / b.camera.width)))
    tmp = Path(tempfile.mkdtemp(prefix="bench_colmap_"))
    try:
        img_dir = tmp / "images"
        img_dir.mkdir()
        names = []
        for f in b.iter_frames():
            name = f"{f.index:06d}.png"
            img = cv2.resize(f.image, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
            cv2.imwrite(str(img_dir / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            names.append(name)
        t0, c0 = time.perf_counter(), time.process_time()
        db = tmp / "db.db"
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "PINHOLE"
        reader.camera_params = f"{cam.fx},{cam.fy},{cam.cx},{cam.cy}"
        ext = pycolmap.FeatureExtractionOptions()
        ext.use_gpu = False
        ext.num_threads = 2
        pycolmap.extract_features(db, img_dir, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                  extraction_options=ext, device=pycolmap.Device.cpu)
        match = pycolmap.FeatureMatchingOptions()
        match.use_gpu = False
        match.num_threads = 2
        if len(names) <= 20:
            pycolmap.match_exhaustive(db, matching_options=match, device=pycolmap.Device.cpu)
        else:
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = 10
            pycolmap.match_sequential(db, matching_options=match, pairing_options=pairing, device=pycolmap.Device.cpu)
        opts = pycolmap.IncrementalPipelineOptions()
        opts.ba_refine_focal_length = False
        opts.ba_refine_principal_point = False
        opts.ba_refine_extra_params = False
        opts.num_threads = 2
        out = tmp / "sparse"
        out.mkdir()
        models = pycolmap.incremental_mapping(db, img_dir, out, options=opts)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        index, T, reg = [], [], []
        best = max(models.values(), key=lambda r: r.num_reg_images()) if models else None
        by_name = {}
        if best is not None:
            for img in best.images.values():
                if not img.has_pose:
                    continue
                cfw = img.cam_from_world() if callable(img.cam_from_world) else img.cam_from_world
                M = np.eye(4)
                M[:3, :4] = cfw.matrix()
                by_name[img.name] = np.linalg.inv(M)
        for name in names:
            index.append(int(name[:6]))
            reg.append(name in by_name)
            T.append(by_name.get(name, np.eye(4)))
        q.put({"index": np.array(index), "T_wc": np.stack(T), "registered": np.array(reg), "wall": wall, "cpu": cpu,
               "rss_mb": _peak_rss_mb()})
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _run(target, bundle: str, width: int, *extra) -> dict | str:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=target, args=(bundle, width, q, *extra))
    p.start()
    try:
        res = q.get(timeout=1800)
    except Exception as exc:  # noqa: BLE001 — report any failure of the child as a line
        res = f"failed: {exc!r}"
    p.join()
    if p.exitcode not in (0, None) and isinstance(res, str):
        res = f"failed (exit {p.exitcode})"
    return res


def _report(name: str, bundle: Path, res: dict | str) -> None:
    from perception.eval_depth import depth_metrics
    from perception.groundtruth import read_depth, read_poses_csv
    from perception.resample import resize_nearest
    from perception.trajectory_metrics import align_sim3, ate, match_by_index, path_length_m

    if isinstance(res, str):
        print(f"  {name:10s} {res}")
        return
    reg = res["registered"]
    idx_gt, T_gt = read_poses_csv(bundle / "groundtruth" / "poses.csv")
    _, T_e, T_g = match_by_index(res["index"][reg], res["T_wc"][reg], idx_gt, T_gt)
    line = f"  {name:10s} registered {int(reg.sum()):3d}/{len(reg):3d}"
    if len(T_e) >= 3:
        e = ate(T_e, T_g).rmse
        L = path_length_m(T_gt)
        line += f"  ATE {e:7.3f} m ({100 * e / L:5.2f}% of {L:.0f} m)"
    line += f"  wall {res['wall']:6.1f} s  cpu {res['cpu']:6.1f} s  peak RSS {res['rss_mb']:6.0f} MB"
    print(line)
    depth_dir = bundle / "groundtruth" / "depth"
    if "depth" in res and depth_dir.is_dir() and len(T_e) >= 3:
        s = align_sim3(T_e, T_g).s
        gt = np.stack([read_depth(depth_dir / f"{i:06d}.npy") for i in res["index"]])
        m = depth_metrics(res["depth"] * s, res["conf"], gt)
        d = resize_nearest(res["depth"], *gt.shape[1:]) * s  # compared at the truth's pixels
        rel = np.abs(d - gt) / np.where(gt > 0, gt, 1.0)
        good = float(np.mean((rel < 0.05) & (gt > 0) & (d > 0)))
        print(f"  {'':10s} depth AbsRel {m['depth_absrel']:.4f}  δ<1.25 {m['depth_delta1']:.4f}  "
              f"conf≥0.5 coverage {m['depth_conf_coverage']:.3f}  pixels with rel. error < 5%: {good:.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundles", nargs="*", type=Path, default=[DEFAULT])
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--no-colmap", action="store_true")
    ap.add_argument("--no-previous", action="store_true", help="skip the classical baseline with the previous defaults")
    args = ap.parse_args()
    try:
        import pycolmap  # noqa: F401
        have_colmap = not args.no_colmap
    except ImportError:
        have_colmap = False
        print("pycolmap not installed: baseline skipped (pip install pycolmap)")
    for bundle in args.bundles:
        print(f"{bundle} (working width {args.width})")
        _report("classical", bundle, _run(_ours, str(bundle), args.width))
        if not args.no_previous:
            _report("prev", bundle, _run(_ours, str(bundle), args.width, PREVIOUS))
        if have_colmap:
            _report("pycolmap", bundle, _run(_colmap, str(bundle), args.width))


if __name__ == "__main__":
    main()
