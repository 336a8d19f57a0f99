"""Bad city inputs: every reader gives one InputError naming the file (and the key, line or value),
or repairs the input and counts it in the City's report."""

import codecs
import json
import math
import struct
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import trimesh

from maps.buildings import ground_plane
from maps.city import City, city_from_parts, load_city
from infra.errors import InputError
from maps.geojson import city_from_geojson
from maps.insite import city_from_insite, parse_keyword_file
from maps.materials import fixed_material
from maps.osm import building_height, city_from_osm, parse_length_m
from maps.sionna import city_from_sionna_xml

from .conftest import SHARED

LA = SHARED / "data" / "insite" / "jmoraispk__DeepMIMO" / "la_3p5ghz" / "insite"


# ---- files to spoil -------------------------------------------------------------------------


def _city() -> City:
    """A 20 m box (a custom slab material) on a ground plane: 12 vertices, 14 faces."""
    box = trimesh.creation.box([10.0, 10.0, 20.0])
    box.apply_translation([0.0, 0.0, 10.0])
    wall = fixed_material("wall", 5.0, 0.1, thickness_m=0.2)
    return city_from_parts([(box, "wall", 0), (ground_plane(-50, -50, 50, 50), "concrete", -1)], [20.0],
                           custom_materials={"wall": wall}, name="small")


def _saved(tmp_path: Path, suffix: str) -> Path:
    return _city().save(tmp_path / f"city{suffix}")


def _obj(tmp_path, edit) -> Path:
    """sinroute's OBJ of :func:`_city` with its lines passed through ``edit``."""
    path = _saved(tmp_path, ".obj")
    path.write_text("\n".join(edit(path.read_text().splitlines())) + "\n")
    return path


def _replace_line(prefix: str, new: str):
    """An OBJ edit: the first line starting with ``prefix`` becomes ``new``."""

    def edit(lines):
        index = next(i for i, line in enumerate(lines) if line.startswith(prefix))
        return lines[:index] + [new] + lines[index + 1:]

    return edit


def _cut(path: Path, num_bytes: int) -> Path:
    """``path`` without its last ``num_bytes`` bytes."""
    path.write_bytes(path.read_bytes()[:-num_bytes])
    return path


def _ply(tmp_path, edit) -> Path:
    """sinroute's PLY of :func:`_city` with (header, body) passed through ``edit``."""
    path = _saved(tmp_path, ".ply")
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    path.write_bytes(b"".join(edit(data[:end], bytearray(data[end:]))))
    return path


def _ply_patch(offset: int, fmt: str, value):
    """A PLY edit: ``struct.pack(fmt, value)`` written into the body at ``offset``."""

    def edit(header, body):
        body[offset:offset + struct.calcsize(fmt)] = struct.pack(fmt, value)
        return header, body

    return edit


VERTICES_BYTES = 12 * 24  # 12 vertices of three doubles; each face record is 21 bytes


def _glb(tmp_path, extras, geometry=None) -> Path:
    """A GLB of one ``concrete`` box (or ``geometry``) whose ``sinroute_city`` extras are ``extras``
    (a dict is written as JSON text, as sinroute does; a str as it is)."""
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.creation.box([10.0, 10.0, 20.0]) if geometry is None else geometry,
                       geom_name="concrete", node_name="concrete")
    scene.metadata["sinroute_city"] = extras if isinstance(extras, str) else json.dumps(extras)
    path = tmp_path / "city.glb"
    path.write_bytes(scene.export(file_type="glb"))
    return path


GOOD_EXTRAS = {"version": 1, "building_height_m": [20.0], "face_building": {"concrete": [[0, 12]]}}


def _text(name: str, text: str):
    def write(tmp_path):
        path = tmp_path / name
        path.write_text(text)
        return path

    return write


def _foreign_ply(body: str):
    return _text("foreign.ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                 "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n" + body)


MESH_CASES = {
    # sinroute's OBJ
    "obj cut at a line end": (lambda p: _obj(p, lambda lines: lines[:-3]),
                              r"truncated or edited: .* says 12 vertices and 14 faces, the file holds 12 vertices and 11"),
    "obj cut in a line": (lambda p: _cut(_saved(p, ".obj"), 4), r"truncated: line \d+ ends without a newline"),
    "obj nan vertex": (lambda p: _obj(p, _replace_line("v ", "v nan 0 0")),
                       r"line 2: vertex coordinates must be finite numbers \[m\], got 'v nan 0 0'"),
    "obj inf vertex": (lambda p: _obj(p, _replace_line("v ", "v 0 -inf 0")), r"line 2: vertex coordinates must be finite"),
    "obj face index out of range": (lambda p: _obj(p, _replace_line("f ", "f 1 2 99 # b-1")),
                                    r"line \d+: face vertex indices must be 1 to 12 .*got \[1, 2, 99\]"),
    "obj unknown material": (lambda p: _obj(p, _replace_line("usemtl concrete", "usemtl unobtainium")),
                             (r"unknown material 'unobtainium': neither one of the city's custom_materials \(wall\) "
                              r"nor a known material \(brick, .*concrete")),
    "obj face before usemtl": (lambda p: _obj(p, lambda lines: [lines[0], "v 0 0 0", "v 1 0 0", "v 0 1 0",
                                                               "f 1 2 3 # b-1"]),
                               r"line 5: a face before any 'usemtl' line"),
    "obj two-index face": (lambda p: _obj(p, _replace_line("f ", "f 1 2 # b-1")), r"a face is 'f a b c # b<building>'"),
    "obj broken header json": (lambda p: _obj(p, lambda lines: ["# sinroute-city {oops"] + lines[1:]),
                               r"the '# sinroute-city' header line is not valid JSON"),
    "obj building past the heights": (lambda p: _obj(p, _replace_line("f ", "f 1 2 3 # b7")),
                                      r"faces name buildings -1 to 7; allowed: -1 \(ground\) to 0"),
    "obj no faces": (lambda p: city_from_parts([], []).save(p / "empty.obj"), r"holds no triangle faces"),
    # OBJ of another tool
    "foreign obj nan vertex": (_text("f.obj", "v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n"),
                               r"line 3: a vertex must be 'v x y z' with finite numbers, got 'v nan 1 0'"),
    "foreign obj index past the vertices": (_text("f.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n"),
                                            r"line 4: face vertex index 9 is past the 3 vertices"),
    "foreign obj index zero": (_text("f.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n"),
                               r"line 4: face vertex indices must be 1 to N or -1 to -3"),
    "foreign obj cut face": (_text("f.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2"),
                             r"line 5: a face must be 'f' and at least 3 vertex indices"),
    "foreign obj no faces": (_text("f.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n"), r"holds no triangle faces"),
    "foreign obj degenerate": (_text("f.obj", "v 0 0 0\nv 0 0 0\nv 0 0 0\nf 1 2 3\n"), r"no triangle of the 1 has an area"),
    # sinroute's PLY
    "ply cut": (lambda p: _ply(p, lambda h, b: (h, b[:-10])),
                r"truncated: the header's 12 vertices and 14 faces take 582 bytes, the file has 572"),
    "ply counts edited": (lambda p: _ply(p, lambda h, b: (h.replace(b'"num_faces": 14', b'"num_faces": 15'), b)),
                          r"truncated or edited: .* says 12 vertices and 15 faces, the file holds 12 vertices and 14"),
    "ply nan vertex": (lambda p: _ply(p, _ply_patch(8, "<d", math.nan)), r"1 vertices are not finite or lie beyond \+-1e\+07 m \(vertex 0"),
    "ply face index out of range": (lambda p: _ply(p, _ply_patch(VERTICES_BYTES + 1, "<i", 99)),
                                    r"faces use vertex indices 0 to 99, but the mesh has 12 vertices"),
    "ply unknown material": (lambda p: _ply(p, lambda h, b: (h.replace(b"material 0 concrete", b"material 0 unobt"), b)),
                             r"unknown material 'unobt'"),
    "ply version 99": (lambda p: _ply(p, lambda h, b: (h.replace(b'"version": 1', b'"version": 99'), b)),
                       r"city format version 99 is not supported"),
    "ply heights not numbers": (lambda p: _ply(p, lambda h, b: (h.replace(b"[20.0]", b'["tall"]'), b)),
                                r"building_height_m: entry 0 must be a finite number >= 0 \[m\], got 'tall'"),
    "ply other layout": (lambda p: _ply(p, lambda h, b: (h.replace(b"property double z", b"property float z"), b)),
                         r"not the layout sinroute writes"),
    "ply no faces": (lambda p: city_from_parts([], []).save(p / "empty.ply"), r"holds no triangle faces"),
    # PLY of another tool
    "foreign ply nan vertex": (_foreign_ply("0 0 0\n1 0 0\nnan 1 0\n3 0 1 2\n"), r"vertices are not finite"),
    "foreign ply index past the vertices": (_foreign_ply("0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n"),
                                            r"faces use vertex indices 0 to 7, but the mesh has 3 vertices"),
    # GLB extras
    "glb version 99": (lambda p: _glb(p, {**GOOD_EXTRAS, "version": 99}), r"city format version 99 is not supported"),
    "glb unknown crs": (lambda p: _glb(p, {**GOOD_EXTRAS, "crs": "EPSG:999999"}),
                        r"crs: must be null or a CRS pyproj knows .*got 'EPSG:999999'"),
    "glb broken json": (lambda p: _glb(p, '{"version": 1,'), r"the sinroute_city entry of the extras is not valid JSON"),
    "glb json list": (lambda p: _glb(p, "[1, 2]"), r"the sinroute_city entry of the extras must be a JSON object, got list"),
    "glb json number": (lambda p: _glb(p, "5"), r"must be a JSON object, got int 5"),
    "glb missing heights": (lambda p: _glb(p, {"version": 1, "face_building": {"concrete": [[0, 12]]}}),
                            r"building_height_m: must be a list of finite numbers >= 0 \[m\], got None"),
    "glb heights not numbers": (lambda p: _glb(p, {**GOOD_EXTRAS, "building_height_m": [1.0, "x"]}),
                                r"building_height_m: entry 1 must be a finite number"),
    "glb origin one number": (lambda p: _glb(p, {**GOOD_EXTRAS, "origin": [1.0]}),
                              r"origin: must be null or two finite numbers \[m\], got \[1.0\]"),
    "glb runs malformed": (lambda p: _glb(p, {**GOOD_EXTRAS, "face_building": {"concrete": [[0]]}}),
                           r"face_building: runs of 'concrete' must be \[\[building >= -1, count >= 0\], ...\]"),
    "glb runs not an object": (lambda p: _glb(p, {**GOOD_EXTRAS, "face_building": [1]}),
                               r"face_building: must be an object of material"),
    "glb runs count other faces": (lambda p: _glb(p, {**GOOD_EXTRAS, "face_building": {"concrete": [[0, 5]]}}),
                                   r"the runs of 'concrete' count 5 faces, its mesh has 12"),
    "glb custom material malformed": (lambda p: _glb(p, {**GOOD_EXTRAS, "custom_materials": {"x": {"name": "x"}}}),
                                      r"custom_materials.x: a material has the fields .* missing: a, b, c, d"),
    "glb custom material nan": (
        lambda p: _glb(p, {**GOOD_EXTRAS, "custom_materials": {"x": {"name": "x", "a": float("nan"), "b": 0, "c": 0,
                                                                      "d": 0, "f_min_ghz": 0, "f_max_ghz": None}}}),
        r"custom_materials.x: a must be a finite number > 0, got nan"),
    "glb unknown material": (lambda p: _glb_renamed(p, "unobtainium"), r"unknown material 'unobtainium'"),
    "glb no faces": (lambda p: _glb(p, {**GOOD_EXTRAS, "face_building": {}},
                                    geometry=trimesh.PointCloud([[0, 0, 0], [1, 0, 0], [0, 1, 0]])),
                     r"holds no triangle faces"),
}


def _glb_renamed(tmp_path, material: str) -> Path:
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.creation.box([10.0, 10.0, 20.0]), geom_name=material, node_name=material)
    scene.metadata["sinroute_city"] = json.dumps({**GOOD_EXTRAS, "face_building": {material: [[0, 12]]}})
    path = tmp_path / "city.glb"
    path.write_bytes(scene.export(file_type="glb"))
    return path


@pytest.mark.parametrize("case", list(MESH_CASES))
def test_bad_mesh_file(tmp_path, case):
    make, needle = MESH_CASES[case]
    path = make(tmp_path)
    with pytest.raises(InputError, match=needle) as info:
        load_city(path)
    assert str(info.value).startswith(f"{path}: ")


@pytest.mark.parametrize("suffix", [".obj", ".ply"])
def test_files_without_counts_still_load(tmp_path, suffix):
    path = _saved(tmp_path, suffix)
    data = path.read_bytes().replace(b'"num_faces": 14, "num_vertices": 12, ', b"")
    assert data != path.read_bytes()
    path.write_bytes(data)
    city = load_city(path)
    assert city.num_faces == 14 and city.material("wall").thickness_m == 0.2


def test_round_trip_keeps_counts_and_custom_materials(tmp_path):
    for suffix in (".glb", ".ply", ".obj"):
        back = load_city(_saved(tmp_path, suffix))
        assert back.num_faces == 14 and back.num_buildings == 1, suffix
        assert back.material("wall") == _city().material("wall"), suffix


def test_glb_extras_as_an_object_load(tmp_path):
    path = _glb(tmp_path, GOOD_EXTRAS)
    assert load_city(path).num_buildings == 1


def test_city_refuses_non_finite_vertices():
    box = trimesh.creation.box()
    box.vertices[3] = [np.inf, 0.0, 0.0]
    with pytest.raises(ValueError, match=r"1 vertices are not finite or lie beyond \+-1e\+07 m \(vertex 3 is \[inf, 0.0, 0.0\]\)"):
        city_from_parts([(box, "concrete", 0)], [1.0])


def test_unreadable_file(tmp_path, monkeypatch):
    path = _saved(tmp_path, ".obj")

    def refuse(self, *args, **kwargs):
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(Path, "open", refuse)  # chmod 000 does not stop root, who runs the tests here
    with pytest.raises(InputError, match=r"cannot read the file \(Permission denied\)") as info:
        load_city(path)
    assert str(path) in str(info.value)
    with pytest.raises(InputError, match=r"is a folder, not a file"):
        load_city(tmp_path)


# ---- OpenStreetMap ----------------------------------------------------------------------------

D = 0.0002  # about 20 m of latitude


def _osm_xml(buildings: list[tuple[list[tuple], dict]]) -> bytes:
    """An OSM XML file of closed ways over the given (lon, lat) corners, with the given tags."""
    nodes, ways = [], []
    for way_index, (corners, tags) in enumerate(buildings):
        refs = []
        for lon, lat in corners:
            refs.append(len(nodes) + 1)
            nodes.append(f"<node id='{refs[-1]}' version='1' lat='{lat}' lon='{lon}'/>")
        ways.append(f"<way id='{100 + way_index}' version='1'>" + "".join(f"<nd ref='{r}'/>" for r in refs + refs[:1])
                    + "".join(f"<tag k='{k}' v='{v}'/>" for k, v in tags.items()) + "</way>")
    return ("<?xml version='1.0' encoding='UTF-8'?>\n<osm version='0.6'>\n" + "\n".join(nodes + ways)
            + "\n</osm>\n").encode()


def _square(lon: float, lat: float = 43.72) -> list[tuple]:
    return [(lon, lat), (lon + D, lat), (lon + D, lat + D), (lon, lat + D)]


def _with_corner(corners, index, lonlat):
    return corners[:index] + [lonlat] + corners[index + 1:]


@pytest.mark.parametrize(
    "corner",
    [(10.4002, 943), (10.4002, "nan"), (10.4002, "NaN"), (500, 43.72), (10.4002, 95), (10.4002, "1e400"), ("", 43.72)],
)
def test_osm_nodes_outside_lonlat_drop_their_building(tmp_path, corner):
    path = tmp_path / "bad.osm"
    path.write_bytes(_osm_xml([(_with_corner(_square(10.4), 2, corner), {"building": "yes"})]))
    with pytest.raises(InputError, match=r"no buildings left: 1 dropped, 1 with nodes outside lon -180..180 / "
                                         r"lat -90..90 \(or not numbers\)") as info:
        city_from_osm(path)
    assert str(info.value).startswith(f"{path}: ")


def test_osm_bad_nodes_and_heights_are_counted_and_the_rest_loads(tmp_path):
    path = tmp_path / "mixed.osm"
    path.write_bytes(_osm_xml([
        (_square(10.400), {"building": "yes", "height": "12"}),
        (_with_corner(_square(10.401), 1, (10.4012, "nan")), {"building": "yes"}),
        (_square(10.402), {"building": "yes", "height": "1e400", "building:levels": "1e308"}),
        (_square(10.403), {"building": "yes", "height": "nan", "building:height": "25", "min_height": "1e9"}),
        (_square(10.404), {"building": "yes", "height": "9" * 400, "building:levels": "inf", "roof:levels": "2"}),
    ]))
    city = city_from_osm(path)
    assert sorted(city.building_height_m) == [10.0, 10.0, 12.0, 25.0]
    assert city.report["dropped_nodes_outside_lonlat_range"] == 1
    assert city.report["height_tags_ignored"] == {"building:levels": 2, "height": 3, "min_height": 1}
    assert city.report["footprints"]["height_rule"] == {"building:height": 1, "default": 2, "height": 1}
    assert city.bounds_m[1, 2] == 25.0


def test_osm_bow_tie_way_is_built_from_its_nodes_and_repaired(tmp_path):
    bow_tie = [(10.4, 43.72), (10.4 + D, 43.72), (10.4, 43.72 + D), (10.4 + D, 43.72 + D)]
    path = tmp_path / "bowtie.osm"
    path.write_bytes(_osm_xml([(bow_tie, {"building": "yes", "height": "15"})]))
    city = city_from_osm(path)
    assert city.num_buildings == 1 and city.building_height_m[0] == 15.0
    assert city.report["rings_built_from_way_nodes"] == 1 and city.report["footprints"]["repaired"] == 1
    roof = city.face_building == 0
    assert np.isclose(city.mesh.area_faces[roof & (city.mesh.face_normals[:, 2] > 0.99)].sum(), 0.5 * (D * 111e3) ** 2
                      * math.cos(math.radians(43.72)), rtol=0.05)  # two triangles: half the square


def test_osm_ways_that_cannot_be_repaired(tmp_path):
    line = [(10.4, 43.72), (10.4 + D, 43.72), (10.4 + 2 * D, 43.72)]
    path = tmp_path / "line.osm"
    path.write_bytes(_osm_xml([(line, {"building": "yes"})]))
    with pytest.raises(InputError, match=r"line.osm: no buildings left: all 1 footprints were dropped \(1 invalid "
                                         r"beyond repair or under 1 m\^2\)"):
        city_from_osm(path)


@pytest.mark.parametrize("tags", [{"height": "5000"}, {"height": "inf"}, {"building:levels": "1e308"},
                                  {"building:height": "nan"}, {"height": "-3"}])
def test_implausible_height_tags_fall_to_the_default(tags):
    ignored = Counter()
    assert building_height({"building": "yes", **tags}, 10.0, ignored) == (10.0, 0.0, "default")
    assert sum(ignored.values()) == 1


def test_parse_length_refuses_what_is_not_finite():
    assert parse_length_m("9" * 400) is None


@pytest.mark.parametrize("value", [math.inf, math.nan, 0.0, 5000.0])
def test_osm_default_height_checked(value):
    with pytest.raises(InputError, match=r"--default-height-m: must be a number of metres above 0 and at most 1000"):
        city_from_osm(SHARED / "data" / "osm" / "monaco.osm.gz", default_height_m=value)


def test_osm_real_extract_counts_ways_cut_at_its_edge():
    city = city_from_osm(SHARED / "data" / "osm" / "Helsinki.osm.pbf")
    assert city.report["dropped_missing_nodes"] == 54  # closed ways whose nodes the extract lacks
    assert "rings_built_from_way_nodes" not in city.report and "height_tags_ignored" not in city.report


# ---- GeoJSON ----------------------------------------------------------------------------------


def _ring(lon=10.40, lat=43.72, d=0.0002):
    return [[[lon, lat], [lon + d, lat], [lon + d, lat + d], [lon, lat + d], [lon, lat]]]


def _feature(height=20, coordinates=None, **extra):
    return {"type": "Feature", "properties": {"height": height},
            "geometry": {"type": "Polygon", "coordinates": coordinates or _ring()}, **extra}


def _collection(features, **extra):
    return {"type": "FeatureCollection", "features": features, **extra}


GEOJSON_CASES = {
    "features a number": (_collection(5), r"features: must be a list of Feature objects, got 5"),
    "feature a number": (_collection([5]), r"features: feature 0 must be a Feature object, got 5"),
    "feature a list": (_collection([_feature(), []]), r"features: feature 1 must be a Feature object, got \[\]"),
    "geometry a string": (_collection([{"type": "Feature", "properties": {}, "geometry": "POLYGON ((0 0, 1 0, 1 1))"}]),
                          r"feature 0: 'geometry' must be an object or null, got 'POLYGON"),
    "properties a list": (_collection([{**_feature(), "properties": [1]}]),
                          r"feature 0: 'properties' must be an object or null, got \[1\]"),
    "geometry without coordinates": (_collection([{"type": "Feature", "properties": {},
                                                   "geometry": {"type": "Polygon"}}]), r"feature 0: bad geometry"),
    "nan coordinate": (_collection([_feature(coordinates=[[[10.4, 43.72], [float("nan"), 43.72], [10.4, 43.73],
                                                           [10.4, 43.72]]])]),
                       r"feature 0: coordinates must be finite lon -180..180, lat -90..90, got \[nan, 43.72\]"),
    "inf coordinate": (_collection([_feature(), _feature(coordinates=[[[10.4, 43.72], [10.5, float("inf")],
                                                                       [10.4, 43.73], [10.4, 43.72]]])]),
                       r"feature 1: coordinates must be finite"),
    "longitude 500": (_collection([_feature(coordinates=_ring(lon=500))]),
                      r"feature 0: coordinates must be finite lon -180..180, lat -90..90, got \[500"),
    "projected infinity": (_collection([_feature(coordinates=[[[0, 0], [1, 0], [1, float("inf")], [0, 0]]])],
                                       crs={"type": "name", "properties": {"name": "EPSG:32632"}}),
                           r"feature 0: coordinates must be finite numbers, got \[1.0, inf\]"),
    "crs a string": (_collection([_feature()], crs="EPSG:32632"),
                     r"""crs: must be null or \{"type": "name", "properties": \{"name": "EPSG:32632"\}\}, got 'EPSG:32632'"""),
    "crs properties a string": (_collection([_feature()], crs={"type": "name", "properties": "EPSG:32632"}),
                                r"crs: must be null or"),
    "crs name a number": (_collection([_feature()], crs={"type": "name", "properties": {"name": 4326}}),
                          r"crs: must be null or"),
    "unknown crs": (_collection([_feature()], crs={"type": "name", "properties": {"name": "EPSG:999999"}}),
                    r"crs: unknown CRS 'EPSG:999999'"),
    "every height unusable": (_collection([_feature(math.nan), _feature(-5), _feature(1e308)]),
                              r"no building footprints with a 'height' height"),
}


@pytest.mark.parametrize("case", list(GEOJSON_CASES))
def test_bad_geojson(tmp_path, case):
    data, needle = GEOJSON_CASES[case]
    path = tmp_path / "bad.geojson"
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match=needle) as info:
        city_from_geojson(path)
    assert str(info.value).startswith(f"{path}: ")


def test_geojson_unusable_heights_are_counted(tmp_path):
    heights = [20, math.nan, math.inf, 1e308, -5, 10 ** 400, "1e400", True]
    path = tmp_path / "h.geojson"
    path.write_text(json.dumps(_collection([_feature(h, coordinates=_ring(lon=10.40 + 0.001 * i))
                                            for i, h in enumerate(heights)])))
    city = city_from_geojson(path)
    assert city.num_buildings == 1 and city.building_height_m[0] == 20
    assert city.report["skipped"] == {"not_a_polygon": 0, "no_height": 7, "too_large": 0}
    assert city.report["heights_unusable"] == 7
    city = city_from_geojson(path, default_height_m=10.0)
    assert sorted(city.building_height_m) == [10.0] * 7 + [20.0]


def test_geojson_footprint_around_the_globe_is_skipped(tmp_path):
    globe = [[[-170, -80], [170, -80], [170, 80], [-170, 80], [-170, -80]]]
    path = tmp_path / "g.geojson"
    path.write_text(json.dumps(_collection([_feature(20, coordinates=_ring()), _feature(20, coordinates=globe)])))
    city = city_from_geojson(path)
    assert city.num_buildings == 1 and city.report["skipped"]["too_large"] == 1
    path.write_text(json.dumps(_collection([_feature(20, coordinates=globe)])))
    with pytest.raises(InputError, match="every footprint spans more than 5000 m"):
        city_from_geojson(path)
    with pytest.raises(InputError, match=r"--default-height-m: must be a number of metres above 0"):
        city_from_geojson(path, default_height_m=math.inf)


# ---- Wireless InSite --------------------------------------------------------------------------


def _insite_city(permittivity="5.0", conductivity="0.1", thickness="0.3", vertex="0 0 10", latitude="0.0",
                 n_vertices="3") -> str:
    return f"""Format type:keyword version: 1.1.0
begin_<city> test
begin_<reference>
cartesian
longitude 0.0
latitude {latitude}
end_<reference>
begin_<Material> Concrete
Material 1
LayeredDielectric
begin_<DielectricLayer>
conductivity {conductivity}
permittivity {permittivity}
roughness 0.0
thickness {thickness}
end_<DielectricLayer>
end_<Material>
begin_<structure_group>
begin_<structure>
begin_<sub_structure>
begin_<face>
Material 1
nVertices {n_vertices}
0 0 0
10 0 0
{vertex}
end_<face>
end_<sub_structure>
end_<structure>
end_<structure_group>
end_<city>
"""


INSITE_CASES = {
    "nan vertex": (_insite_city(vertex="nan 0 10"), r"line 26: a vertex must be x y z, finite numbers within \+-1e\+07 m, got 'nan 0 10'"),
    "huge vertex": (_insite_city(vertex="1e300 0 10"), r"line 26: a vertex must be x y z, finite numbers within \+-1e\+07 m"),
    "inf vertex": (_insite_city(vertex="0 inf 10"), r"line 26: a vertex must be x y z, finite numbers"),
    "short vertex": (_insite_city(vertex="0 10"), r"line 26: a vertex must be x y z"),
    "permittivity nan": (_insite_city(permittivity="nan"), r"line 13: permittivity must be a finite number >= 1, got 'nan'"),
    "permittivity below 1": (_insite_city(permittivity="0.5"), r"line 13: permittivity must be a finite number >= 1"),
    "conductivity negative": (_insite_city(conductivity="-1"),
                              r"line 12: conductivity must be a finite number >= 0 \[S/m\], got '-1'"),
    "conductivity text": (_insite_city(conductivity="high"), r"line 12: conductivity must be a finite number"),
    "thickness inf": (_insite_city(thickness="inf"), r"line 15: thickness must be a finite number >= 0 \[m\], got 'inf'"),
    "latitude 943": (_insite_city(latitude="943"), r"line 6: latitude must be a finite number from -90 to 90"),
    "two vertices": (_insite_city(n_vertices="2"), r"line 21: face has nVertices 2; a face needs at least 3"),
}


@pytest.mark.parametrize("case", list(INSITE_CASES))
def test_bad_insite_file(tmp_path, case):
    text, needle = INSITE_CASES[case]
    path = tmp_path / "bad.city"
    path.write_text(text)
    with pytest.raises(InputError, match=needle) as info:
        city_from_insite([path])
    assert str(info.value).startswith(f"{path}: ")


@pytest.mark.parametrize("encoding, bom", [("utf-8", codecs.BOM_UTF8), ("utf-16-le", codecs.BOM_UTF16_LE),
                                           ("utf-16-be", codecs.BOM_UTF16_BE)])
def test_insite_byte_order_marks(tmp_path, encoding, bom):
    path = tmp_path / "bom.city"
    path.write_bytes(bom + _insite_city().replace("begin_<city> test", "begin_<city> tést").encode(encoding))
    city = city_from_insite([path])
    assert city.num_buildings == 1 and city.material("insite_concrete").relative_permittivity(3e9) == 5.0
    txrx = tmp_path / "bom.txrx"
    txrx.write_bytes(bom + "begin_<points> rx\nproject_id 1\nend_<points>\n".encode(encoding))
    assert [b.tag for b in parse_keyword_file(txrx).children] == ["points"]


def test_insite_real_file_with_a_byte_order_mark(tmp_path):
    path = tmp_path / "buildings.city"
    path.write_bytes(codecs.BOM_UTF8 + (LA / "buildings.city").read_bytes())
    assert city_from_insite([path]).report["faces_per_file"] == {"buildings.city": 678}


def test_insite_unreadable_file(tmp_path, monkeypatch):
    path = tmp_path / "a.city"
    path.write_text(_insite_city())
    monkeypatch.setattr("infra.fileio.os.access", lambda *args: False)
    with pytest.raises(InputError, match=r"a.city: cannot read the file \(permission denied\)"):
        city_from_insite([path])


# ---- Sionna / Mitsuba XML -----------------------------------------------------------------------


ITU_CONCRETE = '<string name="type" value="concrete"/>'


def _sionna_scene(tmp_path, bsdf_values=ITU_CONCRETE, kind="itu-radio-material",
                  shapes='<shape type="ply" id="mesh-a"><string name="filename" value="meshes/a.ply"/>'
                         '<ref id="mat"/></shape>', mesh: bytes | None = None) -> Path:
    (tmp_path / "meshes").mkdir(exist_ok=True)
    if mesh is None:
        box = trimesh.creation.box([10.0, 10.0, 20.0])
        mesh = box.export(file_type="ply")
    if mesh != b"missing":
        (tmp_path / "meshes" / "a.ply").write_bytes(mesh)
    path = tmp_path / "scene.xml"
    path.write_text(f'<scene version="2.1.0"><bsdf type="{kind}" id="mat">{bsdf_values}</bsdf>{shapes}</scene>')
    return path


def _radio(permittivity_name, permittivity, conductivity_name, conductivity) -> dict:
    """_sionna_scene arguments of a radio-material with the given values."""
    return {"kind": "radio-material",
            "bsdf_values": f'<float name="{permittivity_name}" value="{permittivity}"/>'
                           f'<float name="{conductivity_name}" value="{conductivity}"/>'}


SIONNA_CASES = {
    "thickness text": ({"bsdf_values": ITU_CONCRETE + '<float name="thickness" value="thick"/>'},
                       r"bsdf 'mat': thickness must be a finite number > 0 \[m\], got 'thick'"),
    "thickness nan": ({"bsdf_values": ITU_CONCRETE + '<float name="thickness" value="nan"/>'},
                      r"bsdf 'mat': thickness must be a finite number > 0 \[m\], got 'nan'"),
    "permittivity inf": (_radio("relative_permittivity", "inf", "conductivity", "0.1"),
                         r"bsdf 'mat': relative_permittivity must be a finite number >= 1, got 'inf'"),
    "conductivity text": (_radio("relative_permittivity", "5", "conductivity", "lots"),
                          r"bsdf 'mat': conductivity must be a finite number >= 0 \[S/m\], got 'lots'"),
    "sigma nan": (_radio("eta_r", "5", "sigma", "nan"), r"bsdf 'mat': sigma must be a finite number >= 0"),
    "ply missing": ({"mesh": b"missing"}, r"shape 'mesh-a': .*a.ply: no such file"),
    "ply empty": ({"mesh": b""}, r"shape 'mesh-a': .*a.ply: the file is empty"),
    "ply without faces": ({"mesh": trimesh.PointCloud([[0, 0, 0], [1, 0, 0]]).export(file_type="ply")},
                          r"the scene has no mesh to read: none of its 1 mesh shapes has a triangle face"),
    "no shapes": ({"shapes": ""}, r'the scene has no mesh to read: no <shape type="ply"> or <shape type="obj"> element'),
}


@pytest.mark.parametrize("case", list(SIONNA_CASES))
def test_bad_sionna_scene(tmp_path, case):
    kwargs, needle = SIONNA_CASES[case]
    path = _sionna_scene(tmp_path, **kwargs)
    with pytest.raises(InputError, match=needle) as info:
        city_from_sionna_xml(path)
    assert str(info.value).startswith(f"{path}: ")


def test_sionna_nan_vertex_names_the_mesh(tmp_path):
    box = trimesh.creation.box([10.0, 10.0, 20.0])
    box.vertices[0] = [np.nan, 0.0, 0.0]
    path = _sionna_scene(tmp_path, mesh=box.export(file_type="ply", encoding="ascii"))
    with pytest.raises(InputError, match=r"a.ply: shape 'mesh-a': 1 vertices are not finite"):
        city_from_sionna_xml(path)


def test_sionna_small_scene_loads(tmp_path):
    path = _sionna_scene(tmp_path, bsdf_values=ITU_CONCRETE + '<float name="thickness" value="0.2"/>')
    city = city_from_sionna_xml(path)
    assert city.num_faces == 12 and city.material("concrete").thickness_m == 0.2
