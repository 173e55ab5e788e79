"""``dropzone survey --backend vggt`` end to end with the tiny reference model (random weights).

The numbers are meaningless; this checks the plumbing: registry, checkpoint + sidecar config,
preprocessing, conversion to our Reconstruction, metric scaling and the outputs.
"""

import json
import shutil

import numpy as np
import pytest

from mission.cli import main
from mission.sim.synth.generate import SynthParams, synthesize
from perception.groundtruth import read_poses_csv
from tests.conftest import SHARED_DATA

VECTORS = SHARED_DATA / "vggt_vectors"


@pytest.mark.skipif(not (VECTORS / "tiny_state_dict.safetensors").is_file(), reason="VGGT test vectors not found")
def test_survey_with_vggt_backend(tmp_path):
    ckpt = tmp_path / "tiny.safetensors"
    shutil.copy(VECTORS / "tiny_state_dict.safetensors", ckpt)
    shutil.copy(VECTORS / "tiny_config.json", ckpt.with_suffix(".json"))
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"reconstruction:\n  backend: vggt\n  checkpoint: {ckpt}\n  device: cpu\n")
    bundle = synthesize(SynthParams(scene="field", seed=2, frames=6, width=112, height=84, path_m=12.0),
                        tmp_path / "bundle")
    out = tmp_path / "out"
    # Random weights give random geometry: the run may stop at scale grounding or later, but the
    # reconstruction stage itself must complete and be reported.
    code = main(["-q", "survey", str(bundle), "--out", str(out), "--config", str(cfg)])
    report = json.loads((out / "report.json").read_text())
    assert report["reconstruction"]["backend"] == "vggt"
    assert report["reconstruction"]["total_frames"] == 6
    assert "reconstruct" in report["timings_s"]
    idx, T = read_poses_csv(out / "poses_unscaled.csv")
    assert len(idx) == report["reconstruction"]["registered_frames"]
    R = T[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
    if code != 0:
        assert report["error"]["stage"] != "reconstruct"


def test_vggt_without_checkpoint_is_a_clear_error(tmp_path):
    bundle = synthesize(SynthParams(scene="field", seed=2, frames=4, width=64, height=48), tmp_path / "bundle")
    code = main(["-q", "survey", str(bundle), "--out", str(tmp_path / "out"), "--backend", "vggt"])
    assert code == 11  # ConfigError: no checkpoint configured, never a download
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["error"]["stage"] == "reconstruct" and "checkpoint" in report["error"]["message"]
