"""Exports read back with the libraries a user would use: rasterio, pyproj, json."""

import json

import numpy as np
import pytest
import rasterio

from maps.geo import WGS84, transformer
from sinroute.cli import main
from sinroute.exports import NODATA, corners

from .conftest import make_channel_map


def placed_map(power, **kwargs):
    return make_channel_map(power, meta={"source": "test", "crs": "EPSG:32632", "origin": [612000.0, 4841000.0]},
                            **kwargs)


@pytest.fixture
def files(tmp_path, small_scenario_toml, capsys):
    channels, plan = tmp_path / "m.npz", tmp_path / "p.json"
    assert main(["trace", "--scenario", str(small_scenario_toml), "--out", str(channels)]) == 0
    assert main(["plan", str(channels), "--start", "0,4", "--goal", "5,0", "--json", str(plan)]) == 0
    capsys.readouterr()
    return channels, plan


def test_the_pisa_like_city_lies_at_pisa():
    from maps.procedural import PISA_TOWER_LONLAT, procedural_city

    city = procedural_city("pisa-like", seed=3)
    assert city.crs == "EPSG:32632"
    lon, lat = transformer(city.crs, WGS84).transform(city.origin[0] + 230.0, city.origin[1] + 520.0)
    assert lon == pytest.approx(PISA_TOWER_LONLAT[0], abs=1e-9) and lat == pytest.approx(PISA_TOWER_LONLAT[1], abs=1e-9)


def test_geotiff_holds_the_map_in_its_crs(tmp_path, files):
    from raytrace.channelmap import ChannelMap

    channels, _ = files
    m = ChannelMap.load(channels)
    tif = tmp_path / "sinr.tif"
    assert main(["export", str(channels), "--geotiff", str(tif)]) == 0
    with rasterio.open(tif) as dataset:
        assert dataset.crs.to_string() == m.crs and dataset.count == 2 + m.num_tx
        assert dataset.descriptions[0] == "sinr_db" and dataset.descriptions[1] == "serving_station"
        assert dataset.tags()["stations"].split(",") == m.tx_names.tolist()
        sinr, serving, power = dataset.read(1), dataset.read(2), dataset.read(3)
        # the transform puts every cell centre where the map says, rows from the north
        for iy, ix in ((0, 0), (m.ny - 1, m.nx - 1), (2, 3)):
            east, north = m.projected_xy(m.x_m[ix], m.y_m[iy])
            row, col = dataset.index(float(east), float(north))
            assert (row, col) == (m.ny - 1 - iy, ix)
            expected = m.sinr_db[iy, ix]
            assert sinr[row, col] == (pytest.approx(expected, abs=1e-4) if np.isfinite(expected) else NODATA)
            assert serving[row, col] == (m.serving[iy, ix] if m.serving[iy, ix] >= 0 else NODATA)
            p = m.rx_power_dbm[0, iy, ix]
            assert power[row, col] == (pytest.approx(p, abs=1e-4) if np.isfinite(p) else NODATA)
        assert dataset.res == (m.cell_m, m.cell_m)


def test_plan_exports_land_on_the_cell_centres(tmp_path, files):
    from raytrace.channelmap import ChannelMap

    channels, plan_file = files
    m = ChannelMap.load(channels)
    plan = json.loads(plan_file.read_text())
    out = {k: tmp_path / f"p.{k}" for k in ("geojson", "kml", "plan", "waypoints")}
    assert main(["export", str(plan_file), "--map", str(channels), "--geojson", str(out["geojson"]), "--kml",
                 str(out["kml"]), "--qgc", str(out["plan"]), "--waypoints", str(out["waypoints"])]) == 0
    collection = json.loads(out["geojson"].read_text())
    line = collection["features"][0]
    assert line["geometry"]["type"] == "LineString" and line["properties"]["metrics"]["cost"] == plan["cost"]
    lonlat = np.array(line["geometry"]["coordinates"])
    east, north = transformer(WGS84, m.crs).transform(lonlat[:, 0], lonlat[:, 1])
    cells = np.array(plan["path"])
    e0, n0 = m.origin
    np.testing.assert_allclose(east - e0, m.x_m[cells[:, 0]], atol=0.01)
    np.testing.assert_allclose(north - n0, m.y_m[cells[:, 1]], atol=0.01)
    assert len(line["properties"]["sinr_db"]) == len(cells) and len(line["properties"]["serving"]) == len(cells)
    assert "<LineString>" in out["kml"].read_text()

    mission = json.loads(out["plan"].read_text())
    assert mission["fileType"] == "Plan" and mission["mission"]["version"] == 2
    items = mission["mission"]["items"]
    commands = [item["command"] for item in items]
    assert commands[0] == 22 and commands[1] == 178 and commands[-1] == 21
    navigation = [c for c in commands if c in (16, 21, 22)]
    assert len(navigation) == len(corners(cells)) + 2  # corners (the goal last), takeoff and land
    assert items[1]["params"][1] == plan["cost_weights"]["speed_mps"]
    assert all(item["Altitude"] == pytest.approx(150.0) for item in items if item["command"] in (16, 22))
    rows = out["waypoints"].read_text().splitlines()
    assert rows[0] == "QGC WPL 110" and len(rows) == 2 + len(items)
    assert all(len(r.split("\t")) == 12 for r in rows[1:])


def test_corners_merge_collinear_cells():
    path = np.array([[0, 0], [1, 0], [2, 0], [2, 1], [2, 2], [3, 2]])
    assert corners(path) == [2, 4, 5]
    assert corners(np.array([[0, 0, 0], [0, 0, 1], [1, 0, 1], [2, 0, 1], [2, 0, 0]])) == [1, 3, 4]


def test_a_layered_plan_exports_its_altitudes(tmp_path):
    power = np.random.default_rng(0).uniform(-90, -60, (2, 3, 4, 5))
    m = placed_map(power, z_m=[30.0, 60.0, 90.0], altitude_m=[30.0, 60.0, 90.0])
    channels = m.save(tmp_path / "layers.npz")
    plan = tmp_path / "p.json"
    assert main(["plan", str(channels), "--start", "0,3,2", "--goal", "4,0,0", "--json", str(plan)]) == 0
    assert main(["export", str(plan), "--map", str(channels), "--geojson", str(tmp_path / "p.geojson"),
                 "--qgc", str(tmp_path / "p.plan")]) == 0
    cells = np.array(json.loads(plan.read_text())["path"])
    coordinates = np.array(json.loads((tmp_path / "p.geojson").read_text())["features"][0]["geometry"]["coordinates"])
    np.testing.assert_allclose(coordinates[:, 2], np.array([30.0, 60.0, 90.0])[cells[:, 2]])
    items = json.loads((tmp_path / "p.plan").read_text())["mission"]["items"]
    assert items[0]["Altitude"] == 90.0 and items[-1]["command"] == 21
    tif = tmp_path / "layers.tif"
    assert main(["export", str(channels), "--geotiff", str(tif)]) == 0
    for altitude in (30, 60, 90):
        with rasterio.open(tmp_path / f"layers_{altitude}m.tif") as dataset:
            assert dataset.tags()["altitude_above_ground_m"] == f"{altitude:.1f}"


def test_a_map_without_a_place_is_refused(tmp_path, capsys, small_scenario_toml):
    channels = tmp_path / "flat.npz"
    assert main(["trace", "--city", "flat", "--scenario", str(small_scenario_toml), "--out", str(channels)]) == 0
    capsys.readouterr()
    assert main(["export", str(channels), "--geotiff", str(tmp_path / "x.tif")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not know where on Earth" in err[0] and "--origin-lonlat" in err[0]
    assert not (tmp_path / "x.tif").exists()
    placed = tmp_path / "placed.npz"
    assert main(["trace", "--city", "flat", "--scenario", str(small_scenario_toml), "--origin-lonlat", "2.35,48.85",
                 "--out", str(placed)]) == 0
    capsys.readouterr()
    assert main(["export", str(placed), "--geotiff", str(tmp_path / "x.tif")]) == 0
    with rasterio.open(tmp_path / "x.tif") as dataset:
        assert dataset.crs.to_string() == "EPSG:32631"


@pytest.mark.parametrize("argv, needle", [
    (["export", "{plan}", "--geojson", "{tmp}/x.geojson"], "give --map MAP"),
    (["export", "{map}"], "give at least one of"),
    (["export", "{map}", "--kml", "{tmp}/x.kml"], "remove --kml"),
    (["export", "{plan}", "--map", "{map}", "--qgc", "{tmp}/x.json"], "--qgc: the file type must be one of .plan"),
    (["export", "{map}", "--geotiff", "{map}"], "--geotiff"),
])
def test_bad_exports(tmp_path, capsys, files, argv, needle):
    channels, plan = files
    argv = [a.replace("{plan}", str(plan)).replace("{map}", str(channels)).replace("{tmp}", str(tmp_path)) for a in argv]
    before = sorted(p.name for p in tmp_path.iterdir())
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_an_imported_insite_map_knows_its_place():
    from raytrace.insite import import_insite

    from .conftest import SHARED

    la = import_insite(SHARED / "data" / "insite" / "jmoraispk__DeepMIMO" / "la_3p5ghz")
    lon, lat = la.lonlat(la.x_m[0], la.y_m[0])
    # DeepMIMO names the export after its bounding box: lat 34.06430723, lon -118.2630866 at the corner
    assert float(lon) == pytest.approx(-118.2630866, abs=2e-5) and float(lat) == pytest.approx(34.06430723, abs=2e-5)


PLAN_FIELD_CASES = [  # (field, bad value, what the error names)
    ("method", 7, "method"), ("method", ["a"], "method"), ("method", "x" * 300, "method"),
    ("metrics", "x", "metrics"), ("metrics", [1], "metrics"), ("metrics", {"handovers": "two"}, "metrics.handovers"),
    ("cost_weights", [1], "cost_weights"), ("cost_weights", {"speed_mps": "fast"}, "cost_weights.speed_mps"),
    ("cost_weights", {"speed_mps": -3}, "cost_weights.speed_mps"), ("cost", "cheap", "cost"),
    ("provenance", 5, "provenance"),
]


@pytest.mark.parametrize("field, value, needle", PLAN_FIELD_CASES,
                         ids=[f"{f}={json.dumps(v)[:20]}" for f, v, _ in PLAN_FIELD_CASES])
def test_a_plan_field_of_the_wrong_type_is_one_line(tmp_path, capsys, files, field, value, needle):
    channels, plan = files
    data = json.loads(plan.read_text())
    data[field] = value
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data))
    for flag, name in (("--geojson", "x.geojson"), ("--kml", "x.kml"), ("--qgc", "x.plan"), ("--waypoints", "x.txt")):
        assert main(["export", str(bad), "--map", str(channels), flag, str(tmp_path / name)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"bad.json: {needle}:" in err[0], err
        assert not (tmp_path / name).exists()


def test_a_plan_through_buildings_of_the_given_map_is_refused(tmp_path, capsys):
    blocked = np.zeros((3, 4), bool)
    blocked[1, 1] = True
    channel_map = placed_map(np.full((1, 3, 4), -70.0), blocked=blocked).save(tmp_path / "m.npz")
    (tmp_path / "p.json").write_text(json.dumps({"method": "x", "path": [[0, 1], [1, 1], [2, 1]]}))
    assert main(["export", str(tmp_path / "p.json"), "--map", str(channel_map), "--geojson", "-"]) == 2
    err = capsys.readouterr().err.strip()
    assert "passes through 1 cells inside buildings of this map (the first [1, 1])" in err


def test_a_mission_above_the_ceiling_says_so(tmp_path, capsys):
    """The paper's 150 m flights: above the 120 m ceiling, said on stderr and in the files."""
    channel_map = placed_map(np.full((1, 3, 4), -70.0), altitude_m=[150.0]).save(tmp_path / "m.npz")
    (tmp_path / "p.json").write_text(json.dumps({"method": "optimal", "path": [[0, 0], [1, 0], [1, 1]]}))
    argv = ["export", str(tmp_path / "p.json"), "--map", str(channel_map), "--qgc", str(tmp_path / "x.plan"),
            "--geojson", str(tmp_path / "x.geojson"), "--kml", str(tmp_path / "x.kml")]
    assert main(argv) == 0
    out, err = capsys.readouterr()
    warnings = [line for line in err.splitlines() if line.startswith("sinroute: warning:")]
    assert len(warnings) == 3 and all("up to 150 m above the ground, above the 120 m ceiling" in w for w in warnings)
    mission = json.loads((tmp_path / "x.plan").read_text())
    assert mission["sinroute"]["exceeds_ceiling"] and mission["sinroute"]["ceiling_m"] == 120.0
    line = next(f for f in json.loads((tmp_path / "x.geojson").read_text())["features"]
                if f["geometry"]["type"] == "LineString")
    assert line["properties"]["ceiling"]["max_altitude_m"] == 150.0
    assert "above the 120 m ceiling" in (tmp_path / "x.kml").read_text()
    assert json.loads(out)["ceiling"]["cells_above_ceiling"] == 3
    assert main([*argv, "--ceiling-m", "150"]) == 0
    assert "warning" not in capsys.readouterr().err
    assert not json.loads((tmp_path / "x.plan").read_text())["sinroute"]["exceeds_ceiling"]


@pytest.mark.parametrize("meta, needle", [
    ({"crs": "EPSG:4326", "origin": [10.4, 43.7]}, "EPSG:4326 is not a projected CRS in metres"),
    ({"crs": "EPSG:32632", "origin": [1e12, 4.8e6]}, "meta.origin"),
    ({"crs": "EPSG:32632", "origin": [6e5, 1e9]}, "meta.origin"),
])
def test_a_map_whose_place_is_not_a_projected_frame_is_refused(tmp_path, capsys, meta, needle):
    path = make_channel_map(np.full((1, 3, 4), -70.0), meta={"source": "test", **meta}).save(tmp_path / "m.npz")
    assert main(["export", str(path), "--geotiff", str(tmp_path / "x.tif")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "x.tif").exists()


def test_layers_closer_than_the_name_rounding_get_names_of_their_own_and_bands_their_units(tmp_path, capsys):
    altitudes = [100.0, 100.0000001, 100.0000002]
    path = placed_map(np.full((1, 3, 2, 2), -70.0), altitude_m=altitudes).save(tmp_path / "m.npz")
    assert main(["export", str(path), "--geotiff", str(tmp_path / "x.tif")]) == 0
    written = json.loads(capsys.readouterr().out)["written"]
    assert len(set(written)) == 3 and all((tmp_path / w).is_file() for w in written)
    with rasterio.open(written[0]) as dataset:
        assert dataset.units == ("dB", "index into the stations tag", "dBm")


def test_a_single_cell_map_exports_with_its_recorded_cell_size(tmp_path, capsys):
    path = make_channel_map(np.full((1, 1, 1), -70.0), meta={"source": "test", "crs": "EPSG:32632",
                                                             "origin": [612000.0, 4841000.0],
                                                             "scenario": {"grid": {"cell_m": 50.0}}})
    path = path.save(tmp_path / "m.npz")
    assert main(["export", str(path), "--geotiff", str(tmp_path / "x.tif")]) == 0
    with rasterio.open(tmp_path / "x.tif") as dataset:
        assert dataset.transform.a == 50.0 and (dataset.width, dataset.height) == (1, 1)
    unknown = make_channel_map(np.full((1, 1, 1), -70.0), meta={"source": "test", "crs": "EPSG:32632",
                                                                "origin": [612000.0, 4841000.0]})
    assert main(["export", str(unknown.save(tmp_path / "u.npz")), "--geotiff", str(tmp_path / "u.tif")]) == 2
    assert "single-cell map" in capsys.readouterr().err
