import numpy as np
import pytest

from maps.city import load_city
from infra.errors import InputError
from maps.procedural import procedural_city


@pytest.fixture(scope="module")
def city():
    return procedural_city("pisa-like", seed=0)


def test_same_seed_same_bytes(tmp_path, city):
    for suffix in (".glb", ".ply", ".obj"):
        a = city.save(tmp_path / f"a{suffix}")
        b = procedural_city("pisa-like", seed=0).save(tmp_path / f"b{suffix}")
        assert a.read_bytes() == b.read_bytes(), suffix


def test_other_seed_other_city(city):
    other = procedural_city("pisa-like", seed=1)
    assert other.num_faces != city.num_faces or not np.array_equal(other.mesh.vertices, city.mesh.vertices)


def test_pisa_like_shape(city):
    heights = city.building_height_m
    assert city.num_buildings > 300
    assert heights.min() >= 1.0 and heights.max() == pytest.approx(56.0)
    assert np.sum(heights == 56.0) == 1  # one tower
    assert np.mean((heights >= 8) & (heights <= 25)) > 0.6  # most between 8 and 25 m
    assert np.median(heights) < (heights.min() + heights.max()) / 2  # skewed low
    np.testing.assert_allclose(city.bounds_m[:, :2], [[0, 0], [1000, 1000]], atol=1e-6)
    assert city.bounds_m[0, 2] == 0.0
    # the ground plane: faces of no building, facing up
    ground = city.face_building < 0
    assert ground.sum() >= 2 and np.all(city.mesh.face_normals[ground][:, 2] > 0.99)
    names = set(city.face_material_names())
    assert names == {"paper_concrete", "concrete"}


def test_tower_is_round_and_tall(city):
    tower = int(np.argmax(city.building_height_m))
    faces = np.flatnonzero(city.face_building == tower)
    vertices = city.mesh.vertices[city.mesh.faces[faces]].reshape(-1, 3)
    centre = [city.report["tower"]["x_m"], city.report["tower"]["y_m"]]
    radius = np.linalg.norm(vertices[:, :2] - centre, axis=1)
    assert vertices[:, 2].max() == pytest.approx(56.0)
    np.testing.assert_allclose(radius, 7.75, rtol=0.02)


@pytest.mark.parametrize("suffix", [".glb", ".ply", ".obj"])
def test_file_round_trip_keeps_faces_and_materials(tmp_path, city, suffix):
    back = load_city(city.save(tmp_path / f"c{suffix}"))
    assert back.num_faces == city.num_faces
    np.testing.assert_array_equal(back.face_material_names(), city.face_material_names())
    np.testing.assert_array_equal(back.face_building, city.face_building)
    np.testing.assert_allclose(back.mesh.vertices[back.mesh.faces], city.mesh.vertices[city.mesh.faces], atol=1e-4)
    np.testing.assert_allclose(back.building_height_m, city.building_height_m)
    assert back.summary()["height_m"] == city.summary()["height_m"]


def test_foreign_mesh_gets_default_material(tmp_path):
    import trimesh

    box = trimesh.creation.box([10, 10, 20])
    box.apply_translation([0, 0, 10])
    path = tmp_path / "box.stl"
    box.export(path)
    city = load_city(path)
    assert city.num_faces == 12 and set(city.face_material_names()) == {"concrete"}
    assert city.num_buildings == 1 and city.building_height_m[0] == pytest.approx(20.0)


def test_bad_inputs():
    with pytest.raises(InputError, match="unknown city preset 'paris'"):
        procedural_city("paris")
    with pytest.raises(InputError, match="seed"):
        procedural_city("pisa-like", seed=-1)
    with pytest.raises(InputError, match="no such file"):
        load_city("/nonexistent/city.glb")


def test_broken_mesh_file(tmp_path):
    path = tmp_path / "broken.glb"
    path.write_bytes(b"glTF garbage")
    with pytest.raises(InputError, match="broken.glb"):
        load_city(path)
