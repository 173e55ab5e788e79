"""Process while capturing: the live worker's cache gives the batch result, and a killed worker falls back."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mission.live import CACHE_DIRNAME, collect, live_standby, live_survey
from mission.pipeline import run_survey
from mission.worker import Worker
from perception.backends.classical.backend import ClassicalParams, frame_features, open_cache, reconstruct_classical
from perception.backends.classical.live import LiveMatcher
from perception.bundle import BundleWriter, SurveyMeta
from perception.config import Config, ReconstructionConfig
from perception.groundtruth import read_poses_csv
from tests.recon_synth import make_tiny_scene

CFG = ReconstructionConfig(working_width=320)
#: a survey "longer" than all_pairs_up_to, so every pair the batch run matches is one the live worker matches
PRM = ClassicalParams(all_pairs_up_to=4)


@pytest.fixture(scope="module")
def scene():
    return make_tiny_scene(n_frames=8)


def _same(a, b) -> None:
    for name in ("T_wc", "K", "depth", "depth_conf", "frame_indices", "registered"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_streamed_features_and_pairs_give_the_batch_reconstruction(scene, tmp_path):
    batch = reconstruct_classical(scene.frames, scene.camera, CFG, params=PRM)
    live = LiveMatcher(scene.camera, tmp_path, CFG, PRM)
    steps = [live.add(f) for f in scene.frames]
    assert [s.position for s in steps] == list(range(8))
    assert sum(s.pairs_tried for s in steps) == 4 * 8 - 10  # gaps 1..4 among 8 frames
    # registration checkpoints when the 4th and the 7th frame arrive, every frame registered
    assert [s.checkpoint_registered for s in steps] == [None, None, None, 4, None, None, 7, None]
    cache = open_cache(tmp_path, scene.camera, CFG, PRM)
    cached = reconstruct_classical(scene.frames, scene.camera, CFG, params=PRM, cache=cache)
    # checkpoints of 4 and 7 frames; the one of 7 swept frames 0-2 (4 later frames each)
    assert cache.stats.to_report() == {"feature_hits": 8, "feature_misses": 0, "pair_hits": 22, "pair_misses": 0,
                                      "checkpoint_hits": 2, "checkpoint_misses": 0, "depth_hits": 3, "depth_misses": 0}
    _same(batch, cached)


def test_a_survey_that_matches_every_pair_registers_from_scratch(scene, tmp_path):
    """8 frames <= all_pairs_up_to: every pair is matched, and registration uses them all from the
    start instead of the checkpoints (gap pairs only; starting from them lost brighton_beach's scale)."""
    prm = ClassicalParams(all_pairs_up_to=8)
    live = LiveMatcher(scene.camera, tmp_path, CFG, prm)
    for f in scene.frames:
        live.add(f)  # the live worker cannot know the survey stays this short: it makes them anyway
    cache = open_cache(tmp_path, scene.camera, CFG, prm)
    cached = reconstruct_classical(scene.frames, scene.camera, CFG, params=prm, cache=cache)
    stats = cache.stats.to_report()
    assert stats["pair_hits"] == 22 and stats["pair_misses"] == 6  # the 6 pairs beyond gap 4 only now
    assert stats["checkpoint_hits"] == stats["checkpoint_misses"] == stats["depth_hits"] == 0
    _same(reconstruct_classical(scene.frames, scene.camera, CFG, params=prm), cached)


def test_other_settings_and_damaged_entries_miss(scene, tmp_path):
    f = scene.frames[0]
    cache = open_cache(tmp_path, scene.camera, CFG, PRM)
    ref = frame_features(f, scene.camera, CFG, PRM, cache)
    other = open_cache(tmp_path, scene.camera, ReconstructionConfig(working_width=160), PRM)
    assert other.dir != cache.dir
    for entry in (cache.dir / "features").glob("*.npz"):
        entry.write_bytes(b"not an npz")
    again = frame_features(f, scene.camera, CFG, PRM, cache)
    assert cache.stats.feature_misses == 2 and cache.stats.feature_hits == 0
    np.testing.assert_array_equal(again[2].desc, ref[2].desc)
    # an edited frame (same index, other pixels) never reads the old entry
    edited = replace(f, image=np.ascontiguousarray(f.image[:, ::-1]))
    assert frame_features(edited, scene.camera, CFG, PRM, cache)[1] != ref[1]


def _write_bundle(root: Path, scene) -> Path:
    with BundleWriter(root, scene.camera, SurveyMeta(created="2026-01-01T00:00:00+00:00")) as w:
        for k in range(10 * len(scene.frames) + 1):
            t = 0.05 * k
            w.add_odometry(t, (t, 0.0, 20.0), (1.0, 0.0, 0.0, 0.0), (1.0, 0.0, 0.0))
        for i, f in enumerate(scene.frames):
            w.add_frame(f.image, 0.1 + 0.5 * i)
    return root


async def _until(condition, timeout_s: float) -> None:
    """Poll ``condition`` every 0.1 s until it holds or ``timeout_s`` passes (the assertions then say)."""
    t_end = time.monotonic() + timeout_s
    for _ in range(int(timeout_s * 10) + 1):
        if condition() or time.monotonic() > t_end:
            return
        await asyncio.sleep(0.1)


async def test_killed_live_worker_falls_back_to_batch_with_the_same_result(scene, tmp_path):
    bundle = _write_bundle(tmp_path / "survey", scene)
    cfg = Config(reconstruction=CFG)
    ref = run_survey(bundle, tmp_path / "ref", cfg, stop_after="reconstruct")
    out = tmp_path / "out"
    kwargs = {"stop_after": "reconstruct"}
    live = await Worker(live_survey, (bundle, out, cfg), kwargs, gated=True).start()
    try:
        # let it cache a frame or more, then kill it mid-capture
        await _until(lambda: any((out / CACHE_DIRNAME).glob("*/features/*.npz")), 120.0)
        os.kill(live.pid, signal.SIGKILL)
        await _until(lambda: not live.alive, 10.0)
        result, report = await collect(live, run_survey, (bundle, out, cfg), kwargs)
    finally:
        await live.close()
    assert report["mode"] == "batch" and "exited with code -9" in report["reason"]
    assert result.report["live"] == report
    assert result.report["cache"]["before"]["features"] >= 1
    for name in ("poses_unscaled.csv",):
        i_ref, T_ref = read_poses_csv(ref.out_dir / name)
        i_out, T_out = read_poses_csv(out / name)
        np.testing.assert_array_equal(i_ref, i_out)
        np.testing.assert_array_equal(T_ref, T_out)


async def test_standby_worker_given_a_survey_then_released_reports_its_work(scene, tmp_path):
    bundle = _write_bundle(tmp_path / "survey", scene)
    cfg = Config(reconstruction=CFG)
    out = tmp_path / "out"
    live = await Worker(live_standby, (), {}, gated=True, jobs=True).start()  # as the daemon keeps one ready
    live.send((bundle, out, cfg, None, {"stop_after": "reconstruct"}))
    await _until(lambda: len(list((out / CACHE_DIRNAME).glob("*/features/*.npz"))) == 8, 180.0)
    result, report = await collect(live, run_survey, (bundle, out, cfg), {"stop_after": "reconstruct"})
    assert report["mode"] == "live" and report["frames"] == 8 and report["behind"] == 0
    assert report["checkpoints"] == 2  # at 4 and 7 frames
    # the segmentation's flow from each frame to the next, made as the frames arrived
    assert report["flows"] == 7 and len(list((out / CACHE_DIRNAME / "flows").glob("*/*.npz"))) == 7
    before, after = result.report["cache"]["before"], result.report["cache"]["after"]
    # 8 frames <= all_pairs_up_to: the batch run matches all 28 pairs, the live worker had the 22 of gaps 1-4
    assert before == {"features": 8, "pairs": 22} and after == {"features": 8, "pairs": 28}
    assert result.report["reconstruction"]["registered_frames"] == 8


def test_latency_goes_into_the_summary_and_report(tmp_path):
    from mission.daemon import SurveyDaemon

    (tmp_path / "report.json").write_text('{"selected_zone": 1}')
    summary: dict = {}
    SurveyDaemon._record_latency(summary, tmp_path, last_frame_t=100.0, plan_ready=107.5, uploaded=108.25)
    expected = {"last_frame_to_verified_upload_s": 8.25, "last_frame_to_plan_s": 7.5, "upload_s": 0.75}
    assert summary["latency"] == expected
    assert json.loads((tmp_path / "report.json").read_text()) == {"selected_zone": 1, "latency": expected}
    SurveyDaemon._record_latency(summary := {}, tmp_path, None, 1.0, 2.0)  # nothing kept: nothing to record
    assert summary == {}


def test_a_damaged_checkpoint_or_depth_entry_is_recomputed_to_the_same_result(scene, tmp_path):
    live = LiveMatcher(scene.camera, tmp_path, CFG, PRM)
    for f in scene.frames:
        live.add(f)
    ref = reconstruct_classical(scene.frames, scene.camera, CFG, params=PRM, cache=tmp_path)
    entries = sorted(open_cache(tmp_path, scene.camera, CFG, PRM).dir.glob("checkpoints/*.npz"))
    assert [e.name[:6] for e in entries] == ["000004", "000007"]
    entries[0].write_bytes(b"not an npz")
    depths = sorted(open_cache(tmp_path, scene.camera, CFG, PRM).dir.glob("depth/*.npz"))
    assert len(depths) == 3  # frames 0-2, swept at the checkpoint of 7 frames
    depths[1].write_bytes(b"not an npz")
    cache = open_cache(tmp_path, scene.camera, CFG, PRM)
    again = reconstruct_classical(scene.frames, scene.camera, CFG, params=PRM, cache=cache)
    assert (cache.stats.checkpoint_misses, cache.stats.checkpoint_hits) == (1, 1)
    assert (cache.stats.depth_misses, cache.stats.depth_hits) == (1, 2)
    _same(ref, again)


def test_checkpoints_sweep_every_frame_once_with_later_neighbours():
    from perception.backends.classical.checkpoints import LOOKAHEAD, checkpoint_sizes, depth_due

    assert checkpoint_sizes(40) == [4, 7, 12, 21, 36] and checkpoint_sizes(4) == [] and checkpoint_sizes(5) == [4]
    swept = [r for m in checkpoint_sizes(40) for r in depth_due(m)]
    assert swept == list(range(36 - LOOKAHEAD))  # each once, in order; the rest after the last frame
    assert all(r + LOOKAHEAD < m for m in checkpoint_sizes(40) for r in depth_due(m))
