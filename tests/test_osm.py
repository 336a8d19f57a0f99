"""OpenStreetMap sources, on the real extracts in ../shared/data/osm (tests fail if they are missing)."""

import numpy as np
import pytest

from infra.errors import InputError
from maps.geo import Window, utm_crs_for
from maps.osm import building_height, city_from_osm, parse_length_m

from .conftest import SHARED

OSM = SHARED / "data" / "osm"


@pytest.mark.parametrize(
    "text, metres",
    [("12", 12.0), ("12.5 m", 12.5), ("12,5", 12.5), ("40 ft", 12.192), ("40'", 12.192), ("40'6\"", 12.3444),
     ("~7", 7.0), ("tall", None), (None, None), ("12 m;14", None)],
)
def test_parse_length(text, metres):
    value = parse_length_m(text)
    assert value == (None if metres is None else pytest.approx(metres, abs=1e-4))


@pytest.mark.parametrize(
    "tags, expected",
    [
        ({"building": "yes", "height": "21"}, (21.0, 0.0, "height")),
        ({"building": "yes", "height": "x", "building:height": "9 m"}, (9.0, 0.0, "building:height")),
        ({"building": "yes", "building:levels": "4", "roof:levels": "1"}, (15.0, 0.0, "levels")),
        ({"building": "yes"}, (10.0, 0.0, "default")),
        ({"building:part": "yes", "height": "30", "min_height": "12"}, (30.0, 12.0, "height")),
        ({"building:part": "yes", "building:levels": "6", "building:min_level": "2"}, (18.0, 6.0, "levels")),
    ],
)
def test_height_rule(tags, expected):
    assert building_height(tags, 10.0) == expected


def test_monaco_all_default_heights_in_utm_32n():
    city = city_from_osm(OSM / "monaco.osm.gz")
    assert 950 <= city.num_buildings <= 970  # about 966; a sliver is dropped and counted
    report = city.report["footprints"]
    assert report["height_rule"] == {"default": city.num_buildings}
    assert report["read"] == city.report["areas_read"] == 966
    assert city.crs == "EPSG:32632" and utm_crs_for(*city.report["center_lonlat"]) == "EPSG:32632"
    # origin at the centre: the buildings straddle (0, 0), about 2.5 x 3.1 km
    (x0, y0, _), (x1, y1, _) = city.bounds_m
    assert x0 < 0 < x1 and y0 < 0 < y1
    assert 2000 < x1 - x0 < 3000 and 2700 < y1 - y0 < 3500
    np.testing.assert_allclose(city.building_height_m, 10.0)
    assert np.sum(city.face_building < 0) == 2  # a ground plane


def test_monaco_window_clips_and_keeps_ground_to_window():
    window = Window(center=(7.4246, 43.7384), size_m=400.0)
    city = city_from_osm(OSM / "monaco.osm.gz", window=window)
    np.testing.assert_allclose(city.bounds_m[:, :2], [[-200, -200], [200, 200]], atol=1e-6)
    assert 10 < city.num_buildings < 200
    assert city.report["footprints"]["clipped_at_window"] > 0


def test_helsinki_height_rules_counted():
    city = city_from_osm(OSM / "Helsinki.osm.pbf")
    rules = city.report["footprints"]["height_rule"]
    assert rules["height"] > 0 and rules["levels"] > 0 and rules["default"] > 0
    assert sum(rules.values()) == city.num_buildings
    assert city.report["building_parts"] > 100  # 126 parts in the extract
    assert city.report["outlines_replaced_by_parts"] > 0
    assert city.crs == "EPSG:32635"
    assert city.building_height_m.max() > 30


def test_pisa_roads_only_is_a_clear_error():
    with pytest.raises(InputError, match=r"pisa_map_LoSpiri\.osm: no buildings in window"):
        city_from_osm(OSM / "pisa_map_LoSpiri.osm")
    with pytest.raises(InputError, match="no buildings in window"):
        city_from_osm(OSM / "pisa_map_LoSpiri.osm", window=Window(bbox=(10.39, 43.71, 10.41, 43.725)))


def test_window_without_buildings(tmp_path):
    with pytest.raises(InputError, match="no buildings in window"):
        city_from_osm(OSM / "monaco.osm.gz", window=Window(bbox=(7.0, 43.0, 7.01, 43.01)))


@pytest.mark.parametrize(
    "name, data, needle",
    [
        ("empty.osm", b"", "the file is empty"),
        ("broken.osm", b"<osm version='0.6'><node id='1' lat='1' lon='1'>", "not a readable OSM file"),
        ("fake.osm.pbf", b"this is not a pbf" * 50, "not a readable OSM file"),
    ],
)
def test_bad_files(tmp_path, name, data, needle):
    path = tmp_path / name
    path.write_bytes(data)
    with pytest.raises(InputError, match=needle) as info:
        city_from_osm(path)
    assert str(path) in str(info.value)


def test_utm_zones():
    assert utm_crs_for(10.40, 43.72) == "EPSG:32632"  # Pisa
    assert utm_crs_for(-118.26, 34.06) == "EPSG:32611"  # Los Angeles
    assert utm_crs_for(151.2, -33.9) == "EPSG:32756"  # Sydney, south
    assert utm_crs_for(5.3, 60.4) == "EPSG:32632"  # Bergen: the Norway exception
