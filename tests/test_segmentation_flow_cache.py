"""Segmentation flow maps computed as frames arrive (the live worker) are the survey's, bit for bit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from perception.config import SegmentationConfig
from perception.segmentation.classical import ClassicalBackend, ClassicalParams
from perception.segmentation.flow import FlowPropagator
from perception.segmentation.flow_cache import LiveFlow
from perception.segmentation.proposals import RegionProposer
from perception.segmentation.result import SegmentationResult
from tests.test_segmentation_classical import _canvas, _frames, tiny_classifier  # noqa: F401 - a fixture


def _backend(clf) -> ClassicalBackend:  # noqa: ANN001
    # default working scale and flow settings: those the live worker uses
    return ClassicalBackend(SegmentationConfig(), ClassicalParams(proposer=RegionProposer(scale=200, min_size=10)),
                            classifier=clf)


def _same(a: SegmentationResult, b: SegmentationResult) -> None:
    np.testing.assert_array_equal(a.instance_maps, b.instance_maps)
    np.testing.assert_array_equal(a.overlap_maps, b.overlap_maps)
    np.testing.assert_array_equal(a.instance_class_prob, b.instance_class_prob)
    np.testing.assert_array_equal(a.keyframes, b.keyframes)


def _no_dis(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Count DIS computations (each call of ``flows`` is one pair)."""
    calls: list[int] = []
    real = FlowPropagator.flows

    def counted(self, prev, cur):  # type: ignore[no-untyped-def]
        calls.append(1)
        return real(self, prev, cur)

    monkeypatch.setattr(FlowPropagator, "flows", counted)
    return calls


def test_live_flow_maps_are_read_back_and_give_the_same_segmentation(tiny_classifier, tmp_path: Path,  # noqa: F811
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    frames = _frames(_canvas(), 6, 3)
    ref = _backend(tiny_classifier).segment(frames)
    live = LiveFlow(tmp_path / "flows", SegmentationConfig())
    assert [live.add(f) for f in frames] == [False] + [True] * 5  # the first frame has none before it
    assert len(list((tmp_path / "flows").glob("*/*.npz"))) == 5
    calls = _no_dis(monkeypatch)
    got = _backend(tiny_classifier).segment(frames, cache_dir=tmp_path / "flows")
    assert calls == []  # every map came from the live worker's cache
    _same(ref, got)


def test_missing_or_damaged_maps_are_computed_to_the_same_result(tiny_classifier, tmp_path: Path,  # noqa: F811
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    frames = _frames(_canvas(seed=1), 6, 3)
    live = LiveFlow(tmp_path / "flows", SegmentationConfig())
    for f in frames:
        live.add(f)
    entries = sorted((tmp_path / "flows").glob("*/*.npz"))
    entries[0].write_bytes(b"not an npz")  # a torn or foreign file
    kept = [frames[0], frames[1], frames[3], frames[4], frames[5]]  # frame 2 not registered: pair (1, 3) is new
    ref = _backend(tiny_classifier).segment(kept)
    calls = _no_dis(monkeypatch)
    got = _backend(tiny_classifier).segment(kept, cache_dir=tmp_path / "flows")
    assert len(calls) == 2  # the damaged (0, 1) and the new (1, 3); (3, 4) and (4, 5) were read
    _same(ref, got)
    # the survey stored what it computed: a re-run reads every map
    calls.clear()
    _same(ref, _backend(tiny_classifier).segment(kept, cache_dir=tmp_path / "flows"))
    assert calls == []


def test_other_flow_settings_do_not_read_these_maps(tiny_classifier, tmp_path: Path,  # noqa: F811
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    frames = _frames(_canvas(seed=2), 4, 3)
    live = LiveFlow(tmp_path / "flows", SegmentationConfig())
    for f in frames:
        live.add(f)
    calls = _no_dis(monkeypatch)
    be = ClassicalBackend(SegmentationConfig(), ClassicalParams(proposer=RegionProposer(scale=200, min_size=10),
                                                                fb_max_err_px=2.0), classifier=tiny_classifier)
    be.segment(frames, cache_dir=tmp_path / "flows")
    assert len(calls) == 3
