"""Training samples whose height cues come from a survey's own reconstruction (``train-terrain --surveys``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mission.pipeline import run_survey
from mission.sim.synth.generate import SynthParams, synthesize
from perception.errors import InputError
from perception.segmentation.descriptors import N_COLOUR_FEATURES
from perception.segmentation.terrain_classifier import PatchSpec
from perception.segmentation.training import bundle_samples

ROUGH = N_COLOUR_FEATURES + 6  # mean local z roughness of a region
COVER = -1  # share of a region with depth


@pytest.fixture(scope="module")
def surveyed(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("surveyed")
    bundle = synthesize(SynthParams(scene="culvert", seed=1, frames=8, width=320, height=240, altitude=20.0),
                        root / "b")
    run_survey(bundle, root / "out", stop_after="scale")
    return bundle, root / "out"


def test_survey_cues_are_the_reconstructions_not_the_truths(surveyed) -> None:
    bundle, out = surveyed
    d = np.load(out / "depth.npz")
    assert d["K"].shape == (len(d["frame_indices"]), 3, 3)  # the survey keeps the depth's intrinsics
    truth = bundle_samples([bundle], frame_step=1, patches=PatchSpec(1, 8))
    recon = bundle_samples([], frame_step=1, patches=PatchSpec(1, 8), surveys=[out])
    again = bundle_samples([], frame_step=1, patches=PatchSpec(1, 8), surveys=[out])
    assert np.array_equal(recon.feats, again.feats) and np.array_equal(recon.labels, again.labels)
    assert np.mean(recon.feats[:, COVER] > 0) > 0.9
    # the plane sweep's height noise: rougher than the true surface, as a survey sees it
    assert np.median(recon.feats[:, ROUGH]) > 1.3 * np.median(truth.feats[:, ROUGH])
    both = bundle_samples([bundle], frame_step=1, patches=PatchSpec(1, 8), surveys=[out])
    assert len(both.labels) == len(truth.labels) + len(recon.labels)


def test_a_frame_the_survey_did_not_register_gets_no_cues(surveyed, tmp_path) -> None:
    _, out = surveyed
    part = tmp_path / "part"
    part.mkdir()
    for name in ("report.json", "poses.csv"):
        (part / name).write_bytes((out / name).read_bytes())
    d = dict(np.load(out / "depth.npz"))
    keep = d["frame_indices"] == d["frame_indices"][3]
    np.savez(part / "depth.npz", **{k: v[keep] for k, v in d.items()})
    s = bundle_samples([], frame_step=1, patches=PatchSpec(1, 8), surveys=[part])
    assert 0.0 < np.mean(s.feats[:, COVER] > 0) < 0.3  # one frame of eight


def test_a_folder_that_is_no_survey_output_is_refused(tmp_path) -> None:
    with pytest.raises(InputError, match="not a survey output"):
        bundle_samples([], surveys=[tmp_path])
