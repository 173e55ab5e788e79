"""Training-time depth noise (perception/segmentation/depth_noise.py): deterministic under a seed,
the asked noise and hole share, and the height cues of flat ground it makes look reconstructed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mission.sim.synth.generate import SynthParams, synthesize
from perception.errors import InputError
from perception.segmentation.depth_noise import DepthNoise, perturb_depth
from perception.segmentation.descriptors import N_COLOUR_FEATURES
from perception.segmentation.height_cues import height_cues
from perception.segmentation.terrain_classifier import PatchSpec
from perception.segmentation.training import bundle_samples

H, W, F, ALT = 240, 320, 280.0, 30.0


def _flat() -> np.ndarray:
    return np.full((H, W), ALT, np.float32)


def _only_pixel_noise(rel: float) -> DepthNoise:
    return DepthNoise(blur_px=(0.0, 0.0), pixel_rel=(rel, rel), outlier_share=(0.0, 0.0), smooth_rel=(0.0, 0.0),
                      hole_share=(0.0, 0.0))


def test_same_seed_same_depth_other_seed_other_depth() -> None:
    d = _flat()
    d[100:140, 100:180] = ALT - 3.0  # a box
    a = perturb_depth(d, np.random.default_rng(7))
    b = perturb_depth(d, np.random.default_rng(7))
    c = perturb_depth(d, np.random.default_rng(8))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.dtype == np.float32 and a.shape == d.shape
    assert np.array_equal(d, _flat() - 3.0 * (d < ALT))  # the input is not modified


@pytest.mark.parametrize("rel", [0.002, 0.004])
def test_pixel_noise_has_the_asked_std_and_correlation(rel: float) -> None:
    out = perturb_depth(_flat(), np.random.default_rng(1), _only_pixel_noise(rel))
    r = out - ALT
    assert np.std(r) == pytest.approx(rel * ALT, rel=0.05)
    assert abs(np.mean(r)) < 0.05 * rel * ALT
    lag1 = np.corrcoef(r[:, :-1].ravel(), r[:, 1:].ravel())[0, 1]
    lag8 = np.corrcoef(r[:, :-8].ravel(), r[:, 8:].ravel())[0, 1]
    assert 0.7 < lag1 < 0.95 and abs(lag8) < 0.1  # correlated over ~1.4 px, as the reconstruction


def test_noise_scales_with_depth_and_holes_take_the_asked_share() -> None:
    n = DepthNoise(hole_share=(0.1, 0.1))
    low = perturb_depth(_flat() / 2, np.random.default_rng(3), n)
    high = perturb_depth(_flat(), np.random.default_rng(3), n)
    assert np.mean(low == 0) == pytest.approx(0.1, abs=0.005)
    assert np.mean(high == 0) == pytest.approx(0.1, abs=0.005)
    assert np.std(high[high > 0]) == pytest.approx(2 * np.std(low[low > 0]), rel=0.1)
    border = np.zeros((H, W), bool)
    border[:10], border[-10:], border[:, :10], border[:, -10:] = True, True, True, True
    assert np.mean(high[border] == 0) > 3 * np.mean(high[~border] == 0)  # holes gather at the border


def test_flat_ground_reads_like_a_reconstruction() -> None:
    K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[2, 3] = ALT
    clean = height_cues(_flat(), K, T, (H, W))
    noisy = height_cues(perturb_depth(_flat(), np.random.default_rng(5)), K, T, (H, W))
    assert np.median(clean.above) < 0.01 and np.median(clean.rough) < 0.01
    # measured on reconstructed flat grass at 16-28 m: above 0.13-0.16 m, rough 0.03-0.08 m
    assert 0.04 < np.median(noisy.above[noisy.valid]) < 0.3
    assert 0.01 < np.median(noisy.rough[noisy.valid]) < 0.15
    assert 0.03 < 1 - noisy.valid.mean() < 0.17


def test_bad_ranges_are_refused() -> None:
    with pytest.raises(InputError):
        DepthNoise(pixel_rel=(0.004, 0.002))
    with pytest.raises(InputError):
        DepthNoise(hole_share=(0.5, 0.95))
    with pytest.raises(InputError):
        perturb_depth(np.zeros((2, 3, 4), np.float32), np.random.default_rng(0))


def test_training_samples_get_noisy_cues_deterministically(tmp_path: Path) -> None:
    bundle = synthesize(SynthParams(scene="culvert", seed=1, frames=2, width=160, height=120, altitude=20.0),
                        tmp_path / "b")
    every = DepthNoise(clean_share=0.0)
    clean = bundle_samples([bundle], frame_step=1, patches=PatchSpec(1, 8))
    a = bundle_samples([bundle], frame_step=1, patches=PatchSpec(1, 8), depth_noise=every)
    b = bundle_samples([bundle], frame_step=1, patches=PatchSpec(1, 8), depth_noise=every)
    assert np.array_equal(a.feats, b.feats) and np.array_equal(a.labels, b.labels)
    rough = N_COLOUR_FEATURES + 6  # mean local z roughness of the region
    assert np.median(a.feats[:, rough]) > 2 * np.median(clean.feats[:, rough])
    assert np.mean(a.feats[:, -1] > 0) > 0.9 and np.median(a.feats[:, -1]) < 1.0  # cues with holes
    assert np.median(clean.feats[:, -1]) == 1.0
