"""GeoJSON, Sionna scenes, InSite geometry and the `city --from` command."""

import json

import numpy as np
import pytest

from maps.city import load_city
from infra.errors import InputError
from maps.geojson import city_from_geojson
from maps.insite import city_from_insite
from maps.materials import MATERIALS
from maps.sionna import city_from_sionna_xml
from sinroute.cli import main

from .conftest import SHARED

INSITE = SHARED / "data" / "insite"
LA = INSITE / "jmoraispk__DeepMIMO" / "la_3p5ghz" / "insite"
ROSSLYN = INSITE / "lasseufpa__5gm-rwi-simulation" / "example" / "2018_02_04_insiteproject_ita"


def _square(lon, lat, d):
    return [[[lon, lat], [lon + d, lat], [lon + d, lat + d], [lon, lat + d], [lon, lat]]]


def test_geojson_lonlat(tmp_path):
    features = [
        {"type": "Feature", "properties": {"h": 20}, "geometry": {"type": "Polygon", "coordinates": _square(10.40, 43.72, 0.0002)}},
        {"type": "Feature", "properties": {"h": "12 m"}, "geometry": {"type": "MultiPolygon", "coordinates": [_square(10.401, 43.72, 0.0001)]}},
        {"type": "Feature", "properties": {}, "geometry": {"type": "Polygon", "coordinates": _square(10.402, 43.72, 0.0001)}},
        {"type": "Feature", "properties": {"h": 5}, "geometry": {"type": "Point", "coordinates": [10.4, 43.7]}},
    ]
    path = tmp_path / "b.geojson"
    path.write_text(json.dumps({"type": "FeatureCollection", "features": features}))
    city = city_from_geojson(path, height_property="h")
    assert city.num_buildings == 2 and city.crs == "EPSG:32632"
    assert sorted(city.building_height_m) == [12.0, 20.0]
    assert city.report["skipped"] == {"not_a_polygon": 1, "no_height": 1, "too_large": 0}
    footprint_faces = city.mesh.face_normals[:, 2] > 0.99
    assert footprint_faces.any()


def test_geojson_projected_crs_from_file(tmp_path):
    ring = [[[500000, 4800000], [500030, 4800000], [500030, 4800020], [500000, 4800020], [500000, 4800000]]]
    data = {"type": "FeatureCollection", "crs": {"type": "name", "properties": {"name": "urn:ogc:def:crs:EPSG::32632"}},
            "features": [{"type": "Feature", "properties": {"height": 9}, "geometry": {"type": "Polygon", "coordinates": ring}}]}
    path = tmp_path / "p.geojson"
    path.write_text(json.dumps(data))
    city = city_from_geojson(path)
    assert city.crs == "EPSG:32632"
    np.testing.assert_allclose(city.origin, [500015, 4800010], atol=1e-6)
    buildings = city.face_building >= 0
    vertices = city.mesh.vertices[city.mesh.faces[buildings]].reshape(-1, 3)
    np.testing.assert_allclose(vertices[:, :2].min(axis=0), [-15, -10], atol=1e-6)


def test_geojson_errors(tmp_path):
    bad = tmp_path / "bad.geojson"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        city_from_geojson(bad)
    bad.write_text(json.dumps({"type": "FeatureCollection", "features": []}))
    with pytest.raises(InputError, match="no building footprints"):
        city_from_geojson(bad)
    bad.write_text(json.dumps({"type": "FeatureCollection", "crs": {"properties": {"name": "EPSG:999999"}},
                               "features": []}))
    with pytest.raises(InputError, match="unknown CRS"):
        city_from_geojson(bad)


def test_invalid_footprint_is_repaired_and_counted(tmp_path):
    bowtie = [[[10.40, 43.72], [10.4002, 43.7202], [10.4002, 43.72], [10.40, 43.7202], [10.40, 43.72]]]
    data = {"type": "FeatureCollection",
            "features": [{"type": "Feature", "properties": {"height": 9}, "geometry": {"type": "Polygon", "coordinates": bowtie}}]}
    path = tmp_path / "bowtie.geojson"
    path.write_text(json.dumps(data))
    city = city_from_geojson(path)
    assert city.report["footprints"]["repaired"] == 1 and city.num_buildings == 1


def test_sionna_florence():
    city = city_from_sionna_xml("sionna:florence")
    assert city.report["shapes"] == 2639
    assert 33_000 <= city.num_faces <= 37_000  # about 35,000 triangles
    assert set(city.materials) == {"marble", "metal", "concrete"}
    for name in city.materials:
        material = city.material(name)
        assert material.thickness_m == 0.1  # Sionna's slabs, not half-spaces
        assert material.a == MATERIALS[name].a
    assert city.num_buildings == 1319 and city.building_height_m.max() == pytest.approx(114.5, abs=0.1)


def test_sionna_errors(tmp_path):
    with pytest.raises(InputError, match="no such Sionna scene"):
        city_from_sionna_xml("sionna:atlantis")
    bad = tmp_path / "s.xml"
    bad.write_text("<scene><shape type='ply'>")
    with pytest.raises(InputError, match="broken XML"):
        city_from_sionna_xml(bad)


def test_insite_deepmimo_buildings():
    city = city_from_insite([LA / "buildings.city"])
    assert city.report["faces_per_file"] == {"buildings.city": 678}
    material = city.material("insite_itu_concrete_3_5_ghz")
    assert material.relative_permittivity(3.5e9) == pytest.approx(5.31)
    assert material.conductivity_s_per_m(3.5e9) == pytest.approx(0.08987)
    assert material.thickness_m == pytest.approx(0.3)
    assert city.report["ground_plane_added"] is True
    # the study area of insite.setup: x -130.37..129.83, y -101.00..100.88, z -3..17.5
    buildings = city.face_building >= 0
    vertices = city.mesh.vertices[np.unique(city.mesh.faces[buildings])]
    inside = ((vertices[:, 0] >= -130.4) & (vertices[:, 0] <= 129.9) & (vertices[:, 1] >= -101.0)
              & (vertices[:, 1] <= 100.9))
    assert inside.mean() > 0.95  # a few faces of the export reach past the study area
    assert vertices[:, 2].min() >= -3.0 and vertices[:, 2].max() <= 17.5


def test_insite_deepmimo_with_terrain():
    city = city_from_insite([LA / "buildings.city", LA / "newTerrain.ter"])
    assert city.report["terrain"] is True and city.report["ground_plane_added"] is False
    terrain = city.material("insite_itu_wet_earth_3_5_ghz")
    assert terrain.thickness_m is None  # DielectricHalfspace
    assert terrain.relative_permittivity(3.5e9) == pytest.approx(18.175819)


def test_insite_rosslyn():
    city = city_from_insite([ROSSLYN / "Rosslyn.city", ROSSLYN / "Rosslyn_DTED.ter"])
    assert city.report["faces_per_file"] == {"Rosslyn.city": 445, "Rosslyn_DTED.ter": 95}
    assert city.num_buildings == 29 and city.report["buildings_lifted_onto_terrain"] == 29
    assert city.crs == "EPSG:32618"  # Rosslyn, Virginia
    assert city.building_height_m.max() == pytest.approx(100.95, abs=0.01)


@pytest.mark.parametrize(
    "text, needle",
    [
        ("begin_<city> x\nbegin_<structure_group>\n", "never closed"),
        ("begin_<city> x\nend_<terrain>\n", "end_<terrain> closes <city>"),
        ("begin_<city> x\nbegin_<structure_group>\nbegin_<structure>\nbegin_<face>\nMaterial 3\nnVertices 3\n0 0 0\n1 0 0\n"
         "end_<face>\nend_<structure>\nend_<structure_group>\nend_<city>\n", "nVertices 3 but 2 vertex lines"),
        ("", "the file is empty"),
    ],
)
def test_insite_bad_files(tmp_path, text, needle):
    path = tmp_path / "bad.city"
    path.write_text(text)
    with pytest.raises(InputError, match=needle) as info:
        city_from_insite([path])
    assert str(path) in str(info.value)


def test_city_from_cli_glb_round_trip(tmp_path, capsys):
    out = tmp_path / "rosslyn.glb"
    code = main(["city", "--from", str(ROSSLYN / "Rosslyn.city"), "--from", str(ROSSLYN / "Rosslyn_DTED.ter"),
                 "--out", str(out)])
    assert code == 0
    printed = json.loads(capsys.readouterr().out)
    back = load_city(out)
    assert back.num_faces == printed["num_faces"]
    assert back.custom_materials.keys() == {"insite_itu_concrete_28_ghz", "insite_itu_concrete_60_ghz"}
    assert back.material("insite_itu_concrete_60_ghz").conductivity_s_per_m(60e9) == pytest.approx(0.8967)
    assert back.crs == "EPSG:32618"
    code = main(["info", str(out)])
    info = json.loads(capsys.readouterr().out)
    assert info["report"]["source"] == "insite"


def test_city_from_cli_errors(tmp_path, capsys):
    out = tmp_path / "x.glb"
    code = main(["city", "--from", str(SHARED / "data" / "osm" / "pisa_map_LoSpiri.osm"), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "no buildings in window" in err[0]
    assert not out.exists()
    code = main(["city", "--from", str(ROSSLYN / "Rosslyn.city"), "--from", str(SHARED / "data/osm/monaco.osm.gz"),
                 "--out", str(out)])
    assert code == 2 and "InSite" in capsys.readouterr().err


def test_a_real_city_traces_and_keeps_its_place_on_earth():
    from maps.geo import Window
    from maps.osm import city_from_osm
    from raytrace.scenario import Grid, Scenario, Transmitter
    from raytrace.tracer import trace

    city = city_from_osm(SHARED / "data" / "osm" / "monaco.osm.gz", window=Window(center=(7.4246, 43.7384), size_m=600))
    scenario = Scenario(grid=Grid(x0_m=-250, y0_m=-250, nx=11, ny=11, cell_m=50, altitude_m=20),
                        tx=(Transmitter("a", -100.0, 0.0, 5.0), Transmitter("b", 150.0, 100.0, 12.0)))
    channel_map = trace(city, scenario, progress=False)
    assert channel_map.meta["crs"] == "EPSG:32632" and channel_map.meta["origin"] == list(city.origin)
    # 10 m buildings between 5 and 12 m stations and 20 m receivers block some links, not all
    blocked = np.isneginf(channel_map.rx_power_dbm)
    assert 0 < blocked.mean() < 1


def test_the_utm_zones_known_without_pyproj_are_the_ones_pyproj_knows():
    """check_crs answers the WGS 84 UTM zones (EPSG:32601-32660, 32701-32760) without importing
    pyproj (sinroute info of a city stays light); pyproj agrees on every one, and the codes
    around them still go to pyproj."""

    import pyproj

    from maps.geo import _WGS84_UTM, check_crs

    for code in list(range(32601, 32661)) + list(range(32701, 32761)):
        crs = f"EPSG:{code}"
        assert _WGS84_UTM.fullmatch(crs) and check_crs(crs) == crs
        assert "UTM zone" in pyproj.CRS.from_user_input(crs).name
    for outside in ("EPSG:32600", "EPSG:32661", "EPSG:32700", "EPSG:32761", "EPSG:326010"):
        assert not _WGS84_UTM.fullmatch(outside)
    assert check_crs("EPSG:4326") == "EPSG:4326"


def test_row_groups_are_numpys_unique_rows():
    from hypothesis import given, settings
    from hypothesis import strategies as st
    from hypothesis.extra.numpy import arrays

    from maps.city import row_groups

    @settings(max_examples=200, deadline=None)
    @given(st.integers(0, 60).flatmap(lambda n: st.integers(1, 9).flatmap(
        lambda k: arrays(np.int64, (n, k), elements=st.integers(-3, 3)))))
    def check(keys):
        first, inverse = row_groups(keys)
        if len(keys) == 0:
            assert len(first) == len(inverse) == 0
            return
        _, expected_first, expected_inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
        assert np.array_equal(first, expected_first) and np.array_equal(inverse, expected_inverse.ravel())

    check()
