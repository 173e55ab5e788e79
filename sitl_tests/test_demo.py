"""`dropzone demo` end to end: scene, sim, daemon and ground station over loopback MAVLink; outputs on disk.

The demo's default runs the CPU perception backends on the captured frames: its selected zone must
be safe in the scene's ground truth and reachable from the entrance there.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from perception.groundtruth import read_terrain
from planner.zone_metrics import zone_metrics_from_report

pytestmark = [pytest.mark.sitl, pytest.mark.slow, pytest.mark.timeout(300)]

REPO = Path(__file__).resolve().parents[1]


def test_demo_flies_the_uploaded_mission_and_writes_the_report(tmp_path):
    out = tmp_path / "dropzone-out"
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "mission.cli", "demo", "--out", str(out), "--frames", "16"],
                          cwd=REPO, capture_output=True, text=True, timeout=280,
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    wall = time.monotonic() - t0
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    text = proc.stdout
    assert "live over MAVLink" in text and "uploaded and verified" in text
    assert "flight (sim)    : completed" in text
    run_dir = Path(json.loads((out / "demo.json").read_text())["out"])
    for name in ("report.html", "report.json", "mission.plan", "mission.waypoints", "zones.png", "side_view.png",
                 "ortho.png", "zones.geojson"):
        assert (run_dir / name).is_file(), name
    report = json.loads((run_dir / "report.json").read_text())
    plan = json.loads((run_dir / "mission.plan").read_text())
    assert report["stopped_after"] == "trajectory"
    assert len(plan["mission"]["items"]) == len(report["mission"]["items"])
    assert report["backend"] == {"reconstruction": "classical", "segmentation": "classical"}
    assert "perception      : reconstruction classical, segmentation classical" in text
    scene = out / "scene" / "groundtruth"
    entrance = np.asarray(json.loads((scene / "scene.json").read_text())["entrance"]["xyz"], dtype=np.float64)
    metrics = zone_metrics_from_report(report, read_terrain(scene / "terrain.npz"), entrance)
    assert metrics["zone_safe"] is True and metrics["zone_reachable"] is True, metrics
    print(f"\ndemo wall time {wall:.1f} s")
