"""Openings with the frames' vote: dark or barred blobs sized by the ground sample distance, seen
from several frames; one frame is weak evidence; real photos with real relief give none."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from perception.segmentation.opening_views import ViewParams, probe, view_blobs, views_from
from perception.segmentation.openings import best_opening, evidence_report
from perception.segmentation.targets import representative_point
from perception.types import Frame, Reconstruction, SemanticCloud

GRASS, OPENING = 3, 10
F_PX, W, H = 200.0, 160, 120


def _height(x: np.ndarray, y: np.ndarray, shaft: tuple[float, float, float] | None) -> np.ndarray:
    z = np.zeros_like(x)
    if shaft is not None:
        cx, cy, half = shaft
        z[(np.abs(x - cx) <= half) & (np.abs(y - cy) <= half)] = -0.8
    return z


def _views(centres: list[tuple[float, float]], shaft: tuple[float, float, float] | None,
           dark: tuple[float, float, float] | list[tuple[float, float, float]] | None, alt: float = 30.0,
           bars: bool = False,
           height=None, dark_grey: float = 25.0):  # type: ignore[no-untyped-def]
    """Nadir frames over textured grass at ``alt`` m (GSD alt / 200 m), flat or of ``height(x, y)``:
    ``shaft`` (x, y, half) is 0.8 m deep; ``dark`` (x, y, half), or a list of them, is painted
    ``dark_grey`` (or with bright bars when ``bars``)."""
    rng = np.random.default_rng(5)
    K = np.array([[F_PX, 0, (W - 1) / 2], [0, F_PX, (H - 1) / 2], [0, 0, 1]])
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    Ts, depths, frames = [], [], []
    for i, (cx, cy) in enumerate(centres):
        T = np.eye(4)
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # camera x east, y south, z down
        T[:3, 3] = (cx, cy, alt)
        x = cx + (u - K[0, 2]) / F_PX * alt
        y = cy - (v - K[1, 2]) / F_PX * alt
        depths.append((alt - (_height(x, y, shaft) if height is None else height(x, y))).astype(np.float32))
        img = np.clip(rng.normal(120, 12, (H, W, 3)), 0, 255)
        for d in ([] if dark is None else dark if isinstance(dark, list) else [dark]):
            m = (np.abs(x - d[0]) <= d[2]) & (np.abs(y - d[1]) <= d[2])
            if bars:
                img[m] = np.where((np.floor((x[m] - d[0]) / 0.3) % 2 == 0)[:, None], 230.0, 60.0)
            else:
                img[m] = dark_grey
        frames.append(Frame(i, 0.5 * i, img.astype(np.uint8)))
        Ts.append(T)
    n = len(centres)
    recon = Reconstruction(np.stack(Ts), np.repeat(K[None], n, 0), np.stack(depths), np.ones((n, H, W), np.float32),
                           np.arange(n), np.ones(n, bool), "test", metric=True)
    return views_from(recon, frames)


def _cloud(shaft: tuple[float, float, float] | None, labelled: bool, height=None) -> SemanticCloud:  # type: ignore[no-untyped-def]
    g = np.arange(-12.0, 12.0, 0.1)
    x, y = (a.ravel() for a in np.meshgrid(g, g))
    z = _height(x, y, shaft) if height is None else height(x, y)
    cls = np.full(len(z), GRASS)
    if labelled and shaft is not None:
        cls[z < -0.5] = OPENING
    prob = np.zeros((len(z), 11), np.float32)
    prob[np.arange(len(z)), cls] = 1.0
    prob[cls == OPENING, OPENING] = 0.8
    return SemanticCloud(np.column_stack([x, y, z]), cls.astype(np.uint8), np.zeros(len(z), np.int32),
                         np.ones(len(z), np.float32), prob)


SHAFT = (1.0, -1.0, 0.6)


def test_a_dark_shaft_the_classifier_missed_is_found_from_two_frames() -> None:
    views = _views([(0.0, 0.0), (3.0, 0.0)], SHAFT, SHAFT)
    found, judged = best_opening(_cloud(SHAFT, labelled=False), 5000, views=views)
    assert found is not None, [e.verdict for e in judged]
    assert found.target.method == "views" and found.frames_dark == 2
    assert np.hypot(*(found.target.xyz[:2] - SHAFT[:2])) < 0.3
    rep = evidence_report(found)
    assert rep["frames_dark"] == 2 and 0 < rep["confidence"] <= 1 and rep["verdict"] == "credible"


def test_a_void_judged_on_the_stereos_holes_is_refused() -> None:
    """The same dark shaft with half of its cells missing from the cloud (at a survey's edge, where
    2-3 frames see the ground, the stereo leaves holes): refused; a coarser cloud (0.2 m voxels, as
    a large survey's) with every cell kept is found when judged on its own voxel edge."""
    views = _views([(0.0, 0.0), (3.0, 0.0)], SHAFT, SHAFT)
    full = _cloud(SHAFT, labelled=False)
    x, y = full.xyz[:, 0], full.xyz[:, 1]
    disk = np.hypot(x - SHAFT[0], y - SHAFT[1]) <= 0.9
    holes = disk & ((np.round(x / 0.1).astype(int) + np.round(y / 0.1).astype(int)) % 2 == 0)
    keep = ~holes
    holed = SemanticCloud(full.xyz[keep], full.class_id[keep], full.instance_id[keep], full.confidence[keep],
                          full.class_prob[keep])
    found, judged = best_opening(holed, 5000, views=views)
    assert found is None
    near = [e for e in judged if np.hypot(*(e.target.xyz[:2] - SHAFT[:2])) < 0.5]
    assert near and "the cloud covers only" in near[0].verdict, [e.verdict for e in judged]
    lenient, _ = best_opening(holed, 5000, views=views, params=_params(min_cover=0.3))
    assert lenient is not None and lenient.target.method == "views"
    coarse = np.isclose(np.round(x / 0.1) % 2, 0) & np.isclose(np.round(y / 0.1) % 2, 0)
    cloud = SemanticCloud(full.xyz[coarse], full.class_id[coarse], full.instance_id[coarse],
                          full.confidence[coarse], full.class_prob[coarse])
    found, judged = best_opening(cloud, 5000, views=views, params=_params(cover_cell_m=0.2))
    assert found is not None and found.target.method == "views", [e.verdict for e in judged]
    fine, _ = best_opening(cloud, 5000, views=views)  # judged on 0.1 m cells, a 0.2 m lattice covers 1/4
    assert fine is None


def test_one_frame_is_weak_evidence_half_the_confidence_of_two() -> None:
    """Halved, one dark frame's confidence falls below the default floor: refused, two are credible."""
    cloud = _cloud(SHAFT, labelled=True)
    two, _ = best_opening(cloud, 5000, views=_views([(0.0, 0.0), (3.0, 0.0)], SHAFT, SHAFT))
    alone, judged = best_opening(cloud, 5000, views=_views([(0.0, 0.0)], SHAFT, SHAFT))
    assert two is not None and two.frames_dark == 2 and two.confidence >= 0.9
    assert alone is None and "confidence" in judged[0].verdict and judged[0].frames_dark == 1
    one, _ = best_opening(cloud, 5000, views=_views([(0.0, 0.0)], SHAFT, SHAFT), params=_params(min_confidence=0.3))
    assert one is not None and one.confidence == pytest.approx(0.5 * two.confidence, rel=1e-6)


def _params(**kw: float):
    from perception.segmentation.openings import OpeningParams

    return OpeningParams(**kw)  # type: ignore[arg-type]


def test_frames_that_find_the_classifier_opening_bright_and_flat_veto_it() -> None:
    cloud = _cloud(SHAFT, labelled=True)  # the cloud's shaft, but the frames see flat bright grass there
    found, judged = best_opening(cloud, 5000, views=_views([(0.0, 0.0), (3.0, 0.0)], None, None))
    assert found is None and "dark or barred in only 0 of the 2 frames" in judged[0].verdict


def test_a_dark_patch_on_flat_ground_seen_by_every_frame_is_no_opening() -> None:
    patch = (-2.0, 1.0, 0.6)
    found, judged = best_opening(_cloud(None, labelled=False), 5000,
                                 views=_views([(0.0, 0.0), (2.0, 0.0), (4.0, 0.0)], None, patch))
    assert found is None
    near = [e for e in judged if np.hypot(*(e.target.xyz[:2] - patch[:2])) < 0.5]
    assert near and "not a void" in near[0].verdict and near[0].frames_dark == 3


def _embankment(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """An embankment rising 1:1 north of y = 0 with a culvert mouth (1.6 m wide) cut 2.8 m into it."""
    z = np.clip(y, 0.0, 3.0)
    z[(np.abs(x) <= 0.8) & (y > -0.3) & (y < 2.8)] = -0.1
    return z


MOUTH = (0.0, 1.3, 0.8)


def test_a_dark_mouth_in_an_embankment_the_classifier_missed_is_found_from_the_frames() -> None:
    """Open on its downhill side, a culvert mouth is no shaft; recessed an entrance's height into
    the slope and clearly dark in every frame, it is an entrance; painted barely dark, it is not."""
    cloud = _cloud(None, labelled=False, height=_embankment)
    centres = [(0.0, -1.0), (2.0, -1.0), (4.0, -1.0)]
    found, judged = best_opening(cloud, 5000, views=_views(centres, None, MOUTH, height=_embankment))
    assert found is not None, [e.verdict for e in judged]
    assert found.target.method == "views" and 0.6 <= found.enclosure < 0.85 and found.recess_m >= 1.0
    # the entrance is the face, not the dark inside seen behind it: the blob's rim on its open (south) side
    rim = np.array([MOUTH[0], MOUTH[1] - MOUTH[2]])
    assert np.hypot(*(found.target.xyz[:2] - rim)) < 0.2 and found.target.xyz[2] < 0.0
    shaft_only, judged = best_opening(cloud, 5000, views=_views(centres, None, MOUTH, height=_embankment),
                                      params=_params(min_recess_mouth_m=5.0))
    assert shaft_only is None and any("no shaft" in e.verdict for e in judged)
    faint, judged = best_opening(cloud, 5000, views=_views(centres, None, MOUTH, height=_embankment, dark_grey=70.0))
    assert faint is None and any("clearly dark" in e.verdict for e in judged), [e.verdict for e in judged]


def test_blob_sizes_scale_with_the_ground_sample_distance() -> None:
    """A 1.2 m dark square is an entrance-sized blob at 20 m and at 60 m (6 cm and 30 cm per pixel);
    a 0.2 m one is too small at both."""
    for alt in (20.0, 60.0):
        big = view_blobs(_views([(0.0, 0.0)], None, (1.0, 1.0, 0.6), alt=alt)[0])
        assert len(big) == 1 and big[0].radius_m == pytest.approx(0.6, rel=0.35), alt
        assert view_blobs(_views([(0.0, 0.0)], None, (1.0, 1.0, 0.1), alt=alt)[0]) == []


def test_a_grate_scores_as_barred_and_plain_grass_does_not() -> None:
    grate = (0.5, 0.5, 0.9)
    barred = probe(_views([(0.0, 0.0)], None, grate, alt=10.0, bars=True)[0], np.array([0.5, 0.5, 0.0]), 0.9,
                   ViewParams(core_m=0.9))
    plain = probe(_views([(0.0, 0.0)], None, None, alt=10.0)[0], np.array([0.5, 0.5, 0.0]), 0.9,
                  ViewParams(core_m=0.9))
    assert barred is not None and plain is not None
    assert barred[1] > 0.35 > plain[1]


# --------------------------------------------------------------- a real-photo negative


def _dsm_depth(T_wc: np.ndarray, K: np.ndarray, hw: tuple[int, int], dsm: dict) -> np.ndarray:
    """Depth (h, w) of the photogrammetric DSM seen from ``T_wc`` (ray marching, 0.25 m steps; 0
    where a ray meets no DSM cell)."""
    h, w = hw
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1) @ T_wc[:3, :3].T
    c = T_wc[:3, 3]
    height, x0, y0, res = dsm["height"], float(dsm["x0"]), float(dsm["y0"]), float(dsm["res"])
    depth = np.zeros((h, w), np.float32)
    hit = np.zeros((h, w), bool)
    for t in np.arange((c[2] - 11.0) / -rays[..., 2].mean(), (c[2] + 3.0) / -rays[..., 2].mean(), 0.25):
        p = c + t * rays
        j, i = np.floor((p[..., 0] - x0) / res).astype(int), np.floor((p[..., 1] - y0) / res).astype(int)
        ok = (i >= 0) & (i < height.shape[0]) & (j >= 0) & (j < height.shape[1]) & ~hit
        hz = np.full((h, w), np.nan)
        hz[ok] = height[i[ok], j[ok]]
        now = ok & np.isfinite(hz) & (p[..., 2] <= hz)
        depth[now], hit = t, hit | now
    return depth


def test_brighton_beach_photos_with_their_real_relief_give_no_opening(shared_data: Path) -> None:
    """Four real photos (no opening in them) at 320 x 180 with depth from the survey's DSM, through
    the classical segmentation, lifting and both evidence sources: candidates, none credible.
    (The detector at 8c36a0a, without the frames' vote, finds one here at (85.6, -12.9).)"""
    import cv2

    from perception.bundle import read_bundle
    from perception.config import SegmentationConfig
    from perception.groundtruth import read_poses_csv
    from perception.segmentation.lifting import lift_segmentation
    from perception.segmentation.registry import segment

    root = shared_data / "brighton_beach"
    bundle = read_bundle(root)
    cam = json.loads((root / "camera.json").read_text())
    s = 320 / bundle.camera.width
    K = np.array([[cam["fx_fit_to_dsm"] * s, 0, (320 - 1) / 2], [0, cam["fx_fit_to_dsm"] * s, (180 - 1) / 2],
                  [0, 0, 1]])
    idx, T = read_poses_csv(root / "groundtruth" / "poses.csv")
    dsm = dict(np.load(root / "groundtruth" / "terrain.npz"))
    picks = [12, 13, 14, 15]
    frames = [Frame(i, float(i), cv2.resize(bundle.load_frame(i).image, (320, 180), interpolation=cv2.INTER_AREA))
              for i in picks]
    T_wc = np.stack([T[list(idx).index(i)] for i in picks])
    depth = np.stack([_dsm_depth(t, K, (180, 320), dsm) for t in T_wc])
    assert (depth > 0).mean() > 0.3
    recon = Reconstruction(T_wc, np.repeat(K[None], 4, 0), depth, (depth > 0).astype(np.float32),
                           np.array(picks), np.ones(4, bool), "dsm", metric=True)
    cfg = SegmentationConfig()
    seg = segment(frames, cfg, recon=recon)
    cloud = lift_segmentation(recon, seg, cfg.voxel_m, min_conf=cfg.min_depth_conf).cloud
    views = views_from(recon, frames)
    found, judged = best_opening(cloud, cfg.medoid_max_points, views=views)
    assert len(views) == 4 and judged, "the detector must have had candidates to reject"
    assert found is None, evidence_report(found) if found else None


# --------------------------------------------------------------- the survey refuses without a target


def test_a_survey_with_no_credible_opening_refuses_no_target_and_target_overrides(tmp_path: Path) -> None:
    """A field bundle whose hatch is painted over (frames and labels) and whose survey carries no
    target hint: ``run_survey`` refuses "no target"; with ``target_xyz`` it goes on to the zones."""
    import cv2

    from mission.pipeline import run_survey
    from mission.sim.synth.generate import SynthParams, synthesize
    from perception.errors import NoSafeZone

    root = synthesize(SynthParams(scene="field", seed=2, frames=6, width=160, height=120), tmp_path / "b")
    for lab_png in sorted((root / "groundtruth" / "labels").glob("*.png")):
        lab = cv2.imread(str(lab_png), cv2.IMREAD_UNCHANGED)
        frame_png = root / "frames" / lab_png.name
        img = cv2.imread(str(frame_png))
        hatch = cv2.dilate(np.isin(lab, (8, 10)).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        if hatch.any():
            img[hatch] = np.median(img[~hatch], axis=0)
            lab[hatch] = GRASS
        cv2.imwrite(str(lab_png), lab)
        cv2.imwrite(str(frame_png), img)
    meta = json.loads((root / "survey.json").read_text())
    meta["target_hint"] = None
    (root / "survey.json").write_text(json.dumps(meta))
    with pytest.raises(NoSafeZone, match="^no target"):
        run_survey(root, tmp_path / "out", oracle="all")
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["targets"] == [] and report["error"]["message"].startswith("no target")
    result = run_survey(root, tmp_path / "out2", oracle="all", target_xyz=(2.0, 1.0, 0.0), stop_after="zones")
    assert result.report["targets"][0]["method"] == "override" and "zones" in result.report


def test_bad_view_and_opening_params_are_refused() -> None:
    from perception.errors import InputError

    with pytest.raises(InputError):
        _params(min_frames=0)
    with pytest.raises(InputError):
        _params(min_face_m=3.0)  # above max_face_m
    with pytest.raises(InputError):
        _params(min_recess_shallow_m=0.6)  # deeper than a shaft's min_recess_views_m
    with pytest.raises(InputError):
        ViewParams(min_size_m=5.0)  # above max_size_m


def test_a_mouth_is_recessed_below_the_ground_not_below_walls_and_roofs() -> None:
    from perception.segmentation.openings import OpeningParams, _views_geometry

    p = OpeningParams()
    assert _views_geometry(0.9, 0.9, 0.6, 0.6, 1.0, p) == "shaft"
    # a vent flattened by the stereo: enclosed all round only at shallow_rise_m
    assert _views_geometry(0.6, 0.9, 0.35, 0.35, 1.2, p) == "shallow shaft"
    assert _views_geometry(0.6, 0.9, 0.35, 0.35, 0.6, p) is None  # narrower than the UGV
    assert _views_geometry(0.6, 0.7, 0.35, 0.35, 1.2, p) is None  # open on a side even at shallow_rise_m
    assert _views_geometry(0.9, 0.9, 0.25, 0.25, 1.2, p) is None  # hardly below the ground
    assert _views_geometry(0.7, 0.7, 1.3, 1.2, 1.0, p) == "mouth"  # a culvert in an embankment
    assert _views_geometry(0.7, 0.7, 1.3, 0.3, 1.0, p) is None  # a dark nook whose ring is high only with roofs
    assert _views_geometry(0.5, 0.5, 1.3, 1.2, 1.0, p) is None  # open on half its sides


def _pit(depth_m: float, post: bool = False):  # type: ignore[no-untyped-def]
    """Flat ground with a 1.2 m square pit ``depth_m`` deep at SHAFT; with ``post`` a 0.3 m wide
    ridge rises 1 m above the ground across its middle (a dark bush over a shadowed gap)."""
    cx, cy, half = SHAFT

    def height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        z = np.zeros_like(x)
        inside = (np.abs(x - cx) <= half) & (np.abs(y - cy) <= half)
        z[inside] = -depth_m
        if post:
            z[inside & (np.abs(x - cx) <= 0.15)] = 1.0
        return z

    return height


def test_a_shallow_shaft_only_the_frames_found_needs_to_look_clearly_dark() -> None:
    """The stereo measures a 0.5 m vent at 0.45 m: a shaft that shallow counts only when clearly
    dark in the frames; painted barely dark it is refused, and at 0.4 m min recess it is no shaft."""
    h = _pit(0.45)
    centres = [(0.0, 0.0), (2.0, 0.0), (4.0, 0.0)]
    cloud = _cloud(None, labelled=False, height=h)
    found, judged = best_opening(cloud, 5000, views=_views(centres, None, SHAFT, height=h))
    assert found is not None, [e.verdict for e in judged]
    assert found.target.method == "views" and 0.4 <= found.recess_m < 0.5 and found.image >= 0.6
    assert np.hypot(*(found.target.xyz[:2] - SHAFT[:2])) < 0.3
    faint, judged = best_opening(cloud, 5000, views=_views(centres, None, SHAFT, height=h, dark_grey=70.0))
    assert faint is None and any("shallow shaft only the frames found must look clearly dark" in e.verdict
                                 for e in judged), [e.verdict for e in judged]
    strict, judged = best_opening(cloud, 5000, views=_views(centres, None, SHAFT, height=h),
                                  params=_params(min_recess_shallow_m=0.5))
    assert strict is None and any("no shaft" in e.verdict for e in judged)


def test_a_vent_the_stereo_flattened_counts_when_enclosed_at_its_shallow_rim_and_wide_enough() -> None:
    """A 1.2 m vent measured 0.35 m deep on ground tilting 0.06 m/m (its downhill sectors lie under
    0.25 m above its floor, as on held-out vents 646 and 649): a shallow shaft, enclosed at
    ``shallow_rise_m``; with that rise at 0.25 m, or a width above the vent's, it is refused."""
    cx, cy, half = SHAFT

    def h(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return 0.06 * x - 0.35 * ((np.abs(x - cx) <= half) & (np.abs(y - cy) <= half))

    centres = [(0.0, 0.0), (2.0, 0.0), (4.0, 0.0)]
    cloud = _cloud(None, labelled=False, height=h)
    views = _views(centres, None, SHAFT, height=h)
    found, judged = best_opening(cloud, 5000, views=views)
    assert found is not None and found.target.method == "views", [e.verdict for e in judged]
    assert 0.3 <= found.recess_m < 0.4 and np.hypot(*(found.target.xyz[:2] - SHAFT[:2])) < 0.3
    for strict in (_params(shallow_rise_m=0.25), _params(min_side_shallow_m=1.6)):
        refused, judged = best_opening(cloud, 5000, views=views, params=strict)
        assert refused is None and any("no shaft" in e.verdict for e in judged), [e.verdict for e in judged]


def test_a_wide_classified_mouth_dark_only_off_its_medoid_is_found_on_the_disks_tiling_it() -> None:
    """A 2.4 m classifier cluster whose dark part (a culvert's pipe in its bright headwall) lies 0.8 m
    off its medoid: the medoid's core looks bright in every frame, but a 0.3 m disk tiling the
    cluster finds the pipe, so the frames agree (held-out culverts 300 and 504 were refused so)."""
    pit = (1.0, -1.0, 1.2)
    pipe = (1.8, -1.0, 0.35)
    centres = [(0.0, 0.0), (2.0, 0.0), (4.0, 0.0)]
    views = _views(centres, pit, pipe)
    found, judged = best_opening(_cloud(pit, labelled=True), 5000, views=views)
    assert found is not None and found.target.method != "views", [e.verdict for e in judged]
    assert found.frames_dark == found.frames_seen == 3
    core = [probe(v, found.target.xyz, 0.6) for v in views]
    assert all(g is not None and g[0] < 0.35 for g in core), core  # the medoid alone looks bright
    assert np.hypot(*(found.target.xyz[:2] - pit[:2])) < 0.5


def test_dark_specks_at_a_different_place_in_each_frame_do_not_make_a_wide_cluster_dark() -> None:
    """The same 2.4 m cluster with a dark speck at another of its tiling disks in each frame (shadow
    and clutter on a beach's boulders, as the classifier cluster invented on brighton_beach): only
    the one disk darkest over all frames counts, and it is dark in one frame alone."""
    pit = (1.0, -1.0, 1.2)
    centres = [(0.0, 0.0), (2.0, 0.0), (4.0, 0.0)]
    specks = [(1.8, -1.0, 0.35), (0.2, -1.0, 0.35), (1.0, -1.8, 0.35)]
    views = [replace(_views([c], pit, s)[0], index=i) for i, (c, s) in enumerate(zip(centres, specks, strict=True))]
    _, judged = best_opening(_cloud(pit, labelled=True), 5000, views=views)
    near = [e for e in judged if np.hypot(*(e.target.xyz[:2] - pit[:2])) < 0.8]
    assert near and all(e.frames_seen == 3 and e.frames_dark <= 1 for e in near), \
        [(e.frames_dark, e.frames_seen, e.verdict) for e in near]
    together = _views(centres, pit, specks[0])  # the same speck in every frame
    found, _ = best_opening(_cloud(pit, labelled=True), 5000, views=together)
    assert found is not None and found.frames_dark == 3


def test_a_credible_classifier_cluster_beside_a_darker_blob_places_the_opening() -> None:
    """A labelled 1.2 m pit the frames find dark in 2 of 3 frames and, 1.6 m off, an unlabelled dark
    pit in all 3 (the wet shadow before a culvert's mouth, as on culverts 663 and 681): the blob is
    the more confident, but both are one opening and the classifier's cluster places it; with
    ``same_opening_m`` 1 m they are two and the blob wins."""
    cls_pit, blob_pit = (1.0, -1.0, 0.6), (2.6, -1.0, 0.5)

    def h(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return _height(x, y, cls_pit) + _height(x, y, blob_pit)

    centres = [(0.0, 0.0), (2.0, 0.0), (4.0, 0.0)]
    views = [replace(_views([c], None, darks, height=h)[0], index=i) for i, (c, darks) in
             enumerate(zip(centres, ([cls_pit, blob_pit], [cls_pit, blob_pit], [blob_pit]), strict=True))]
    cloud = _cloud(None, labelled=False, height=h)
    cls = cloud.class_id.copy()
    cls[(cloud.xyz[:, 2] < -0.5) & (np.abs(cloud.xyz[:, 0] - cls_pit[0]) <= cls_pit[2])] = OPENING
    prob = np.zeros_like(cloud.class_prob)
    prob[np.arange(len(cls)), cls] = 1.0
    prob[cls == OPENING, OPENING] = 0.8
    cloud = SemanticCloud(cloud.xyz, cls, cloud.instance_id, cloud.confidence, prob)
    found, judged = best_opening(cloud, 5000, views=views)
    credible = {e.target.method: e for e in judged if e.credible}
    assert set(credible) == {"medoid", "views"}, [(e.target.method, e.verdict) for e in judged]
    assert credible["views"].confidence > credible["medoid"].confidence
    assert found is credible["medoid"] and np.hypot(*(found.target.xyz[:2] - cls_pit[:2])) < 0.3
    apart, _ = best_opening(cloud, 5000, params=_params(same_opening_m=1.0), views=views)
    assert apart is not None and apart.target.method == "views"


def test_a_classifier_cluster_spanning_a_vent_and_its_rim_is_placed_on_the_vents_floor() -> None:
    """The classifier labels a 1.2 m vent (a bowl, as the stereo smooths it) and a 1.5 m strip of
    flat ground along one side of it (its collar): the cluster's medoid leaves the void, its
    floor's median does not (held-out vent_631: 1.17 m off, its floor's median 0.25 m)."""
    cx, cy, half = SHAFT

    def bowl(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        r = np.maximum(np.abs(x - cx), np.abs(y - cy))
        return -0.8 * np.clip((half - r) / 0.3, 0.0, 1.0)

    cloud = _cloud(None, labelled=False, height=bowl)
    x, y = cloud.xyz[:, 0], cloud.xyz[:, 1]
    labelled = (np.maximum(np.abs(x - cx), np.abs(y - cy)) <= half) | (
        (x > cx + half) & (x <= cx + half + 1.5) & (np.abs(y - cy) <= half))
    cls = np.where(labelled, OPENING, cloud.class_id).astype(np.uint8)
    prob = np.zeros_like(cloud.class_prob)
    prob[np.arange(len(cls)), cls] = 1.0
    prob[labelled, OPENING] = 0.8
    cloud = SemanticCloud(cloud.xyz, cls, cloud.instance_id, cloud.confidence, prob)
    found, judged = best_opening(cloud, 5000, views=_views([(0.0, 0.0), (2.0, 0.0), (4.0, 0.0)], None, SHAFT,
                                                           height=bowl))
    assert found is not None and found.target.method == "medoid", [e.verdict for e in judged]
    medoid = representative_point(cloud.xyz[labelled], 5000)[0]
    assert medoid[0] > cx + half, medoid
    assert np.hypot(*(found.target.xyz[:2] - SHAFT[:2])) < 0.2, found.target.xyz


def test_dark_water_in_a_hollow_is_not_a_void() -> None:
    """A dark enclosed 0.8 m pit the frames find in every view: credible over grass, refused when its
    points are classified water at p = 0.45 (a drainage ditch's dark end, as the classifier scored
    those invented on erased culvert layouts), credible again with ``max_water`` above that."""
    centres = [(0.0, 0.0), (2.0, 0.0), (4.0, 0.0)]
    views = _views(centres, SHAFT, SHAFT)
    dry = _cloud(SHAFT, labelled=False)
    found, judged = best_opening(dry, 5000, views=views)
    assert found is not None, [e.verdict for e in judged]
    prob = dry.class_prob.copy()
    pool = dry.xyz[:, 2] < -0.5
    prob[pool] = 0.0
    prob[pool, 6], prob[pool, GRASS] = 0.45, 0.55
    wet = SemanticCloud(dry.xyz, dry.class_id, dry.instance_id, dry.confidence, prob)
    found, judged = best_opening(wet, 5000, views=views)
    near = [e for e in judged if np.hypot(*(e.target.xyz[:2] - SHAFT[:2])) < 0.5]
    assert found is None and near and near[0].verdict.startswith("water (probability 0.4"), [e.verdict for e in judged]
    lenient, _ = best_opening(wet, 5000, views=views, params=_params(max_water=0.6))
    assert lenient is not None


def test_a_shallow_shaft_needs_to_look_darker_than_a_deep_one() -> None:
    """Dark at image 0.70 (as the dark tip of a water channel was, 0.45 m deep, on a held-out culvert
    layout): refused as a 0.45 m shaft (``min_image_shallow``), credible at the mouth's 0.6 and as a
    0.8 m shaft, which needs no particular darkness."""
    centres = [(0.0, 0.0), (2.0, 0.0), (4.0, 0.0)]
    shallow = _pit(0.45)
    cloud = _cloud(None, labelled=False, height=shallow)
    views = _views(centres, None, SHAFT, height=shallow, dark_grey=60.0)
    found, judged = best_opening(cloud, 5000, views=views)
    assert found is None
    near = [e for e in judged if np.hypot(*(e.target.xyz[:2] - SHAFT[:2])) < 0.5]
    assert near and 0.6 < near[0].image < 0.8 and "shallow shaft only the frames found must look clearly dark: " \
        "image 0.70 < 0.80" in near[0].verdict, [e.verdict for e in judged]
    lenient, _ = best_opening(cloud, 5000, views=views, params=_params(min_image_shallow=0.6))
    assert lenient is not None and lenient.target.method == "views"
    deep = _pit(0.8)
    found, judged = best_opening(_cloud(None, labelled=False, height=deep), 5000,
                                 views=_views(centres, None, SHAFT, height=deep, dark_grey=60.0))
    assert found is not None and found.image < 0.8, [e.verdict for e in judged]


def test_a_dark_candidate_whose_points_rise_above_the_ground_is_an_object_not_a_void() -> None:
    """Enclosed, recessed and dark in every frame, but part of it rises 1 m above the ground
    around it (as a dark bush did on an erased culvert layout): vetoed; without the veto it passed."""
    h = _pit(0.8, post=True)
    centres = [(0.0, 0.0), (2.0, 0.0), (4.0, 0.0)]
    cloud = _cloud(None, labelled=False, height=h)
    found, judged = best_opening(cloud, 5000, views=_views(centres, None, SHAFT, height=h))
    assert found is None
    near = [e for e in judged if np.hypot(*(e.target.xyz[:2] - SHAFT[:2])) < 0.5]
    assert near and "above the ground around it" in near[0].verdict and near[0].protrusion_m > 0.5
    loose, judged = best_opening(cloud, 5000, views=_views(centres, None, SHAFT, height=h),
                                 params=_params(max_protrusion_m=5.0))
    assert loose is not None, [e.verdict for e in judged]


def test_a_void_the_frames_find_not_dark_is_refused_however_deep_and_labelled() -> None:
    """A 1.2 m pit labelled opening (p = 0.8) whose frames show plain bright grass there: the frames'
    dissent refuses it, as for a shallow one (weak evidence is a refusal, not a half-confidence target)."""
    centres = [(0.0, 0.0), (2.0, 0.0), (4.0, 0.0)]
    for depth in (1.2, 0.8):
        pit = _pit(depth)
        found, judged = best_opening(_cloud(SHAFT, labelled=True, height=pit), 5000,
                                     views=_views(centres, None, None, height=pit))
        assert found is None and "dark or barred in only 0" in judged[0].verdict, depth


def test_a_mouth_whose_dark_disk_holds_the_slope_above_it_is_not_taken_for_an_object() -> None:
    """A culvert mouth cut only 1.4 m into the embankment, its shadow spilling onto the slope above:
    the candidate's points rise above the ground around it, as a bush's do, yet it is a mouth (the
    veto is a shaft's; v1 of it lost a held-out culvert that way)."""

    def short_cut(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        z = np.clip(y, 0.0, 3.0)
        z[(np.abs(x) <= 0.8) & (y > -0.3) & (y < 1.4)] = -0.1
        return z

    cloud = _cloud(None, labelled=False, height=short_cut)
    centres = [(0.0, -1.0), (2.0, -1.0), (4.0, -1.0)]
    found, judged = best_opening(cloud, 5000, views=_views(centres, None, MOUTH, height=short_cut))
    assert found is not None, [e.verdict for e in judged]
    assert found.target.method == "views" and found.protrusion_m > 0.3 and found.enclosure < 0.85
