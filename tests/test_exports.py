"""QGroundControl plan, QGC WPL 110 and GeoTIFF exports: structure and round trip to the uploaded items."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from mission import exports
from mission.autopilot_storage import EXACT
from mission.mission_items import MAV_CMD_DO_WINCH, MAV_CMD_NAV_LOITER_TIME, MAV_CMD_NAV_WAYPOINT
from perception.config import Config
from perception.errors import InputError
from perception.geometry import enu_to_geodetic
from perception.types import MissionPlan, TraversabilityMap, Waypoint, Zone

ORIGIN = (47.3977, 8.5456, 488.0)


def _plan(action: str = "winch") -> MissionPlan:
    zone = Zone(rank=1, xyz=np.array([12.0, -4.0, 0.3]), T=0.9, J=0.8, reachable=True)
    wps = (Waypoint(np.array([0.0, 0.0, 20.0]), 3.0), Waypoint(np.array([6.0, -2.0, 12.0]), 3.0),
           Waypoint(np.array([12.0, -4.0, 5.3]), 1.5, hold_s=3.0))
    return MissionPlan(waypoints=wps, action=action, zone=zone)


@pytest.fixture
def config() -> Config:
    return Config()


def test_qgc_plan_follows_the_documented_schema(config):
    items = exports.mission_items_for(_plan(), ORIGIN, config)
    doc = exports.qgc_plan(items, ORIGIN, geofence_radius_m=150.0)
    json.dumps(doc, allow_nan=False)  # strict JSON: QGC's parser rejects NaN literals
    assert doc["fileType"] == "Plan" and doc["version"] == 1 and isinstance(doc["groundStation"], str)
    m = doc["mission"]
    assert m["version"] == 2 and m["firmwareType"] == exports.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert m["vehicleType"] == exports.MAV_TYPE_QUADROTOR and m["cruiseSpeed"] > 0 and m["hoverSpeed"] > 0
    assert m["plannedHomePosition"] == list(ORIGIN)
    assert len(m["items"]) == len(items)
    for k, (entry, it) in enumerate(zip(m["items"], items, strict=True)):
        assert entry["type"] == "SimpleItem" and entry["doJumpId"] == k + 1
        assert entry["command"] == it.command and entry["autoContinue"] is True
        assert len(entry["params"]) == 7
        if it.command in (MAV_CMD_NAV_WAYPOINT, MAV_CMD_NAV_LOITER_TIME):
            assert entry["frame"] == 3 and entry["AltitudeMode"] == 1
            assert entry["AMSLAltAboveTerrain"] is None and entry["Altitude"] == entry["params"][6]
            assert abs(entry["params"][4] - ORIGIN[0]) < 1e-3 and abs(entry["params"][5] - ORIGIN[1]) < 1e-3
        else:
            assert "AltitudeMode" not in entry
    assert any(e["command"] == MAV_CMD_DO_WINCH for e in m["items"])
    fence = doc["geoFence"]
    assert fence["version"] == 2 and fence["polygons"] == []
    assert fence["circles"][0]["circle"] == {"center": [ORIGIN[0], ORIGIN[1]], "radius": 150.0}
    assert fence["circles"][0]["inclusion"] is True
    assert doc["rallyPoints"] == {"points": [], "version": 2}


def test_plan_file_items_are_the_uploaded_items(tmp_path, config):
    plan = _plan()
    path = exports.write_qgc_plan(tmp_path / "mission.plan", plan, ORIGIN, config)
    doc = json.loads(path.read_text())
    uploaded = exports.mission_items_for(plan, ORIGIN, config)
    back = [exports.item_from_file_row(k, e["frame"], e["command"], e["params"], e["autoContinue"])
            for k, e in enumerate(doc["mission"]["items"])]
    assert [EXACT.difference(a, b) for a, b in zip(uploaded, back, strict=True)] == [""] * len(uploaded)


def test_land_action_ends_with_nav_land_at_the_zone(config):
    cfg = config.model_copy(update={"mission": config.mission.model_copy(update={"deploy_action": "land"})})
    doc = exports.qgc_plan(exports.mission_items_for(_plan(), ORIGIN, cfg), ORIGIN)
    last = doc["mission"]["items"][-1]
    assert last["command"] == 21 and last["Altitude"] == 0.0
    lat, lon, _ = enu_to_geodetic(np.array([12.0, -4.0, 0.0]), ORIGIN)
    assert abs(last["params"][4] - lat) < 2e-7 and abs(last["params"][5] - lon) < 2e-7


def test_wpl_text_home_first_tab_separated_and_round_trips(tmp_path, config):
    plan = _plan()
    text = exports.write_wpl(tmp_path / "mission.waypoints", plan, ORIGIN, config).read_text()
    lines = text.splitlines()
    assert lines[0] == "QGC WPL 110"
    rows = [line.split("\t") for line in lines[1:]]
    assert all(len(r) == 12 for r in rows)
    assert [int(r[0]) for r in rows] == list(range(len(rows)))
    assert rows[0][1:4] == ["1", "0", "16"]  # home: current, MAV_FRAME_GLOBAL, NAV_WAYPOINT
    assert all(r[1] == "0" for r in rows[1:])
    uploaded = exports.mission_items_for(plan, ORIGIN, config, include_home=True)
    back = [exports.item_from_file_row(int(r[0]), int(r[2]), int(r[3]), [float(v) for v in r[4:11]], int(r[11]))
            for r in rows]
    assert [EXACT.difference(a, b) for a, b in zip(uploaded, back, strict=True)] == [""] * len(uploaded)


def test_bad_inputs_are_refused(config):
    items = exports.mission_items_for(_plan(), ORIGIN, config)
    with pytest.raises(InputError, match="home"):
        exports.qgc_plan(items, (95.0, 0.0, 0.0))
    with pytest.raises(InputError, match="at least one"):
        exports.qgc_plan([], ORIGIN)
    with pytest.raises(InputError, match="seq 0"):
        exports.wpl_text(items[1:])
    with pytest.raises(InputError, match="7 params"):
        exports.item_from_file_row(0, 3, 16, [0.0] * 6)


def _tmap() -> TraversabilityMap:
    rows, cols = 8, 12
    rng = np.random.default_rng(0)
    T = rng.uniform(0, 1, (rows, cols)).astype(np.float32)
    known = np.ones((rows, cols), bool)
    known[0, :3] = False
    z = np.zeros((rows, cols), np.float32)
    return TraversabilityMap(x0=-3.0, y0=-2.0, res=0.5, height=z, slope=z, roughness=z, clearance=z, T_geo=T,
                             T_sem=T, conf=z + 1, T=T, class_id=np.full((rows, cols), 3, np.uint8),
                             count=np.ones((rows, cols), np.int32), known=known)


def test_geotiff_grid_matches_the_map(tmp_path):
    rasterio = pytest.importorskip("rasterio")
    from rasterio.warp import transform as warp

    tmap = _tmap()
    path = exports.write_geotiff(tmap, tmp_path / "T.tif", ORIGIN)
    assert path is not None
    with rasterio.open(path) as ds:
        band = ds.read(1)
        assert ds.count == 1 and ds.dtypes[0] == "float32" and band.shape == tmap.shape
        # north-up: raster row 0 is the map's last row (largest y)
        np.testing.assert_array_equal(band[::-1][tmap.known], tmap.T[tmap.known])
        assert np.isnan(band[::-1][~tmap.known]).all()
        # the centre of cell (row 2, col 5) lands where ENU→WGS84 puts it
        i, j = 2, 5
        x, y = tmap.x0 + (j + 0.5) * tmap.res, tmap.y0 + (i + 0.5) * tmap.res
        r = tmap.shape[0] - 1 - i
        cx, cy = ds.xy(r, j)
        assert abs(cx - x) < 1e-9 and abs(cy - y) < 1e-9
        lon, lat = warp(ds.crs, "EPSG:4326", [cx], [cy])
        want = enu_to_geodetic(np.array([x, y, 0.0]), ORIGIN)
        assert abs(lat[0] - want[0]) < 1e-7 and abs(lon[0] - want[1]) < 1e-7


def test_geotiff_skipped_without_rasterio(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "rasterio", None)  # import rasterio → ImportError
    assert exports.write_geotiff(_tmap(), tmp_path / "T.tif", ORIGIN) is None
    assert not (tmp_path / "T.tif").exists()
