"""The specular tracer against closed forms: a single wall, a corner, polarisation, reciprocity,
antennas, and candidates from ray shooting against exhaustive enumeration."""

from itertools import product

import numpy as np
import pytest
import trimesh

from maps.buildings import ground_plane
from maps.city import city_from_parts
from maps.materials import MATERIALS
from raytrace.antennas import Antenna, pattern_gain
from raytrace.faces import planar_faces
from raytrace.physics import free_space_path_loss_db
from raytrace.rays import tolerance_m
from raytrace.reflection import fresnel_half_space
from raytrace.scenario import Grid, Scenario, TracerSettings, Transmitter
from raytrace.specular import candidate_sequences, image_paths
from raytrace.tracer import specular_paths, trace

LAMBDA = 299_792_458.0 / 28e9
ETA = MATERIALS["concrete"].complex_relative_permittivity(28e9)


def _wall(x_m=50.0, half_width_m=500.0, height_m=200.0):
    """A thin vertical concrete slab with its face at x = x_m, facing -x."""
    box = trimesh.creation.box([1.0, 2 * half_width_m, height_m])
    box.apply_translation([x_m + 0.5, 0.0, height_m / 2 - 50.0])
    return box


def _one_link(tx_xyz, rx_xyz, **tracer):
    """A scenario with one transmitter and one receiver (a 1 x 1 grid), on no ground."""
    grid = Grid(x0_m=rx_xyz[0], y0_m=rx_xyz[1], nx=1, ny=1, cell_m=1.0, altitude_m=rx_xyz[2])
    tx = Transmitter("a", tx_xyz[0], tx_xyz[1], tx_xyz[2], 0.0, **tracer.pop("tx", {}))
    return Scenario(grid=grid, tx=(tx,), tracer=TracerSettings(**tracer))


def _friis_dbm(length_m):
    return -free_space_path_loss_db(length_m, 28e9)


def test_planar_faces_group_coplanar_triangles():
    box = trimesh.creation.box([10.0, 20.0, 30.0])
    plane = ground_plane(-100, -100, 100, 100)
    city = city_from_parts([(box, "concrete", 0), (plane, "concrete", -1)], [30.0])
    faces = planar_faces(city)
    assert city.num_faces == 14 and faces.num_faces == 7  # 6 sides of two triangles, ground of two
    assert faces.is_ground.sum() == 1 and np.all(np.diff(faces.tri_offsets) == 2)
    np.testing.assert_allclose(np.linalg.norm(faces.normal, axis=1), 1.0)


@pytest.mark.parametrize("polarization, part", [("V", 0), ("H", 1)])
def test_single_wall_gives_the_image_path(polarization, part):
    """Tx and Rx level: the plane of incidence is horizontal, so V is TE and H is TM."""
    city = city_from_parts([(_wall(), "concrete", 0)], [200.0])
    tx, rx = np.array([0.0, 0.0, 10.0]), np.array([20.0, 30.0, 10.0])
    scenario = _one_link(tx, rx, max_reflections=1, tx={"polarization": polarization})
    scenario = Scenario(grid=Grid(**{**scenario.grid.__dict__, "polarization": polarization}), tx=scenario.tx,
                        tracer=scenario.tracer)
    cm, paths = trace(city, scenario, progress=False, return_paths=True)
    assert sorted(paths.interactions) == ["", "R"]
    reflected = int(np.flatnonzero(paths.interactions == "R")[0])
    image = np.array([100.0, 0.0, 10.0])
    length = np.linalg.norm(rx - image)
    assert paths.length_m[reflected] == pytest.approx(length, abs=1e-9)
    bounce = paths.vertices(reflected)[1]
    np.testing.assert_allclose(bounce, [50.0, 30.0 * 50.0 / 80.0, 10.0], atol=1e-9)  # on the line rx -> image
    theta = np.arccos(80.0 / length)
    r = fresnel_half_space(ETA, theta)[part]
    assert paths.power_dbm[reflected] == pytest.approx(_friis_dbm(length) + 20 * np.log10(abs(r)), abs=1e-6)
    assert paths.delay_s[reflected] == pytest.approx(length / 299_792_458.0)
    los = 1 - reflected
    assert paths.power_dbm[los] == pytest.approx(_friis_dbm(np.linalg.norm(rx - tx)), abs=1e-9)
    total = 10 * np.log10(10 ** (paths.power_dbm[los] / 10) + 10 ** (paths.power_dbm[reflected] / 10))
    assert cm.rx_power_dbm[0, 0, 0] == pytest.approx(total, abs=1e-9)
    # angles: departure towards the bounce point, arrival from it, theta 90 degrees (level)
    assert paths.departure_theta_deg[reflected] == pytest.approx(90.0)
    assert paths.departure_phi_deg[reflected] == pytest.approx(np.degrees(np.arctan2(bounce[1], 50.0)))
    assert paths.arrival_phi_deg[reflected] == pytest.approx(np.degrees(np.arctan2(bounce[1] - 30.0, 30.0)))


def test_receiver_behind_the_wall_or_beyond_its_edge_gets_no_reflection():
    city = city_from_parts([(_wall(half_width_m=20.0), "concrete", 0)], [200.0])
    tx = np.array([0.0, 0.0, 10.0])
    for rx in ([80.0, 0.0, 10.0], [20.0, 200.0, 10.0]):  # behind the wall; bounce point past its edge
        _, paths = trace(city, _one_link(tx, np.array(rx), max_reflections=1), progress=False, return_paths=True)
        assert "R" not in set(paths.interactions)


def test_corner_gives_the_double_image_path():
    """Two perpendicular walls (x = 50 and y = 50): the double bounce comes from the image of the
    transmitter in both, at (100, 90); of the two orders only y-then-x has its bounce points on the walls."""
    wall_x = _wall(x_m=50.0)
    wall_y = _wall(x_m=50.0)
    wall_y.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 0, 1]))  # face at y = 50
    city = city_from_parts([(wall_x, "concrete", 0), (wall_y, "concrete", 1)], [200.0, 200.0])
    tx, rx = np.array([0.0, 10.0, 10.0]), np.array([20.0, -5.0, 10.0])
    _, paths = trace(city, _one_link(tx, rx, max_reflections=2), progress=False, return_paths=True)
    double = np.flatnonzero(paths.interactions == "R-R")
    assert len(double) == 1
    length = np.linalg.norm(rx - np.array([100.0, 90.0, 10.0]))
    np.testing.assert_allclose(paths.length_m[double], length, atol=1e-9)
    np.testing.assert_allclose(paths.vertices(double[0])[1:3, :2], [[640 / 19, 50.0], [50.0, 30.625]], atol=1e-9)
    for i in double:
        p = paths.vertices(i)
        d1, d2 = p[1] - p[0], p[2] - p[1]
        n1 = [1, 0, 0] if abs(p[1, 0] - 50) < 1e-9 else [0, 1, 0]
        n2 = [1, 0, 0] if abs(p[2, 0] - 50) < 1e-9 else [0, 1, 0]
        t1 = np.arccos(abs(np.dot(d1, n1)) / np.linalg.norm(d1))
        t2 = np.arccos(abs(np.dot(d2, n2)) / np.linalg.norm(d2))
        r = fresnel_half_space(ETA, t1)[0] * fresnel_half_space(ETA, t2)[0]
        assert paths.power_dbm[i] == pytest.approx(_friis_dbm(length) + 20 * np.log10(abs(r)), abs=1e-6)


def _town():
    """Three boxes on a ground plane: a small city where every mechanism occurs."""
    parts = [(ground_plane(-400, -400, 400, 400), "concrete", -1)]
    for i, (center, size) in enumerate([([60, 0, 20], [20, 60, 40]), ([-40, 70, 30], [50, 20, 60]),
                                        ([-60, -60, 15], [30, 30, 30])]):
        box = trimesh.creation.box(size)
        box.apply_translation(center)
        parts.append((box, "brick" if i == 1 else "concrete", i))
    return city_from_parts(parts, [40.0, 60.0, 30.0])


def test_ray_shot_candidates_find_every_path_of_exhaustive_search():
    city = _town()
    faces = planar_faces(city)
    reflective = np.ones(faces.num_faces, dtype=bool)
    tx = np.array([0.0, 0.0, 12.0])
    rng = np.random.default_rng(1)
    rx = np.column_stack([rng.uniform(-150, 150, 60), rng.uniform(-150, 150, 60), rng.uniform(2, 80, 60)])
    tol = tolerance_m(city)
    shot = candidate_sequences(city, faces, tx, 2, 400_000, reflective, tol)[1]
    everything = np.array([s for s in product(range(faces.num_faces), repeat=2) if s[0] != s[1]])
    found = {(tuple(shot[i]), r) for i, r in zip(*specular_paths(city, faces, tx, rx, shot, tol)[:2])}
    exhaustive = {(tuple(everything[i]), r) for i, r in zip(*specular_paths(city, faces, tx, rx, everything, tol)[:2])}
    assert len(exhaustive) > 20
    assert found <= exhaustive
    assert len(found) >= 0.98 * len(exhaustive)
    # the compiled walk-back agrees with a plain one on the paths it keeps
    index, receivers, points = image_paths(faces, tx, rx, shot, tol)
    for i, r, p in list(zip(index, receivers, points))[:50]:
        n = faces.normal[shot[i]]
        image1 = tx - 2 * (n[0] @ tx - faces.offset_m[shot[i, 0]]) * n[0]
        image2 = image1 - 2 * (n[1] @ image1 - faces.offset_m[shot[i, 1]]) * n[1]
        np.testing.assert_allclose(np.linalg.norm(rx[r] - p[1]) + np.linalg.norm(p[1] - p[0]) + np.linalg.norm(p[0] - tx),
                                   np.linalg.norm(rx[r] - image2), rtol=1e-9)


def test_swapping_tx_and_rx_gives_the_same_path_gain():
    city = _town()
    rng = np.random.default_rng(2)
    for _ in range(4):
        a = np.r_[rng.uniform(-150, 150, 2), rng.uniform(5, 60)]
        b = np.r_[rng.uniform(-150, 150, 2), rng.uniform(5, 60)]
        forward = trace(city, _one_link(a, b, max_reflections=2, rays_per_tx=300_000), progress=False, return_paths=True)
        backward = trace(city, _one_link(b, a, max_reflections=2, rays_per_tx=300_000), progress=False, return_paths=True)
        assert forward[1].num_paths == backward[1].num_paths > 1
        np.testing.assert_allclose(np.sort(forward[1].power_dbm), np.sort(backward[1].power_dbm), atol=1e-6)
        assert forward[0].rx_power_dbm[0, 0, 0] == pytest.approx(backward[0].rx_power_dbm[0, 0, 0], abs=1e-6)


def test_no_path_is_stronger_than_free_space_over_its_length():
    city = _town()
    scenario = Scenario(grid=Grid(x0_m=-140, y0_m=-140, nx=15, ny=15, cell_m=20.0, altitude_m=30.0),
                        tx=(Transmitter("a", 0.0, 0.0, 12.0, 0.0), Transmitter("b", 100.0, 100.0, 25.0, 0.0)),
                        tracer=TracerSettings(max_reflections=3))
    cm, paths = trace(city, scenario, progress=False, return_paths=True)
    assert set(paths.interactions) == {"", "R", "R-R", "R-R-R"}
    assert np.all(paths.power_dbm <= _friis_dbm(paths.length_m) + 1e-9)
    lower = trace(city, Scenario(grid=scenario.grid, tx=scenario.tx, tracer=TracerSettings(max_reflections=1)),
                  progress=False)
    assert np.all(cm.rx_power_dbm >= lower.rx_power_dbm - 1e-9)  # incoherent: more bounces only add paths


def test_ground_reflection_switch():
    city = _town()
    tx, rx = np.array([0.0, 0.0, 12.0]), np.array([0.0, 150.0, 20.0])
    _, on = trace(city, _one_link(tx, rx, max_reflections=1), progress=False, return_paths=True)
    _, off = trace(city, _one_link(tx, rx, max_reflections=1, ground_reflection=False), progress=False, return_paths=True)
    ground_bounce = [i for i in range(on.num_paths) if on.interactions[i] == "R" and abs(on.vertices(i)[1, 2]) < 1e-9]
    assert len(ground_bounce) == 1
    assert off.num_paths == on.num_paths - 1


def test_antenna_patterns():
    # dipole: 2.15 dBi at the horizon, nothing along its axis, unit average over the sphere
    assert 10 * np.log10(pattern_gain("dipole", np.pi / 2, 0.0)) == pytest.approx(2.15, abs=0.01)
    assert pattern_gain("dipole", 1e-6, 0.0) < 1e-6
    theta = np.linspace(0, np.pi, 20001)
    for name in ("isotropic", "dipole"):
        average = np.trapezoid(pattern_gain(name, theta, 0.0) * np.sin(theta), theta) / 2
        assert average == pytest.approx(1.0, rel=1e-3)
    # TR 38.901 sector: 8 dBi, 65 degree beams, 30 dB front-to-back
    g = lambda t, p: 10 * np.log10(pattern_gain("tr38901", np.radians(t), np.radians(p)))  # noqa: E731
    assert g(90, 0) == pytest.approx(8.0)
    assert g(90, 32.5) == pytest.approx(5.0) and g(90 + 32.5, 0) == pytest.approx(5.0)
    assert g(90, 180) == pytest.approx(-22.0) and g(0, 0) == pytest.approx(8.0 - 12 * (90 / 65) ** 2)
    # azimuth and downtilt turn the beam
    turned = Antenna("tr38901", azimuth_deg=90.0, downtilt_deg=10.0)
    down = np.radians(10.0)
    assert 10 * np.log10(turned.gain(np.array([[0.0, np.cos(down), -np.sin(down)]]))[0]) == pytest.approx(8.0)
    assert 10 * np.log10(turned.gain(np.array([[1.0, 0.0, 0.0]]))[0]) < 8.0 - 20
    # polarisation vectors: perpendicular to the direction, V vertical at the horizon
    d = np.array([[1.0, 0.0, 0.0], [0.0, 0.6, 0.8]])
    for antenna in (Antenna(), Antenna(polarization="H"), turned):
        f = antenna.field(d)
        np.testing.assert_allclose(np.einsum("ij,ij->i", f, d), 0.0, atol=1e-12)
    np.testing.assert_allclose(Antenna().field(d[:1]), [[0.0, 0.0, -1.0]], atol=1e-12)


def test_sector_antenna_in_free_space():
    from raytrace.tracer import empty_city

    tx = {"antenna": "tr38901", "azimuth_deg": 90.0, "downtilt_deg": 0.0}
    front = _one_link(np.array([0.0, 0.0, 25.0]), np.array([0.0, 300.0, 25.0]), max_reflections=0, tx=tx)
    back = _one_link(np.array([0.0, 0.0, 25.0]), np.array([0.0, -300.0, 25.0]), max_reflections=0, tx=tx)
    p_front = trace(empty_city(), front, progress=False).rx_power_dbm[0, 0, 0]
    p_back = trace(empty_city(), back, progress=False).rx_power_dbm[0, 0, 0]
    assert p_front == pytest.approx(_friis_dbm(300.0) + 8.0, abs=1e-9)
    assert p_front - p_back == pytest.approx(30.0, abs=1e-9)


def test_cross_polarised_antennas_see_no_line_of_sight():
    from raytrace.tracer import empty_city

    s = _one_link(np.array([0.0, 0.0, 25.0]), np.array([300.0, 0.0, 25.0]), max_reflections=0,
                  tx={"polarization": "H"})
    assert np.isneginf(trace(empty_city(), s, progress=False).rx_power_dbm[0, 0, 0])


def test_a_wall_given_twice_reflects_once():
    once = city_from_parts([(_wall(), "concrete", 0)], [200.0])
    twice = city_from_parts([(_wall(), "concrete", 0), (_wall(), "brick", 1)], [200.0, 200.0])
    scenario = _one_link(np.array([0.0, 0.0, 10.0]), np.array([20.0, 30.0, 10.0]), max_reflections=1)
    cm_once, paths_once = trace(once, scenario, progress=False, return_paths=True)
    cm_twice, paths_twice = trace(twice, scenario, progress=False, return_paths=True)
    assert paths_twice.num_paths == paths_once.num_paths == 2
    assert cm_twice.rx_power_dbm[0, 0, 0] == pytest.approx(cm_once.rx_power_dbm[0, 0, 0], abs=1e-9)  # concrete kept
    assert cm_twice.meta["tracer"]["duplicate_faces_dropped"] == 12


def test_the_occlusion_query_blocks_the_segments_the_first_hits_block():
    """Embree's occlusion query (used for every obstruction test) says a segment is blocked
    exactly when the first face hit lies before its end, on 20,000 random segments (it also
    counts a face the segment merely grazes, |d . n| <= 1e-5, which the first-hit query drops:
    none of these does); its rays, made in one compiled pass, are those of numpy to the bit;
    first_faces are first_hits' faces."""
    from maps.procedural import procedural_city
    from raytrace.rays import (
        _segment_rays,
        embree_scene,
        first_faces,
        first_hits,
        occluded_segments,
    )

    city = procedural_city("pisa-like", seed=0)
    wrap = embree_scene(city)
    if wrap is None:
        pytest.skip("Embree is not installed")
    rng = np.random.default_rng(5)
    starts = rng.uniform(0, 1000, (20_000, 3)) * [1, 1, 0.06]
    ends = rng.uniform(0, 1000, (20_000, 3)) * [1, 1, 0.2]
    ends[:5] = starts[:5] + 1e-4  # too short to be blocked
    eps = 5e-4
    distance = np.linalg.norm(ends - starts, axis=1)
    directions = (ends - starts) / distance[:, None]
    origins = starts + eps * directions
    ray, tri, points = first_hits(city, origins, directions)
    expected = np.zeros(len(starts), dtype=bool)
    expected[ray] = np.linalg.norm(points - origins[ray], axis=1) < distance[ray] - 2 * eps
    blocked = occluded_segments(city, starts, ends, eps)
    assert 0.2 < expected.mean() < 0.95
    assert np.array_equal(blocked, expected)
    index, o32, d32, far = _segment_rays(starts, ends, eps, np.asarray(wrap.origin, dtype=float), float(wrap.scale))
    assert np.array_equal(index, np.arange(5, len(starts)))
    assert np.array_equal(o32, ((origins[5:] - wrap.origin) * wrap.scale).astype(np.float32))
    assert np.array_equal(d32, directions[5:].astype(np.float32))
    assert np.array_equal(far, ((distance[5:] - 2 * eps) * wrap.scale).astype(np.float32))
    assert all(np.array_equal(a, b) for a, b in zip(first_faces(city, starts, directions), first_hits(city, starts, directions)[:2]))


def test_first_hits_are_trimesh_hits_to_the_bit():
    """The direct Embree query gives trimesh's own hits and points (ray order aside)."""
    from maps.procedural import procedural_city
    from raytrace.rays import first_hits

    city = procedural_city("pisa-like", seed=0)
    rng = np.random.default_rng(0)
    origins = rng.uniform(0, 1000, (20_000, 3)) * [1, 1, 0.05]
    directions = rng.normal(size=(20_000, 3))
    ray, tri, points = first_hits(city, origins, directions)
    theirs_points, theirs_ray, theirs_tri = city.mesh.ray.intersects_location(origins, directions, multiple_hits=False)
    order = np.argsort(theirs_ray)
    assert np.array_equal(ray, theirs_ray[order]) and np.array_equal(tri, theirs_tri[order])
    assert np.array_equal(points, theirs_points[order])


def test_compiled_bounces_are_the_numpy_bounces_to_the_bit():
    """The candidate rays bounced in one compiled pass on Embree (`_shoot_embree`) hit the same
    faces and leave from the same points in the same directions as through trimesh in numpy
    (`_shoot_trimesh`), bounce after bounce, so the candidates are the same to the bit."""
    from maps.procedural import procedural_city
    from raytrace.rays import embree_scene
    from raytrace.specular import _shoot_embree, _shoot_trimesh, fibonacci_directions

    city = procedural_city("pisa-like", seed=0)
    wrap = embree_scene(city)
    if wrap is None:
        pytest.skip("Embree is not installed")
    faces = planar_faces(city)
    reflective = np.ones(faces.num_faces, dtype=bool)
    reflective[::7] = False  # some faces do not reflect: their rays stop there
    directions = fibonacci_directions(20_000)
    ours = theirs = (np.broadcast_to([300.0, 420.0, 25.0], directions.shape), directions)
    last = np.full(len(directions), -1, dtype=np.int64)
    tol = tolerance_m(city)
    for _ in range(3):
        a = _shoot_embree(city, wrap, faces, reflective, *ours, last, tol)
        b = _shoot_trimesh(city, wrap, faces, reflective, *theirs, last, tol)
        assert len(a[0]) > 200
        assert all(np.array_equal(x, y) for x, y in zip(a, b))
        assert not np.any(a[1] == last[a[0]])  # a ray never hits again the face it left
        ours, theirs, last = a[2:], b[2:], a[1]


def _walked_back(faces, tx, rx, depth, tol):
    """Every sequence of ``depth`` faces (no face twice in a row), and the (sequence, receiver) pairs
    whose bounce points walking back from the receiver lie on their faces: the exhaustive answer."""
    from raytrace.specular import _walk_back, mirror_images

    sequences = np.array([s for s in product(range(faces.num_faces), repeat=depth)
                          if all(a != b for a, b in zip(s, s[1:]))], dtype=np.int64)
    images = mirror_images(faces, tx, sequences)
    expected = [(s, r) for s in range(len(sequences)) for r in range(len(rx))
                if _walk_back(s, r, images, sequences, rx, faces.normal, faces.offset_m, faces.lo_m, faces.hi_m,
                              faces.tri_offsets, faces.tri_data, tol, np.empty((depth, 3)))]
    return sequences, expected


@pytest.mark.parametrize("depth", [1, 2])
def test_the_receiver_tree_skips_only_receivers_no_path_reaches(depth):
    """image_paths with the receiver tree (any leaf size) finds exactly the paths of walking
    back from every receiver, in the same order (sequence, then receiver)."""
    from raytrace.receivers import receiver_tree

    city = _town()
    faces = planar_faces(city)
    tx = np.array([0.0, 0.0, 12.0])
    rng = np.random.default_rng(3)
    rx = np.column_stack([rng.uniform(-150, 150, 70), rng.uniform(-150, 150, 70), rng.uniform(2, 80, 70)])
    rx[:20, 2] = 40.0  # some flat boxes too
    tol = tolerance_m(city)
    sequences, expected = _walked_back(faces, tx, rx, depth, tol)
    assert len(expected) > 10
    for leaf in (1, 4, 16, len(rx)):
        index, receivers, _ = image_paths(faces, tx, rx, sequences, tol, receiver_tree(rx, leaf))
        assert list(zip(index.tolist(), receivers.tolist())) == expected


@pytest.mark.parametrize("depth", [1, 2])
def test_the_receiver_lattice_finds_exactly_the_paths_of_walking_back_from_every_receiver(depth):
    """On a flight grid (a lattice of layers with holes, one layer at the transmitter's height,
    one where the images of the walls seen from above and below fall) image_paths rasterising each
    sequence's last face on the lattice finds exactly the paths of walking back from every
    receiver, in the same order, as the tree does."""
    from raytrace.receivers import receiver_lattice, receiver_tree

    city = _town()
    faces = planar_faces(city)
    tx = np.array([5.0, -3.0, 12.0])
    x, y = np.meshgrid(np.arange(-150.0, 151.0, 7.5), np.arange(-140.0, 141.0, 10.0))
    layers = [np.column_stack([x.ravel(), y.ravel(), np.full(x.size, z)]) for z in (2.0, 12.0, 35.0, 70.0)]
    rx = np.concatenate(layers)
    rng = np.random.default_rng(4)
    rx = rx[rng.random(len(rx)) > 0.1]  # holes (receivers inside buildings are left out)
    rx = rx[rng.permutation(len(rx))]  # in any order
    lattice = receiver_lattice(rx)
    assert lattice is not None and lattice.table.shape == (4, len(np.unique(rx[:, 1])), len(np.unique(rx[:, 0])))
    tol = tolerance_m(city)
    sequences, expected = _walked_back(faces, tx, rx, depth, tol)
    assert len(expected) > 100
    tree = receiver_tree(rx)
    on_lattice = image_paths(faces, tx, rx, sequences, tol, tree, lattice)
    assert list(zip(on_lattice[0].tolist(), on_lattice[1].tolist())) == expected
    through_tree = image_paths(faces, tx, rx, sequences, tol, tree)
    assert all(np.array_equal(a, b) for a, b in zip(on_lattice, through_tree))


def test_on_a_lattice_the_receiver_tree_is_built_only_for_the_sequences_the_lattice_cannot_take():
    """image_paths asks a lazy tree (a callable) only when some sequence is not lattice-eligible
    (here: the layer at the transmitter's height, where the walls' images fall), and the paths are
    those of the tree either way."""
    from raytrace.receivers import lazy_receiver_tree, receiver_lattice, receiver_tree
    from raytrace.specular import _lattice_eligibility, mirror_images

    city = _town()
    faces = planar_faces(city)
    tx = np.array([5.0, -3.0, 12.0])
    tol = tolerance_m(city)
    x, y = np.meshgrid(np.arange(-150.0, 151.0, 7.5), np.arange(-140.0, 141.0, 10.0))
    every_one_eligible = []
    for heights in ((35.0, 70.0), (12.0, 35.0)):
        rx = np.concatenate([np.column_stack([x.ravel(), y.ravel(), np.full(x.size, z)]) for z in heights])
        lattice = receiver_lattice(rx)
        sequences, _ = _walked_back(faces, tx, rx, 2, tol)
        eligible = _lattice_eligibility(mirror_images(faces, tx, sequences), sequences, faces.normal, faces.offset_m,
                                        faces.tri_offsets, faces.tri_data, *lattice)
        asked = []
        built = lazy_receiver_tree(rx)

        def tree():
            asked.append(1)
            return built()

        on_lattice = image_paths(faces, tx, rx, sequences, tol, tree, lattice)
        assert bool(asked) == (not eligible.all())
        every_one_eligible.append(bool(eligible.all()))
        through_tree = image_paths(faces, tx, rx, sequences, tol, receiver_tree(rx))
        assert all(np.array_equal(a, b) for a, b in zip(on_lattice, through_tree))
    assert every_one_eligible == [True, False]  # above the walls no tree; with the layer at 12 m, one


def test_receivers_off_a_lattice_have_none():
    from raytrace.receivers import receiver_lattice

    x, y = np.meshgrid(np.arange(5.0), np.arange(4.0))
    grid = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, 30.0)])
    assert receiver_lattice(grid) is not None
    x, y = np.meshgrid(np.arange(10.0), np.arange(10.0))
    terrain = np.column_stack([x.ravel(), y.ravel(), 30.0 + 0.1 * np.arange(x.size)])  # heights that follow the ground
    assert receiver_lattice(terrain) is None
    off = grid.copy()
    off[3, 0] += 0.37  # a point off the spacing
    assert receiver_lattice(off) is None
    assert receiver_lattice(np.concatenate([grid, grid[:1]])) is None  # two receivers at one point
    assert receiver_lattice(grid[:3]) is None  # too few
    sparse = np.array([[0.0, 0.0, 1.0], [1000.0, 0.0, 1.0], [0.0, 1000.0, 1.0], [1.0, 1.0, 1.0]])
    assert receiver_lattice(sparse) is None  # a lattice far larger than its receivers
