"""``dropzone evaluate``: every DESIGN.md key present, trajectory values right, null not NaN."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from motion_synth import make_flight, random_sim, reconstruction_from

from mission.cli import main
from perception import evaluate as ev
from perception.atomic import write_json
from perception.errors import InputError
from perception.groundtruth import write_poses_csv
from perception.trajectory_metrics import align_sim3, ate_metric_m, ate_sim3_m, path_length_m, rpe
from perception.types import SimilarityTransform

DESIGN = Path(__file__).resolve().parents[1].parent / "shared" / "DESIGN.md"


def _design_keys() -> list[str]:
    text = DESIGN.read_text()
    para = text.split("`dropzone evaluate OUT --truth SURVEY/groundtruth --json FILE`", 1)[1]
    block = para.split("never omitted:", 1)[1].split("`.", 1)[0]
    return [k.strip() for k in block.replace("`", "").replace("\n", " ").split(",") if k.strip()]


def _write_case(tmp_path: Path, *, rel_scale_error: float = 0.02, unscaled: bool = False, observable: bool = True):
    flight = make_flight("lawnmower", seed=2, n_frames=40)
    gt = flight.T_wc_true
    truth = tmp_path / "survey" / "groundtruth"
    write_poses_csv(truth / "poses.csv", np.arange(40), gt)
    rng = np.random.default_rng(0)
    noisy = gt.copy()
    noisy[:, :3, 3] += rng.normal(0, 0.05, (40, 3))
    sim = random_sim(2)
    recon = reconstruction_from(noisy, sim).T_wc  # noisy = sim(recon) exactly
    s_est = sim.s * (1 + rel_scale_error)
    metric = SimilarityTransform(s=s_est, R=sim.R, t=sim.t).apply_poses(recon)
    out = tmp_path / "out"
    keep = np.r_[0:10, 12:40]  # two frames unregistered; GT also has a frame the run never saw
    write_poses_csv(out / "poses.csv", keep, metric[keep])
    if unscaled:
        write_poses_csv(out / "poses_unscaled.csv", keep, recon[keep])
    write_json(out / "report.json", {"scale": {"s": s_est, "observable": observable}})
    return out, truth, gt[keep], metric[keep], recon[keep], s_est


def test_metric_keys_match_design():
    if not DESIGN.is_file():
        pytest.skip("shared/DESIGN.md not found")
    assert list(ev.METRIC_KEYS) == _design_keys()


@pytest.mark.parametrize("unscaled", [False, True])
def test_trajectory_values(tmp_path, unscaled):
    out, truth, G, E, U, s_est = _write_case(tmp_path, rel_scale_error=0.02, unscaled=unscaled)
    m = ev.evaluate(out, truth)
    assert list(m) == list(ev.METRIC_KEYS)
    assert m["ate_sim3_m"] == pytest.approx(ate_sim3_m(E, G), rel=1e-9)
    assert m["ate_metric_m"] == pytest.approx(ate_metric_m(E, G), rel=1e-9)
    r = rpe(E, G, 1)
    assert m["rpe_trans_m"] == pytest.approx(r.trans_m.rmse, rel=1e-9)
    assert m["rpe_rot_deg"] == pytest.approx(r.rot_deg.rmse, rel=1e-9)
    assert m["path_length_m"] == pytest.approx(path_length_m(G), rel=1e-9)
    assert m["scale_error"] == pytest.approx(abs(s_est / align_sim3(U, G).s - 1), abs=1e-6)
    assert m["scale_error"] == pytest.approx(0.02, abs=0.005)  # the scale error we injected
    assert m["ate_metric_m"] > m["ate_sim3_m"]
    others = [k for k in ev.METRIC_KEYS if k not in ev.trajectory_metrics(np.arange(3), G[:3], np.arange(3), G[:3])]
    assert others and all(m[k] is None for k in others)


def test_unobservable_scale_leaves_metric_keys_null(tmp_path):
    out, truth, *_ = _write_case(tmp_path, observable=False)
    m = ev.evaluate(out, truth)
    assert m["scale_error"] is None and m["ate_metric_m"] is None
    assert m["ate_sim3_m"] is not None and m["path_length_m"] is not None


def test_missing_poses_give_nulls_and_missing_folders_raise(tmp_path):
    out, truth, *_ = _write_case(tmp_path)
    (out / "poses.csv").unlink()
    m = ev.evaluate(out, truth)
    assert list(m) == list(ev.METRIC_KEYS) and all(v is None for v in m.values())
    with pytest.raises(InputError, match="output folder not found"):
        ev.evaluate(tmp_path / "nope", truth)
    with pytest.raises(InputError, match="ground-truth folder not found"):
        ev.evaluate(out, tmp_path / "nope")


def test_groups_are_pluggable_and_checked(tmp_path):
    out, truth, *_ = _write_case(tmp_path)
    groups = {**ev.METRIC_GROUPS, "depth": lambda inp: {"depth_absrel": np.float32(0.125), "depth_delta1": float("nan")},
              "zones": lambda inp: {"zone_safe": np.bool_(True), "zone_reachable": False}}
    m = ev.evaluate(out, truth, groups)
    assert m["depth_absrel"] == 0.125 and type(m["depth_absrel"]) is float
    assert m["depth_delta1"] is None  # NaN never leaves evaluate
    assert m["zone_safe"] is True and m["zone_reachable"] is False
    assert m["ate_sim3_m"] is not None
    with pytest.raises(ValueError, match="unknown key 'bogus'"):
        ev.evaluate(out, truth, {"bad": lambda inp: {"bogus": 1.0}})


def test_cli_prints_table_and_writes_json_atomically(tmp_path, capsys):
    out, truth, *_ = _write_case(tmp_path)
    dest = tmp_path / "metrics" / "eval.json"
    assert main(["evaluate", str(out), "--truth", str(truth), "--json", str(dest)]) == 0
    text = dest.read_text()
    assert "NaN" not in text and "Infinity" not in text
    data = json.loads(text)
    assert list(data) == list(ev.METRIC_KEYS)
    assert data["miou"] is None and re.search(r'"miou": null', text)
    assert data["ate_sim3_m"] == pytest.approx(ev.evaluate(out, truth)["ate_sim3_m"])
    printed = capsys.readouterr().out
    assert re.search(r"^ate_sim3_m\s+\d", printed, re.M) and re.search(r"^miou\s+n/a$", printed, re.M)
    assert not list(dest.parent.glob(".*.tmp*"))


def test_cli_missing_truth_is_an_input_error(tmp_path, capsys):
    out, *_ = _write_case(tmp_path)
    assert main(["evaluate", str(out), "--truth", str(tmp_path / "missing")]) == 10
    assert "InputError" in capsys.readouterr().err


def _write_truth_scene(tmp_path: Path, entrance) -> tuple[Path, Path]:
    """A run with a detected target and a selected zone over a flat, all-traversable truth grid."""
    from perception.groundtruth import TerrainTruth, write_terrain

    out, truth, *_ = _write_case(tmp_path)
    shape = (40, 40)
    write_terrain(truth / "terrain.npz", TerrainTruth(
        x0=-10.0, y0=-10.0, res=0.5, height=np.zeros(shape), class_id=np.ones(shape, np.uint8),
        traversable=np.ones(shape, bool), extra={}))
    write_json(truth / "scene.json", {"entrance": entrance, "seed": 3, "unknown_key": {"x": 1}})
    report = json.loads((out / "report.json").read_text())
    report.update(targets=[{"class": 10, "instance": 1, "xyz": [1.0, 2.0, 0.0], "confidence": 0.9,
                            "method": "segmentation"}],
                  zones=[{"rank": 0, "xyz": [4.0, 6.0, 0.0], "ugv_path_xy": [[4.0, 6.0], [1.0, 2.0]]}],
                  selected_zone=0)
    write_json(out / "report.json", report)
    return out, truth


@pytest.mark.parametrize("form", ["object", "list"])
def test_entrance_both_forms(tmp_path, form, capsys):
    from mission.evaluation import evaluate_all

    xyz = [1.0, 2.0, 3.0]
    out, truth = _write_truth_scene(tmp_path, {"xyz": xyz, "kind": "culvert"} if form == "object" else xyz)
    m = evaluate_all(out, truth)
    assert m["entrance_error_m"] == pytest.approx(3.0)  # target (1, 2, 0) vs truth (1, 2, 3)
    assert m["zone_entrance_dist_m"] == pytest.approx(5.0)  # zone (4, 6) vs entrance (1, 2)
    assert m["zone_safe"] is True and m["zone_reachable"] is True
    assert main(["evaluate", str(out), "--truth", str(truth), "--json", str(tmp_path / "e.json")]) == 0
    assert json.loads((tmp_path / "e.json").read_text())["entrance_error_m"] == pytest.approx(3.0)


@pytest.mark.parametrize("entrance", [None, "culvert", [1.0, 2.0], {"kind": "vent"}, {"xyz": [1, "a", 3]}])
def test_partly_usable_truth_never_crashes(tmp_path, entrance):
    """A missing or malformed entrance leaves only the entrance metric null; zones and trajectory still report."""
    from mission.evaluation import evaluate_all

    out, truth = _write_truth_scene(tmp_path, entrance)
    if entrance is None:
        write_json(truth / "scene.json", {"seed": 3})
    (truth / "labels").mkdir()  # a labels folder without the frames' images
    np.savez(out / "segmentation.npz", frame_indices=np.arange(3), class_maps=np.zeros((3, 4, 4), np.uint8),
             instance_maps=np.zeros((3, 4, 4), np.int32), keyframes=np.arange(2), n_frames=np.int64(3))
    m = evaluate_all(out, truth)
    assert list(m) == list(ev.METRIC_KEYS)
    assert m["entrance_error_m"] is None and m["miou"] is None
    assert m["keyframe_ratio"] == pytest.approx(2 / 3)
    assert m["zone_safe"] is True and m["ate_sim3_m"] is not None
    # the zone's distance falls back to the report's target when the truth names no usable entrance
    assert m["zone_entrance_dist_m"] == pytest.approx(5.0)


def test_unreadable_truth_file_nulls_its_group_only(tmp_path):
    from mission.evaluation import evaluate_all

    out, truth = _write_truth_scene(tmp_path, [1.0, 2.0, 3.0])
    (truth / "terrain.npz").write_bytes(b"not an npz")
    m = evaluate_all(out, truth)
    assert m["zone_safe"] is None and m["trav_geo_auc"] is None
    assert m["entrance_error_m"] == pytest.approx(3.0) and m["ate_sim3_m"] is not None
