"""Benchmark: last captured frame -> mission plan, with the live worker (process while capturing)
and without it (the batch baseline), in the same run.

A capture is replayed from a survey bundle (default: a synth culvert made on the fly, 24 frames
at 480x360, the demo's size): its odometry is written first, then its frames one by one at
``--rate-hz`` through :class:`perception.bundle.BundleWriter`, as the daemon's recorder commits
them.  ``live`` starts :func:`mission.live.live_standby` (as the daemon does ahead of a survey),
gives it the survey when the capture starts and releases it after the last frame; ``batch`` runs
the pipeline in a fresh worker after the last frame, as the daemon did before.  Both collect the
result with :func:`mission.live.collect` (the daemon's code).  Printed per mode: seconds from the
last frame to the plan (the pipeline's part of ``last_frame_to_verified_upload_s``; the upload
adds ~0.1-1 s over loopback), what the live worker did during the capture, the worker's CPU
seconds after the last frame (steadier than wall time on a shared machine), the stage timings,
and whether both modes gave the same zone and poses.

    python benchmarks/bench_live.py [BUNDLE] [--rate-hz 2] [--modes batch,live]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


async def _replay(src: Path, dst: Path, rate_hz: float, mode: str, standby_s: float) -> dict:
    from mission.daemon import default_pipeline
    from mission.live import collect, live_standby
    from mission.tlog import read_tlog_odometry
    from perception.bundle import BundleWriter, read_bundle
    from perception.config import Config

    b = read_bundle(src, odometry_loader=read_tlog_odometry)
    bundle, out = dst / "survey", dst / "out"
    cfg = Config()
    args = (bundle, out, cfg)
    live = None
    w = BundleWriter(bundle, b.camera, b.meta)
    o = b.odometry
    for k in range(len(o.t)):
        w.add_odometry(o.t[k], o.position_enu_m[k], o.quat_wxyz[k], o.velocity_enu_m_s[k])
    w.flush()
    if mode == "live":  # as the daemon: a standby worker, warm before the survey, given it at capture start
        from mission.worker import Worker

        live = await Worker(live_standby, (), {}, gated=True, jobs=True).start()
        await asyncio.sleep(standby_s)
        live.send((bundle, out, cfg, None, {}))
    t0 = time.monotonic()
    for i in range(len(b.frames)):
        await asyncio.sleep(max(0.0, t0 + i / rate_hz - time.monotonic()))
        f = b.load_frame(i)
        await asyncio.get_running_loop().run_in_executor(None, w.add_frame, f.image, f.t)
    w.close()
    t_last = time.monotonic()
    c0 = os.times()
    result, live_report = await collect(live, default_pipeline, args, {})
    c1 = os.times()
    cpu = (c1.children_user + c1.children_system) - (c0.children_user + c0.children_system)
    return {"mode": mode, "last_frame_to_plan_s": round(time.monotonic() - t_last, 2),
            "cpu_after_last_frame_s": round(cpu - float(live_report.get("capture_cpu_s", 0.0)), 1),
            "capture_s": round(t_last - t0, 2), "live": live_report,
            "timings_s": result.report.get("timings_s"), "zone": result.report.get("selected_zone"),
            "poses": (out / "poses.csv").read_text() if (out / "poses.csv").exists() else None}


def _synth(dst: Path) -> Path:
    from mission.sim.synth.generate import SynthParams, synthesize

    return Path(synthesize(SynthParams(scene="culvert", seed=0, altitude=20.0, frames=24, width=480, height=360),
                           dst / "scene"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundle", nargs="?", help="survey bundle to replay (default: a synth culvert, 24 x 480x360)")
    ap.add_argument("--rate-hz", type=float, default=2.0, help="frames per second of the replayed capture (sim: 2)")
    ap.add_argument("--modes", default="batch,live", help="comma-separated: batch, live")
    ap.add_argument("--standby-s", type=float, default=20.0,
                    help="seconds the live mode's standby worker warms up before the capture (the daemon starts it "
                         "at start-up and after each survey)")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_live_"))
    try:
        src = Path(a.bundle) if a.bundle else _synth(tmp)
        rows = []
        for mode in a.modes.split(","):
            rows.append(asyncio.run(_replay(src, tmp / mode, a.rate_hz, mode, a.standby_s)))
            r = rows[-1]
            lv = r["live"]
            print(f"{mode:6s}: last frame -> plan {r['last_frame_to_plan_s']:6.1f} s (capture {r['capture_s']} s, "
                  f"worker CPU after it {r['cpu_after_last_frame_s']} s); live: {lv.get('mode')}"
                  + (f", {lv.get('frames')} frames / {lv.get('pairs')} pairs / {lv.get('checkpoints')} checkpoints "
                     f"/ {lv.get('flows')} flow maps during capture, {lv.get('behind')} behind"
                     if "frames" in lv else ""), flush=True)
            print(f"        stages {r['timings_s']}", flush=True)
        if len(rows) == 2:
            same = rows[0]["poses"] == rows[1]["poses"] and rows[0]["zone"] == rows[1]["zone"]
            b, v = rows
            print(f"same poses and zone in both modes: {same}; live / batch: latency "
                  f"{v['last_frame_to_plan_s'] / max(b['last_frame_to_plan_s'], 1e-9):.2f}, CPU after the last frame "
                  f"{v['cpu_after_last_frame_s'] / max(b['cpu_after_last_frame_s'], 1e-9):.2f}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
