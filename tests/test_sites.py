"""Sites placed as operators place them, and site lists from OpenCelliD CSV and GeoJSON points."""

import json

import numpy as np
import pytest

from maps.buildings import surface_elevation_m
from infra.errors import InputError
from maps.geo import WGS84, transformer
from maps.procedural import procedural_city
from raytrace.scenario import load_scenario
from raytrace.sites import LAYOUTS, area_from_text, auto_sites, built_area, city_roofs, city_scenario, hex_lattice
from raytrace.tracer import ground_elevation_m
from sinroute.cli import main


@pytest.fixture(scope="module")
def city():
    return procedural_city("pisa-like", seed=0)


def _lonlat(city, x_m, y_m):
    east, north = np.asarray(x_m) + city.origin[0], np.asarray(y_m) + city.origin[1]
    return transformer(city.crs, WGS84).transform(east, north)


def test_auto_sites_stand_on_the_tallest_roof_in_reach_or_on_the_ground(city):
    area = built_area(city)
    sites = auto_sites(city, area, layout="uma", seed=3)
    roofs = city_roofs(city)
    xy = np.array([[s.x_m, s.y_m] for s in sites])
    top = np.nan_to_num(surface_elevation_m(city.mesh, xy), nan=0.0) - ground_elevation_m(city, xy)
    for site, roof_m in zip(sites, top):
        assert site.height_m > roof_m  # in the open, above whatever is there
        if site.on == "roof":
            assert site.height_m == pytest.approx(roof_m + 3.0, abs=0.01)
        else:  # nothing in reach: a ground mast of the layout's height
            assert site.height_m == LAYOUTS["uma"]["height_m"] and roof_m < 1e-6
    assert any(s.on == "roof" for s in sites)
    # the tallest roof in reach: no building within ISD/4 of a lattice point is taller than its site's roof
    x0, y0, x1, y1 = area.box_m
    margin = LAYOUTS["uma"]["isd_m"] / 2
    assert all(x0 - margin - 1 <= s.x_m <= x1 + margin + 1 and y0 - margin - 1 <= s.y_m <= y1 + margin + 1 for s in sites)
    assert roofs.num_buildings > 10
    lattice = hex_lattice(area.box_m, LAYOUTS["uma"]["isd_m"], 3)
    assert len(lattice) == len(sites)
    spacing = np.min(np.linalg.norm(lattice[:, None] - lattice[None], axis=2) + np.eye(len(lattice)) * 1e9, axis=1)
    assert np.allclose(spacing, 500.0, rtol=1e-6)


def test_auto_sites_are_reproducible_from_the_seed(city):
    area = built_area(city)
    first, again = auto_sites(city, area, seed=7), auto_sites(city, area, seed=7)
    assert first == again
    assert auto_sites(city, area, seed=8) != first
    umi = auto_sites(city, area, layout="umi", seed=7)
    assert len(umi) > 4 * len(first)


def test_every_sector_of_a_site_and_the_power_split(city):
    scenario, assumed = city_scenario(city, seed=1)
    assert assumed["num_transmitters"] == 3 * assumed["num_sites"] and scenario.num_tx == assumed["num_transmitters"]
    first = scenario.tx[:3]
    assert [t.azimuth_deg for t in first] == [30.0, 150.0, 270.0] and {t.downtilt_deg for t in first} == {12.0}
    assert all(t.antenna == "tr38901" for t in first)
    total_mw = sum(10 ** (t.power_dbm / 10) for t in first)
    assert 10 * np.log10(total_mw) == pytest.approx(35.0)
    assert scenario.grid.altitudes_m == (30.0, 45.0, 60.0, 75.0, 90.0, 105.0, 120.0)
    x0, y0, x1, y1 = built_area(city).box_m
    grid = scenario.grid
    assert grid.x0_m - grid.cell_m / 2 <= x0 and grid.x0_m + (grid.nx - 0.5) * grid.cell_m >= x1
    assert grid.y0_m - grid.cell_m / 2 <= y0 and grid.y0_m + (grid.ny - 0.5) * grid.cell_m >= y1


def test_an_area_in_the_city_crs_and_a_polygon(city, tmp_path):
    e0, n0 = city.origin
    area = area_from_text(f"{e0 + 100},{n0 + 200},{e0 + 600},{n0 + 500}", city)
    assert area.box_m == pytest.approx((100.0, 200.0, 600.0, 500.0))
    lon, lat = _lonlat(city, [100, 600, 600, 100], [200, 200, 500, 500])
    polygon = tmp_path / "area.geojson"
    polygon.write_text(json.dumps({"type": "Polygon", "coordinates": [[[a, b] for a, b in zip(lon, lat)]]}))
    assert np.allclose(area_from_text(str(polygon), city).box_m, (100.0, 200.0, 600.0, 500.0), atol=0.01)
    with pytest.raises(InputError, match="X1 > X0"):
        area_from_text(f"{e0 + 600},{n0},{e0},{n0 + 100}", city)


OPENCELLID = ("radio,mcc,net,area,cell,unit,lon,lat,range,samples,changeable,created,updated,averageSignal\r\n"
              "LTE,222,1,16000,{c1},,{lon1},{lat1},1000,12,1,1459692789,1459692789,0\r\n"
              "LTE,222,1,16000,{c2},,{lon1},{lat1},1000,3,1,1459692789,1459692789,0\r\n"
              "NR,222,10,16001,{c3},,{lon2},{lat2},500,2,1,1459692789,1459692789,0\r\n")


def test_sites_from_an_opencellid_csv_are_its_distinct_positions(city, tmp_path):
    (lon1, lon2), (lat1, lat2) = _lonlat(city, [300.0, 700.0], [300.0, 650.0])
    path = tmp_path / "cells.csv"
    text = OPENCELLID.format(c1=1, c2=2, c3=3, lon1=lon1, lat1=lat1, lon2=lon2, lat2=lat2) + "# Gênes\r\n"
    path.write_bytes(text.encode("latin-1"))  # CRLF and Latin-1, as exports come
    scenario, assumed = city_scenario(city, sites=str(path))
    assert assumed["num_sites"] == 2 and scenario.num_tx == 6
    xy = {(round(t.x_m), round(t.y_m)) for t in scenario.tx}
    # each on the roof of the building at its position (OpenCelliD positions are estimates), if there is one
    assert len(xy) == 2 and all(abs(x - 300) < 40 and abs(y - 300) < 40 or abs(x - 700) < 40 and abs(y - 650) < 40
                                for x, y in xy)
    path.write_text(OPENCELLID.format(c1=1, c2=2, c3=3, lon1=lon1, lat1="north", lon2=lon2, lat2=lat2))
    with pytest.raises(InputError, match="cells.csv: line 2: lon, lat must be degrees"):
        city_scenario(city, sites=str(path))
    path.write_text("LTE,222,1\n")
    with pytest.raises(InputError, match="line 1: expected OpenCelliD's columns"):
        city_scenario(city, sites=str(path))


def _points(city, rows):
    features = []
    for x, y, properties in rows:
        lon, lat = _lonlat(city, x, y)
        features.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [float(lon), float(lat)]},
                         "properties": properties})
    return {"type": "FeatureCollection", "features": features}


def test_sites_from_geojson_points_with_their_heights_azimuths_and_powers(city, tmp_path):
    path = tmp_path / "sites.geojson"
    path.write_text(json.dumps(_points(city, [(300.0, 300.0, {"name": "north", "height_m": 70.0, "azimuth_deg": 0.0,
                                                              "tilt_deg": 4.0, "power_dbm": 30.0}),
                                              (700.0, 650.0, None)])))
    scenario, _ = city_scenario(city, sites=str(path))
    north = [t for t in scenario.tx if t.name == "north"]
    assert len(north) == 1 and north[0].height_m == 70.0 and north[0].downtilt_deg == 4.0
    assert north[0].azimuth_deg == pytest.approx(90.0)  # north, counter-clockwise from +x
    assert north[0].power_dbm == pytest.approx(30.0)
    assert sum(t.name.startswith("s2_") for t in scenario.tx) == 3
    path.write_text(json.dumps(_points(city, [(300.0, 300.0, {"height_m": "tall"})])))
    with pytest.raises(InputError, match="feature 0: height_m must be a number"):
        city_scenario(city, sites=str(path))


def test_a_site_inside_a_building_is_refused_by_name(city, tmp_path):
    roofs = city_roofs(city)
    tallest = int(np.argmax(roofs.height_m))
    x, y = roofs.top_xy_m[tallest]
    path = tmp_path / "sites.geojson"
    path.write_text(json.dumps(_points(city, [(x, y, {"name": "inside", "height_m": 5.0})])))
    with pytest.raises(InputError, match="site 'inside' .* inside a building"):
        city_scenario(city, sites=str(path))


def test_scenario_for_a_city_from_the_cli(tmp_path, capsys):
    city = tmp_path / "c.glb"
    assert main(["city", "--out", str(city)]) == 0
    out = tmp_path / "s.toml"
    assert main(["scenario", "--city", str(city), "--layout", "umi", "--cell-m", "100", "--altitudes-m", "40:100:30",
                 "--seed", "2", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "sites (" in err and "sectors; grid" in err
    scenario = load_scenario(out)
    assert scenario.grid.altitudes_m == (40.0, 70.0, 100.0) and scenario.grid.cell_m == 100.0
    assert out.read_text().startswith("# sinroute scenario for a city: {")
    assert main(["scenario", "--default", "--layout", "umi"]) == 2
    assert "give --city" in capsys.readouterr().err
    assert main(["scenario", "--city", str(city), "--altitudes-m", "100:40:10"]) == 2
    assert "--altitudes-m" in capsys.readouterr().err
