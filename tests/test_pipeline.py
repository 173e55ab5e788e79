"""The offline pipeline on small synthetic bundles, perception replaced by ground truth."""

import json

import numpy as np
import pytest

from mission.pipeline import run_survey
from mission.sim.synth.generate import SynthParams, synthesize
from perception.errors import InputError, NoSafeZone


@pytest.fixture(scope="module")
def culvert(tmp_path_factory):
    root = tmp_path_factory.mktemp("culvert")
    return synthesize(SynthParams(scene="culvert", seed=3, frames=12, width=200, height=150), root / "bundle")


def test_oracle_run_selects_a_zone_and_plans(culvert, tmp_path):
    stages = []
    result = run_survey(culvert, tmp_path / "out", oracle="all", progress=lambda s, f: stages.append((s, f)))
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert result.stopped_after == "trajectory" and rep["stopped_after"] == "trajectory"
    assert rep["selected_zone"] is not None
    selected = next(z for z in rep["zones"] if z["rank"] == rep["selected_zone"])
    assert selected["reachable"] and selected["T"] >= 0.6
    # The plan ends hovering above the selected zone.
    assert result.plan is not None and result.plan.zone.rank == rep["selected_zone"]
    end = result.plan.waypoints[-1].pos_enu_m
    np.testing.assert_allclose(end[:2], selected["xyz"][:2], atol=0.6)
    assert end[2] - selected["xyz"][2] == pytest.approx(5.0, abs=0.6)
    assert set(rep["timings_s"]) >= {"reconstruct", "segment", "traversability", "zones", "trajectory"}
    assert ("trajectory", 1.0) in stages
    for name in ("maps.npz", "poses.csv", "cloud.npz", "zones.geojson"):
        assert (tmp_path / "out" / name).is_file(), name


def test_no_safe_area_raises_and_still_writes_the_report(tmp_path):
    bundle = synthesize(SynthParams(scene="culvert", seed=1, frames=10, width=160, height=120, safe_area=False),
                        tmp_path / "bundle")
    with pytest.raises(NoSafeZone):
        run_survey(bundle, tmp_path / "out", oracle="all")
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert rep["error"]["type"] == "NoSafeZone" and rep["error"]["stage"] == "zones"
    assert rep["stopped_after"] == "traversability"
    assert all(not z["reachable"] for z in rep.get("zones", []))


def test_deferred_outputs_wait_for_the_caller_but_a_refusal_writes_them_at_once(culvert, tmp_path):
    from mission.pipeline import write_survey_outputs

    result = run_survey(culvert, tmp_path / "out", oracle="all", outputs=False)
    out = tmp_path / "out"
    assert result.plan is not None and not (out / "report.html").exists() and not (out / "mission.plan").exists()
    assert json.loads((out / "report.json").read_text())["outputs"] == {"deferred": "written after the upload"}
    rep = json.loads((out / "report.json").read_text())
    rep["latency"] = {"last_frame_to_verified_upload_s": 1.5}  # what the daemon adds after the upload
    (out / "report.json").write_text(json.dumps(rep))
    write_survey_outputs(result)
    assert (out / "report.html").is_file() and (out / "mission.plan").is_file()
    after = json.loads((out / "report.json").read_text())
    assert "deferred" not in after.get("outputs", {}) and after["latency"] == rep["latency"]
    bundle = synthesize(SynthParams(scene="culvert", seed=1, frames=10, width=160, height=120, safe_area=False),
                        tmp_path / "bundle")
    with pytest.raises(NoSafeZone):
        run_survey(bundle, tmp_path / "refused", oracle="all", outputs=False)
    assert (tmp_path / "refused" / "report.html").is_file()  # no upload follows a refusal


def test_stop_after_and_bad_oracle(culvert, tmp_path):
    r = run_survey(culvert, tmp_path / "o", oracle="all", stop_after="traversability")
    assert r.stopped_after == "traversability" and r.plan is None
    assert "zones" not in r.report
    with pytest.raises(InputError, match="oracle"):
        run_survey(culvert, tmp_path / "o2", oracle="everything")  # type: ignore[arg-type]


def test_real_cpu_backends_end_to_end(tmp_path, monkeypatch):
    """No oracle: classical reconstruction, egomotion scale and classical segmentation on a small
    bundle; the metric poses must match the truth and every stage must report.  Each frame is
    decoded by the features and by the segmentation, not again for the opening views: they reuse
    the segmentation's decode, reduced to their size."""
    import mission.pipeline as pipeline
    from mission.evaluation import evaluate_all
    from perception.bundle import SurveyBundle
    from perception.errors import DropzoneError

    bundle = synthesize(SynthParams(scene="field", seed=4, frames=12, width=320, height=240), tmp_path / "b")
    decodes: list[int] = []
    seen_by_views: list[tuple[int, ...]] = []
    load, views_from = SurveyBundle.load_frame, pipeline.views_from

    def counting_load(self, k):
        decodes.append(k)
        return load(self, k)

    def spying_views(recon, frames, *a, **kw):
        before = len(decodes)
        frames = list(frames)
        seen_by_views.extend(f.image.shape for f in frames)
        out = views_from(recon, frames, *a, **kw)
        assert len(decodes) == before, "the opening views decoded frames again"
        return out

    monkeypatch.setattr(SurveyBundle, "load_frame", counting_load)
    monkeypatch.setattr(pipeline, "views_from", spying_views)
    try:
        result = run_survey(bundle, tmp_path / "out")
        stopped = result.stopped_after
    except DropzoneError as exc:  # a later stage may refuse on so small a survey; perception must not
        stopped = json.loads((tmp_path / "out" / "report.json").read_text())["stopped_after"]
        assert stopped in ("traversability", "zones"), exc
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert rep["reconstruction"]["registered_frames"] == 12
    assert rep["scale"]["observable"] and rep["segmentation"]["instances"] > 0
    m = evaluate_all(tmp_path / "out", bundle / "groundtruth")
    assert m["ate_metric_m"] < 0.25 and m["scale_error"] < 0.02
    assert m["depth_absrel"] < 0.05 and m["depth_conf_coverage"] > 0.5
    assert m["miou"] is not None and m["trav_coverage"] > 0.5
    assert stopped in ("traversability", "zones", "trajectory")
    assert seen_by_views == [(120, 160, 3)] * 12  # every registered frame, at its depth map's size
