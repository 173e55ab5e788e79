"""Zone selection: footprint candidates, J ranking, greedy separation, NoSafeZone, outputs, GT metrics."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from zonemaps import make_map

from perception.config import ZoneConfig
from perception.errors import InputError, NoSafeZone
from perception.geometry import geodetic_to_enu
from perception.groundtruth import TerrainTruth
from planner.zone_metrics import zone_safety_metrics
from planner.zones import disk_kernel, footprint_safe, rank_zones, select_zones, zone_candidates, zone_score
from planner.zones_io import draw_zones_png, write_zones_geojson, zones_report

ORIGIN = (47.3977, 8.5456, 488.0)


def uniform(rows: int = 80, cols: int = 80, t: float = 0.8, res: float = 0.25):
    return make_map(np.full((rows, cols), t), res=res)


def test_zone_score_formula():
    cfg = ZoneConfig(lam=0.25, r_max_m=10.0)
    # (1 - 0.25) * 0.8 + 0.25 * (1 - 4/10) = 0.6 + 0.15
    assert zone_score(0.8, 4.0, cfg) == pytest.approx(0.75)
    assert zone_score(np.array([1.0, 0.6]), np.array([0.0, 10.0]), cfg) == pytest.approx([1.0, 0.45])


def test_disk_kernel_holds_every_cell_the_disk_overlaps():
    # 1 m disk on 1 m cells: the diagonal neighbours' near corners are 0.71 m away, the next ring 1.5 m.
    assert disk_kernel(1.0, 1.0).tolist() == [[1, 1, 1], [1, 1, 1], [1, 1, 1]]
    assert disk_kernel(0.4, 1.0).tolist() == [[1]]
    # 0.6 m on 0.2 m cells: ring 3 is 0.5 m off (in) but its corner cell 0.71 m (out).
    k = disk_kernel(0.6, 0.2)
    assert k.shape == (7, 7) and k.sum() == 45 and k[0, 0] == 0 and k[0, 1] == 1


def test_ranking_matches_hand_computation():
    # 9x9 cells of 1 m, T = 0.7 except one 1.0 cell at (row 4, col 6); a 0.5 m footprint overlaps
    # a plus of 5 cells (the diagonal neighbours' near corners are 0.71 m off).
    T = np.full((9, 9), 0.7)
    T[4, 6] = 1.0
    tmap = make_map(T, res=1.0)
    cfg = ZoneConfig(footprint_radius_m=0.5, T_th=0.6, lam=0.3, r_max_m=10.0, top_k=1, separation_m=0.0,
                     ugv_half_width_m=0.3, entrance_approach_m=1.0, entrance_keepout_m=0.0, landing_error_m=0.0)
    target = np.array([4.5, 4.5, 0.0])  # centre of cell (4, 4)
    c = zone_candidates(tmap, target[:2], cfg)
    # Cell (4, 5): footprint mean (4*0.7 + 1.0)/5 = 0.76, d = 1 -> J = 0.7*0.76 + 0.3*0.9 = 0.802
    # Cell (4, 4): mean 0.7, d = 0 -> 0.79;  cell (4, 6): mean 0.76, d = 2 -> 0.772.
    assert (c.rows[0], c.cols[0]) == (4, 5)
    assert c.T[0] == pytest.approx(0.76) and c.J[0] == pytest.approx(0.802)
    by_cell = {(int(r), int(k)): j for r, k, j in zip(c.rows, c.cols, c.J, strict=True)}
    assert by_cell[(4, 4)] == pytest.approx(0.79)
    assert by_cell[(4, 6)] == pytest.approx(0.772)
    assert np.all(np.diff(c.J) <= 1e-12)  # sorted best first
    sel = select_zones(tmap, target, cfg)
    z = sel.selected
    assert z is not None and z.rank == 1
    assert z.xyz.tolist() == [5.5, 4.5, 0.0]
    assert z.J == pytest.approx(0.802) and z.T == pytest.approx(0.76)


def test_a_zone_at_the_edge_of_good_ground_ranks_below_one_a_landing_error_inside_it():
    """T 0.9 ground east of x = 5 m, T 0.65 (a candidate still, the classifier's riprap) west of it,
    the target on the boundary: on the footprint alone the best zone hugs the boundary; its T
    averaged over the footprint widened by the 0.6 m landing error moves it that far east."""
    T = np.full((40, 80), 0.9)
    T[:, :20] = 0.65
    tmap = make_map(T, res=0.25)
    target = np.array([5.0, 5.0, 0.0])
    edge = {}
    for err in (0.0, 0.6):
        cfg = ZoneConfig(landing_error_m=err, entrance_keepout_m=0.0, separation_m=0.0, top_k=1)
        z = select_zones(tmap, target, cfg).selected
        assert z is not None
        edge[err] = z.xyz[0] - 5.0
    assert edge[0.0] < 0.75 and edge[0.6] >= edge[0.0] + 0.5, edge


def test_candidates_respect_r_max_and_threshold():
    tmap = uniform(80, 80)
    cfg = ZoneConfig(r_max_m=6.0)
    c = zone_candidates(tmap, np.array([10.0, 10.0]), cfg)
    assert len(c) > 0 and c.d.max() <= 6.0 and c.d.min() >= cfg.entrance_keepout_m
    assert len(zone_candidates(tmap, np.array([10.0, 10.0]), ZoneConfig(T_th=0.85))) == 0


def test_separation_and_determinism():
    tmap = uniform(120, 120)
    target = np.array([15.0, 15.0, 0.0])
    cfg = ZoneConfig(top_k=5, separation_m=3.0, r_max_m=10.0, entrance_keepout_m=0.0)
    sel = select_zones(tmap, target, cfg)
    xy = np.array([z.xyz[:2] for z in sel.zones])
    assert len(xy) == 5
    d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    assert d[np.triu_indices(5, 1)].min() >= 3.0
    assert [z.rank for z in sel.zones] == [1, 2, 3, 4, 5]
    assert all(a.J >= b.J for a, b in zip(sel.zones, sel.zones[1:], strict=False))
    # Without separation the same map packs the picks next to each other.
    tight = select_zones(tmap, target, cfg.model_copy(update={"separation_m": 0.0}))
    xt = np.array([z.xyz[:2] for z in tight.zones])
    assert np.hypot(*(xt[:, None, :] - xt[None, :, :]).transpose(2, 0, 1))[np.triu_indices(5, 1)].min() < 3.0
    again = select_zones(tmap, target, cfg)
    assert [z.xyz.tolist() for z in again.zones] == [z.xyz.tolist() for z in sel.zones]


def test_tie_breaking_prefers_lower_row_then_column():
    tmap = uniform(40, 40)
    # Target on a cell corner: the four cells around it tie on T and d.
    c = zone_candidates(tmap, np.array([5.0, 5.0]), ZoneConfig(entrance_keepout_m=0.0))
    assert (c.rows[0], c.cols[0]) == (19, 19)
    assert (c.rows[1], c.cols[1]) == (19, 20)
    assert (c.rows[2], c.cols[2]) == (20, 19)


def test_footprint_rejected_beside_obstacle():
    T = np.full((60, 60), 0.9)
    cls = np.full((60, 60), 2)
    cls[30, 30] = 5  # one rock cell
    T[30, 30] = 0.0
    tmap = make_map(T, cls)
    cfg = ZoneConfig(footprint_radius_m=0.6)
    safe, _ = footprint_safe(tmap, cfg)
    xc, yc = tmap.cell_centres()
    d = np.hypot(xc[None, :] - xc[30], yc[:, None] - yc[30])
    interior = np.zeros_like(safe)
    interior[3:-3, 3:-3] = True
    assert not safe[interior & (d < 0.6 + 0.125)].any()  # footprint overlaps the rock cell
    assert safe[interior & (d >= 0.6 + 0.125)].all()
    # A single good cell among poor ones is no zone, however close to the target.
    T2 = np.full((40, 40), 0.5)
    T2[20, 20] = 1.0
    with pytest.raises(NoSafeZone, match="no candidate"):
        select_zones(make_map(T2), np.array([5.1, 5.1, 0.0]), ZoneConfig())


def test_unknown_cell_in_footprint_rejects():
    known = np.ones((40, 40), dtype=bool)
    known[20, 22] = False
    tmap = make_map(np.full((40, 40), 0.9), known=known)
    safe, _ = footprint_safe(tmap, ZoneConfig(footprint_radius_m=0.6))
    assert not safe[20, 20] and not safe[20, 24] and safe[20, 25]
    # ...and so is a footprint hanging off the grid.
    assert not safe[0, 20] and not safe[1, 20] and safe[2, 20]


def test_no_safe_zone_none_reachable():
    # The entrance sits on an island ringed by water; all good ground is outside the ring.
    n = 100
    T = np.full((n, n), 0.9)
    cls = np.full((n, n), 2)
    ii, jj = np.mgrid[:n, :n]
    r = np.hypot(ii - 50, jj - 50) * 0.25
    water = (r > 1.5) & (r < 3.5)
    cls[water] = 6
    T[water] = 0.0
    T[r <= 1.5] = 0.5  # island too poor (below T_th) to land on, but drivable
    tmap = make_map(T, cls)
    target = np.array([12.625, 12.625, 0.0])
    with pytest.raises(NoSafeZone, match="none reachable") as err:
        select_zones(tmap, target, ZoneConfig(top_k=3))
    assert "no passable path" in str(err.value)
    sel = rank_zones(tmap, target, ZoneConfig(top_k=3))
    assert sel.selected is None and len(sel.zones) >= 3 and not any(z.reachable for z in sel.zones)
    assert all(z.reason for z in sel.zones)


def test_no_safe_zone_no_candidate():
    with pytest.raises(NoSafeZone, match="no candidate"):
        select_zones(uniform(t=0.4), np.array([10.0, 10.0, 0.0]), ZoneConfig())


def test_bad_target_is_input_error():
    with pytest.raises(InputError, match="target"):
        rank_zones(uniform(), np.array([np.nan, 1.0, 0.0]), ZoneConfig())


def test_origin_gives_wgs84():
    sel = select_zones(uniform(), np.array([10.0, 10.0, 0.0]), ZoneConfig(), origin=ORIGIN)
    z = sel.selected
    assert z is not None and z.lat_lon_alt is not None
    back = geodetic_to_enu(*z.lat_lon_alt, ORIGIN)
    assert np.allclose(back, z.xyz, atol=1e-6)
    assert rank_zones(uniform(), np.array([10.0, 10.0, 0.0]), ZoneConfig()).zones[0].lat_lon_alt is None


def _selection_with_unreachable():
    # Left half T 0.7, right half T 1.0 behind a water channel; entrance on the left bank.
    T = np.full((80, 120), 0.7)
    cls = np.full((80, 120), 2)
    T[:, 64:] = 1.0
    cls[:, 56:64] = 6
    T[:, 56:64] = 0.0
    tmap = make_map(T, cls)
    return tmap, rank_zones(tmap, np.array([13.0, 10.0, 0.0]), ZoneConfig(top_k=2, separation_m=2.0), origin=ORIGIN)


def test_geojson_structure(tmp_path):
    _, sel = _selection_with_unreachable()
    assert any(not z.reachable for z in sel.zones) and sel.selected is not None
    path = write_zones_geojson(sel, tmp_path / "zones.geojson", ORIGIN)
    fc = json.loads(path.read_text())
    assert fc["type"] == "FeatureCollection"
    kinds = [f["properties"]["kind"] for f in fc["features"]]
    assert kinds.count("entrance") == 1 and kinds.count("zone") == len(sel.zones)
    assert kinds.count("ugv_path") == sum(len(z.ugv_path_xy) >= 2 for z in sel.zones)
    for f in fc["features"]:
        g = f["geometry"]
        if f["properties"]["kind"] == "zone":
            assert g["type"] == "Point" and len(g["coordinates"]) == 3
            assert set(f["properties"]) >= {"rank", "T", "J", "reachable", "selected"}
            lon, lat = g["coordinates"][:2]
            assert abs(lon - ORIGIN[1]) < 1e-3 and abs(lat - ORIGIN[0]) < 1e-3  # [lon, lat] order
        elif f["properties"]["kind"] == "ugv_path":
            assert g["type"] == "LineString" and len(g["coordinates"]) >= 2
    selected = [f for f in fc["features"] if f["properties"].get("selected")]
    assert len(selected) == 1 and selected[0]["properties"]["rank"] == sel.selected.rank
    with pytest.raises(InputError, match="origin"):
        write_zones_geojson(sel, tmp_path / "x.geojson", None)  # type: ignore[arg-type]


def test_zones_report_and_png(tmp_path):
    tmap, sel = _selection_with_unreachable()
    rep = zones_report(sel)
    json.dumps(rep, allow_nan=False)  # report.json is strict JSON
    assert [r["rank"] for r in rep] == [z.rank for z in sel.zones]
    keys = {"rank", "xyz", "lat", "lon", "alt", "T", "J", "reachable", "ugv_path_m", "approach_m", "reason",
            "ugv_path_xy"}
    assert all(set(r) == keys for r in rep)
    assert all(np.allclose(np.reshape(r["ugv_path_xy"], (-1, 2)), z.ugv_path_xy, atol=1e-3) for r, z in zip(rep, sel.zones, strict=True))
    bad = [r for r in rep if not r["reachable"]]
    assert bad and all(r["reason"] for r in bad)
    png = draw_zones_png(tmap, sel, sel.target_xyz, tmp_path / "zones.png")
    img = cv2.imread(str(png))
    assert img is not None and img.shape == (80 * 5, 120 * 5, 3)  # upscaled so the long side >= 600 px
    bgr = img.reshape(-1, 3)
    assert (bgr == (40, 200, 40)).all(axis=1).any()  # a reachable zone/path in green
    assert (bgr == (40, 40, 230)).all(axis=1).any()  # an unreachable zone in red


def _truth_from(tmap, traversable):
    return TerrainTruth(tmap.x0, tmap.y0, tmap.res, np.zeros(tmap.shape), tmap.class_id.copy(), traversable, {})


def test_zone_safety_metrics():
    # Drivable but unlandable (T 0.5) ground within 4 m of the entrance pushes the zone away from it.
    T = np.full((80, 120), 0.8)
    xc, yc = (np.arange(120) + 0.5) * 0.25, (np.arange(80) + 0.5) * 0.25
    T[np.hypot(xc[None, :] - 13.0, yc[:, None] - 10.0) < 4.0] = 0.5
    tmap = make_map(T)
    sel = select_zones(tmap, np.array([13.0, 10.0, 0.0]), ZoneConfig(entrance_approach_m=1.0))
    z = sel.selected
    trav = np.ones(tmap.shape, dtype=bool)
    m = zone_safety_metrics(sel, _truth_from(tmap, trav.copy()))
    assert m["zone_safe"] is True and m["zone_reachable"] is True
    assert m["zone_entrance_dist_m"] == pytest.approx(np.hypot(*(z.xyz[:2] - sel.target_xyz[:2])))
    # A hazard under the footprint (but not the centre) makes the zone unsafe.
    i, j = tmap.cell_of(z.xyz[:2] + np.array([0.5, 0.0]))
    t2 = trav.copy()
    t2[i, j] = False
    assert zone_safety_metrics(sel, _truth_from(tmap, t2))["zone_safe"] is False
    # A hazard on the middle of the path makes it unreachable, and so does one at its end: the path
    # ends on the ground the UGV must stand on (its goal near the entrance).
    path = z.ugv_path_xy
    assert len(path) > 8
    s = np.concatenate([[0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
    mid = path[np.searchsorted(s, s[-1] / 2)]
    t3 = trav.copy()
    t3[tmap.cell_of(mid)] = False
    assert zone_safety_metrics(sel, _truth_from(tmap, t3))["zone_reachable"] is False
    t4 = trav.copy()
    t4[tmap.cell_of(path[-1])] = False
    assert zone_safety_metrics(sel, _truth_from(tmap, t4))["zone_reachable"] is False
    assert zone_safety_metrics(sel, _truth_from(tmap, trav))["zone_reachable"] is True
    none = rank_zones(uniform(t=0.4), np.array([10.0, 10.0, 0.0]), ZoneConfig())
    assert zone_safety_metrics(none, _truth_from(tmap, trav)) == {
        "zone_safe": None, "zone_reachable": None, "zone_entrance_dist_m": None}


def test_zone_group_reads_report_and_truth(tmp_path):
    from perception import atomic
    from perception.evaluate import METRIC_GROUPS, evaluate
    from perception.groundtruth import write_terrain
    from planner.zone_metrics import zone_group
    from planner.zones_io import zone_settings

    T = np.full((80, 120), 0.8)
    xc, yc = (np.arange(120) + 0.5) * 0.25, (np.arange(80) + 0.5) * 0.25
    T[np.hypot(xc[None, :] - 13.0, yc[:, None] - 10.0) < 4.0] = 0.5
    tmap = make_map(T)
    sel = select_zones(tmap, np.array([13.0, 10.0, 0.0]), ZoneConfig())
    out, truth_dir = tmp_path / "out", tmp_path / "gt"
    report = {"zones": zones_report(sel), "selected_zone": sel.selected.rank, "zone_settings": zone_settings(sel),
              "targets": [{"xyz": sel.target_xyz.tolist()}]}
    atomic.write_json(out / "report.json", report)
    trav = np.ones(tmap.shape, dtype=bool)
    write_terrain(truth_dir / "terrain.npz", _truth_from(tmap, trav))
    got = evaluate(out, truth_dir, {**METRIC_GROUPS, "zones": zone_group})
    want = zone_safety_metrics(sel, _truth_from(tmap, trav))
    assert got["zone_safe"] is True and got["zone_reachable"] is True
    assert got["zone_entrance_dist_m"] == pytest.approx(want["zone_entrance_dist_m"])
    # The true entrance from scene.json wins over the report's target.
    atomic.write_json(truth_dir / "scene.json", {"entrance": {"xyz": [0.0, 0.0, 0.0]}})
    moved = evaluate(out, truth_dir, {"zones": zone_group})
    assert moved["zone_entrance_dist_m"] == pytest.approx(float(np.hypot(*sel.selected.xyz[:2])))
    # A hazard on the reported path (read from report.json) is caught.
    path = np.asarray(report["zones"][sel.selected.rank - 1]["ugv_path_xy"])
    t2 = trav.copy()
    t2[tmap.cell_of(path[len(path) // 3])] = False
    write_terrain(truth_dir / "terrain.npz", _truth_from(tmap, t2))
    assert evaluate(out, truth_dir, {"zones": zone_group})["zone_reachable"] is False


def test_the_footprint_keeps_out_of_the_entrance_even_where_T_is_best():
    """A flat slab beside a hatch (its lid, its collar) reads as perfect ground; zones still keep
    ``entrance_keepout_m`` from the entrance point, whose own position is uncertain by up to a metre."""
    T = np.full((80, 80), 0.8)
    T[38:44, 38:44] = 1.0  # the best patch wraps the target
    tmap = make_map(T)
    target = np.array([10.0, 10.0, 0.0])
    near = select_zones(tmap, target, ZoneConfig(entrance_keepout_m=0.0)).selected
    assert near is not None and np.hypot(*(near.xyz[:2] - target[:2])) < 1.0
    cfg = ZoneConfig()
    assert cfg.entrance_keepout_m == 4.0
    kept = select_zones(tmap, target, cfg)
    d = np.hypot(*(np.array([z.xyz[:2] for z in kept.zones]) - target[:2]).T)
    assert kept.selected is not None and d.min() >= cfg.entrance_keepout_m
    assert d.min() <= cfg.entrance_keepout_m + 0.5  # and no farther than it must


def test_a_keep_out_as_wide_as_the_search_radius_is_refused():
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="entrance_keepout_m"):
        ZoneConfig(r_max_m=4.0)
