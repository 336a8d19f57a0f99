import numpy as np
import pytest
import trimesh

from infra.errors import InputError
from maps.buildings import ground_plane
from maps.city import city_from_parts
from raytrace.physics import free_space_path_loss_db
from raytrace.scenario import Grid, Scenario, Transmitter, default_scenario
from raytrace.tracer import empty_city, flat_city, ground_elevation_m, line_of_sight, trace


def _box_city(center, size, with_ground=True):
    box = trimesh.creation.box(size)
    box.apply_translation(center)
    parts = [(box, "concrete", 0)]
    if with_ground:
        parts.append((ground_plane(-2000, -2000, 2000, 2000), "concrete", -1))
    return city_from_parts(parts, [size[2]], name="box")


def _small_scenario(max_reflections=0, **grid):
    from raytrace.scenario import TracerSettings

    values = {"x0_m": -200.0, "y0_m": -150.0, "nx": 9, "ny": 7, "cell_m": 50.0, "altitude_m": 150.0}
    values.update(grid)
    return Scenario(grid=Grid(**values), tx=(Transmitter("a", 0.0, 0.0, 25.0, 23.0), Transmitter("b", 300.0, 100.0, 30.0, 10.0)),
                    tracer=TracerSettings(max_reflections=max_reflections))


def test_free_space_equals_friis():
    scenario = _small_scenario()
    cm = trace(empty_city(), scenario, progress=False)
    gx, gy = np.meshgrid(scenario.grid.x_m, scenario.grid.y_m)
    for i, tx in enumerate(scenario.tx):
        d = np.sqrt((gx - tx.x_m) ** 2 + (gy - tx.y_m) ** 2 + (150.0 - tx.height_m) ** 2)
        expected = tx.power_dbm - free_space_path_loss_db(d, 28e9)
        np.testing.assert_allclose(cm.rx_power_dbm[i], expected, atol=0.01)
    assert cm.meta["source"] == "raytrace" and cm.meta["scenario"] == scenario.to_dict()


def test_flat_ground_does_not_block_and_sets_altitude():
    scenario = _small_scenario()
    free = trace(empty_city(), scenario, progress=False)
    flat = trace(flat_city(scenario), scenario, progress=False)
    np.testing.assert_allclose(flat.rx_power_dbm, free.rx_power_dbm)
    assert float(flat.z_m) == 150.0


def test_box_between_removes_line_of_sight():
    city = _box_city(center=[50.0, 0.0, 50.0], size=[10.0, 40.0, 100.0])
    tx = np.array([0.0, 0.0, 25.0])
    rx = np.array([[100.0, 0.0, 25.0], [100.0, 0.0, 400.0], [-100.0, 0.0, 25.0], [100.0, 60.0, 25.0]])
    links = line_of_sight(city, tx, rx)
    assert links.blocked.tolist() == [True, False, False, False]
    np.testing.assert_allclose(links.distance_m[0], 100.0)


def test_swapping_tx_and_rx_gives_the_same_blockage():
    city = _box_city(center=[50.0, 0.0, 40.0], size=[10.0, 40.0, 80.0])
    rng = np.random.default_rng(0)
    a = rng.uniform([-100, -100, 1], [200, 100, 120], size=(200, 3))
    b = rng.uniform([-100, -100, 1], [200, 100, 120], size=(200, 3))
    forward = np.array([line_of_sight(city, a[i], b[i : i + 1]).blocked[0] for i in range(len(a))])
    backward = np.array([line_of_sight(city, b[i], a[i : i + 1]).blocked[0] for i in range(len(a))])
    np.testing.assert_array_equal(forward, backward)
    assert 0 < forward.sum() < len(forward)


def test_blocked_links_have_no_path_and_no_link_gains_power():
    scenario = _small_scenario(altitude_m=20.0)
    city = _box_city(center=[75.0, 0.0, 50.0], size=[20.0, 60.0, 100.0])
    cm = trace(city, scenario, progress=False)
    free = trace(empty_city(), scenario, progress=False)
    assert np.isneginf(cm.rx_power_dbm).any()
    reached = np.isfinite(cm.rx_power_dbm)
    np.testing.assert_allclose(cm.rx_power_dbm[reached], free.rx_power_dbm[reached])
    assert np.all(cm.rx_power_dbm <= free.rx_power_dbm)
    assert np.all(free.rx_power_dbm <= np.array([t.power_dbm for t in scenario.tx])[:, None, None])


def test_ground_elevation_follows_terrain():
    plane = ground_plane(-100, -100, 100, 100, z_m=12.5)
    city = city_from_parts([(plane, "concrete", -1)], [])
    np.testing.assert_allclose(ground_elevation_m(city, [[0, 0], [50, -20], [500, 500]]), [12.5, 12.5, 0.0])


def test_same_seed_same_channel_map(tmp_path):
    from maps.procedural import procedural_city
    from raytrace.channelmap import ChannelMap

    scenario = default_scenario()
    a = trace(procedural_city("pisa-like", seed=3), scenario, progress=False).save(tmp_path / "a.npz")
    b = trace(procedural_city("pisa-like", seed=3), scenario, progress=False).save(tmp_path / "b.npz")
    ma, mb = ChannelMap.load(a), ChannelMap.load(b)
    np.testing.assert_array_equal(ma.rx_power_dbm, mb.rx_power_dbm)
    assert ma.meta == mb.meta


def test_pisa_like_default_trace_is_sane():
    from maps.procedural import procedural_city

    cm = trace(procedural_city("pisa-like", seed=0), default_scenario(), progress=False)
    assert cm.rx_power_dbm.shape == (5, 20, 20)
    assert np.all(cm.serving >= 0)
    # interference-limited at 150 m: SINR within a few dB of 0
    assert -15 < np.nanmin(cm.sinr_db) < np.nanmax(cm.sinr_db) < 15
    # each station serves the cells around it
    for i, (x, y, _) in enumerate(cm.tx_xyz_m):
        ix, iy = np.argmin(np.abs(cm.x_m - x)), np.argmin(np.abs(cm.y_m - y))
        assert cm.serving[iy, ix] == i


def test_a_transmitter_inside_a_building_or_under_the_ground_is_refused():
    """A site below a roof would radiate from within walls and serve no cell: refused, named."""
    city = _box_city(center=[0.0, 0.0, 30.0], size=[40.0, 40.0, 60.0])
    grid = Grid(x0_m=-100, y0_m=-100, nx=5, ny=5, cell_m=50, altitude_m=150)
    with pytest.raises(InputError, match="transmitter 'in' .* inside a building .*roof is 60.0 m"):
        trace(city, Scenario(grid=grid, tx=(Transmitter("in", 0.0, 0.0, 25.0),)), progress=False)
    cm = trace(city, Scenario(grid=grid, tx=(Transmitter("on", 0.0, 0.0, 63.0),)), progress=False)  # on the roof
    assert np.isfinite(cm.rx_power_dbm).any()


def _two_ray_dbm(tx_power_dbm, ht, hr, r, frequency_hz, eta, coherent):
    """Closed form: direct ray plus the ground ray with the TM Fresnel coefficient."""
    lam = 299_792_458.0 / frequency_hz
    k = 2 * np.pi / lam
    d1, d2 = np.hypot(r, ht - hr), np.hypot(r, ht + hr)
    cos_t, sin2 = (ht + hr) / d2, (r / d2) ** 2
    root = np.sqrt(eta - sin2 + 0j)
    gamma = (eta * cos_t - root) / (eta * cos_t + root)
    direct, ground = np.exp(-1j * k * d1) / d1, gamma * np.exp(-1j * k * d2) / d2
    field = np.abs(direct + ground) ** 2 if coherent else np.abs(direct) ** 2 + np.abs(ground) ** 2
    return tx_power_dbm + 10 * np.log10(field * (lam / (4 * np.pi)) ** 2)


@pytest.mark.parametrize("combine", ["coherent", "incoherent"])
@pytest.mark.parametrize("ht, hr", [(25.0, 150.0), (10.0, 1.5), (30.0, 30.0)])
def test_flat_ground_is_the_two_ray_model(combine, ht, hr):
    from maps.materials import MATERIALS
    from raytrace.scenario import TracerSettings

    grid = Grid(x0_m=20.0, y0_m=0.0, nx=40, ny=1, cell_m=37.0, altitude_m=hr)
    scenario = Scenario(grid=grid, tx=(Transmitter("a", 0.0, 0.0, ht, 23.0),),
                        tracer=TracerSettings(max_reflections=1, combine=combine))
    cm = trace(flat_city(scenario), scenario, progress=False)
    eta = MATERIALS["concrete"].complex_relative_permittivity(28e9)  # the flat city's ground
    expected = _two_ray_dbm(23.0, ht, hr, grid.x_m, 28e9, eta, combine == "coherent")
    np.testing.assert_allclose(cm.rx_power_dbm[0, 0], expected, atol=1e-6)  # the issue asks 0.05 dB
    assert cm.meta["paths_per_depth"]["a"] == [40, 40]
    if combine == "coherent":  # the ground ray makes the deep fades of the two-ray model
        free = trace(empty_city(), scenario, progress=False).rx_power_dbm[0, 0]
        assert np.max(free - cm.rx_power_dbm[0, 0]) > 2.0


def test_a_wall_over_the_bounce_point_removes_only_the_ground_ray():
    from raytrace.scenario import TracerSettings

    scenario = Scenario(grid=Grid(x0_m=200.0, y0_m=0.0, nx=1, ny=1, cell_m=10.0, altitude_m=10.0),
                        tx=(Transmitter("a", 0.0, 0.0, 10.0, 23.0),),
                        tracer=TracerSettings(max_reflections=1, combine="incoherent"))
    low_wall = trimesh.creation.box([4.0, 40.0, 4.0])
    low_wall.apply_translation([100.0, 0.0, 2.0])  # at the bounce point, below the direct ray
    city = city_from_parts([(low_wall, "concrete", 0), (ground_plane(-500, -500, 500, 500), "concrete", -1)], [4.0])
    with_wall, paths = trace(city, scenario, progress=False, return_paths=True)
    # the ground ray is gone; what reflects now is the wall's roof (z = 4 m) at the same x
    assert with_wall.meta["paths_per_depth"]["a"] == [1, 1]
    bounce = paths.vertices(int(np.flatnonzero(paths.interactions == "R")[0]))[1]
    np.testing.assert_allclose(bounce, [100.0, 0.0, 4.0], atol=1e-9)
    ground_only = city_from_parts([(ground_plane(-500, -500, 500, 500), "concrete", -1)], [])
    _, on_ground = trace(ground_only, scenario, progress=False, return_paths=True)
    assert on_ground.vertices(int(np.flatnonzero(on_ground.interactions == "R")[0]))[1, 2] == pytest.approx(0.0)


def test_slab_ground_uses_the_slab_coefficient():
    from maps.materials import fixed_material
    from raytrace.reflection import slab_coefficients
    from raytrace.scenario import TracerSettings

    plane = ground_plane(-1000, -1000, 1000, 1000)
    slab = fixed_material("thin", 5.0, 0.05, thickness_m=0.1)
    city = city_from_parts([(plane, "thin", -1)], [], custom_materials={"thin": slab})
    scenario = Scenario(grid=Grid(x0_m=300.0, y0_m=0.0, nx=1, ny=1, cell_m=10.0, altitude_m=150.0),
                        tx=(Transmitter("a", 0.0, 0.0, 25.0, 23.0),),
                        tracer=TracerSettings(max_reflections=1, combine="incoherent"))
    cm = trace(city, scenario, progress=False)
    d1, d2 = np.hypot(300, 125), np.hypot(300, 175)
    (_, r_tm), _ = slab_coefficients(slab.complex_relative_permittivity(28e9), np.arccos(175 / d2), 0.1, 28e9)
    lam = 299_792_458.0 / 28e9
    expected = 23 + 10 * np.log10((1 / d1**2 + abs(r_tm) ** 2 / d2**2) * (lam / (4 * np.pi)) ** 2)
    assert cm.rx_power_dbm[0, 0, 0] == pytest.approx(expected, abs=1e-6)


@pytest.mark.parametrize("diffraction", [False, True])
def test_transmitters_on_threads_give_the_trace_of_one_at_a_time(monkeypatch, diffraction):
    """On threads (with diffraction, each transmitter's diffracted kinds as tasks of their own,
    joined in order), the paths and the map are those of one transmitter at a time, to the bit."""
    from dataclasses import replace

    from maps.procedural import procedural_city

    city = procedural_city("pisa-like", seed=0)
    scenario = default_scenario()
    scenario = replace(scenario, grid=replace(scenario.grid, nx=8, ny=8, cell_m=125.0, x0_m=62.5, y0_m=62.5),
                       tracer=replace(scenario.tracer, diffraction=diffraction))
    runs = {}
    for threads in ("1", "2", "3"):
        monkeypatch.setenv("SINROUTE_TRACE_THREADS", threads)
        runs[threads] = trace(city, scenario, progress=False, return_paths=True)
    (one, one_paths) = runs["1"]
    for threads in ("2", "3"):
        many, many_paths = runs[threads]
        assert np.array_equal(one.rx_power_dbm, many.rx_power_dbm)
        for name in ("tx", "rx", "power_dbm", "vertices_m", "delay_s", "interactions"):
            assert np.array_equal(getattr(one_paths, name), getattr(many_paths, name)), name
    assert ("D-R" in set(one_paths.interactions)) == diffraction


def test_the_paths_of_several_transmitters_are_each_one_s_in_turn():
    """The PathSet of a trace is each transmitter's, traced alone, one after another (its own
    transmitter index, the vertex offsets carried on), a transmitter without paths adding none."""
    from dataclasses import fields, replace

    from raytrace.paths import PathSet

    walls = []
    for center, size in (((3.0, 0.0), (1.0, 7.0)), ((-3.0, 0.0), (1.0, 7.0)), ((0.0, 3.0), (7.0, 1.0)),
                         ((0.0, -3.0), (7.0, 1.0))):  # a well 5 m wide, 200 m deep, around (0, 0)
        wall = trimesh.creation.box([*size, 200.0])
        wall.apply_translation([*center, 100.0])
        walls.append((wall, "concrete", len(walls)))
    city = city_from_parts([*walls, (ground_plane(-2000, -2000, 2000, 2000), "concrete", -1)], [200.0] * 4,
                           name="well")
    scenario = _small_scenario(max_reflections=1, nx=4, ny=4, cell_m=30.0, x0_m=-45.0, y0_m=-45.0)
    scenario = replace(scenario, tx=(replace(scenario.tx[0], x_m=60.0),))
    inside = Transmitter("well", 0.0, 0.0, 5.0, 20.0)  # at the bottom of the well: every path blocked
    sites = (scenario.tx[0], inside, replace(scenario.tx[0], name="far", x_m=120.0, power_dbm=3.0))
    _, together = trace(city, replace(scenario, tx=sites), progress=False, return_paths=True)
    alone = [trace(city, replace(scenario, tx=(site,)), progress=False, return_paths=True)[1] for site in sites]
    assert [p.num_paths for p in alone][1] == 0 and min(alone[0].num_paths, alone[2].num_paths) > 0
    assert together.num_paths == sum(p.num_paths for p in alone)
    assert np.array_equal(together.tx, np.concatenate([np.full(p.num_paths, t) for t, p in enumerate(alone)]))
    for name in (f.name for f in fields(PathSet)):
        if name not in ("tx", "vertex_offsets"):
            assert np.array_equal(getattr(together, name), np.concatenate([getattr(p, name) for p in alone])), name
    first = 0
    for t, p in enumerate(alone):
        for i in range(p.num_paths):
            assert np.array_equal(together.vertices(first + i), p.vertices(i))
        first += p.num_paths
    assert together.vertex_offsets[-1] == len(together.vertices_m)


@pytest.mark.parametrize("value", ["0", "two", "-1", "1e3", "257"])
def test_a_bad_thread_count_is_refused_naming_the_variable(monkeypatch, value):
    from infra.errors import InputError

    monkeypatch.setenv("SINROUTE_TRACE_THREADS", value)
    with pytest.raises(InputError, match="SINROUTE_TRACE_THREADS.*from 1 to 256"):
        trace(flat_city(default_scenario()), default_scenario(), progress=False)


def test_what_a_trace_derives_from_the_city_is_kept_and_never_stale():
    """City.derived computes once per content: a second trace of the same city reuses the planar
    faces and gives the same map to the bit; a city whose mesh or materials changed in place gets
    new ones (its trace equals that of a fresh city with the change); a pickled copy carries none."""
    import pickle

    from maps.city import City

    city = _box_city((100.0, 50.0, 20.0), (40.0, 60.0, 40.0))
    calls = []

    def probe():
        calls.append(1)
        return len(calls)

    assert city.derived("probe", probe) == 1 and city.derived("probe", probe) == 1
    scenario = _small_scenario(max_reflections=2)
    first = trace(city, scenario, progress=False)
    kept = city.__dict__["_derived"]["tracer.faces"][1]
    again = trace(city, scenario, progress=False)
    assert city.__dict__["_derived"]["tracer.faces"][1] is kept
    np.testing.assert_array_equal(first.rx_power_dbm, again.rx_power_dbm)
    assert "_derived" not in pickle.loads(pickle.dumps(city)).__dict__

    vertices = city.mesh.vertices.copy()
    vertices[np.unique(city.mesh.faces[city.face_building == 0])] += [0.0, 80.0, 0.0]  # the box 80 m north
    fresh = City(mesh=trimesh.Trimesh(vertices, city.mesh.faces.copy(), process=False),
                 face_material=city.face_material.copy(), materials=city.materials,
                 face_building=city.face_building.copy(), building_height_m=city.building_height_m)
    city.mesh.vertices = vertices  # the same city object, changed in place
    assert city.derived("probe", probe) == 2  # recomputed: the mesh changed
    moved = trace(city, scenario, progress=False)
    assert city.__dict__["_derived"]["tracer.faces"][1] is not kept
    np.testing.assert_array_equal(moved.rx_power_dbm, trace(fresh, scenario, progress=False).rx_power_dbm)
    assert not np.array_equal(moved.rx_power_dbm, first.rx_power_dbm)
    city.face_building[city.face_building == 0] = -1  # the box's faces become ground's
    assert city.derived("probe", probe) == 3
    city.face_material[0] = city.face_material[0]  # an assignment that changes nothing
    assert city.derived("probe", probe) == 3


def _city_with_a_duplicate():
    """A box on the ground with its first triangle twice, and a scenario with diffraction."""
    from maps.city import City
    from raytrace.scenario import TracerSettings

    box = _box_city((100.0, 50.0, 20.0), (40.0, 60.0, 40.0))
    faces = np.vstack([box.mesh.faces, box.mesh.faces[:1]])
    city = City(mesh=trimesh.Trimesh(box.mesh.vertices.copy(), faces, process=False),
                face_material=np.r_[box.face_material, box.face_material[:1]], materials=box.materials,
                face_building=np.r_[box.face_building, box.face_building[:1]], building_height_m=box.building_height_m)
    plain = _small_scenario(max_reflections=1)
    scenario = Scenario(grid=plain.grid, tx=plain.tx,
                        tracer=TracerSettings(max_reflections=1, diffraction=True, max_diffractions=1))
    return box, city, scenario


def _use_cache(monkeypatch, tmp_path):
    monkeypatch.setenv("SINROUTE_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("SINROUTE_NO_CACHE", raising=False)


def test_a_city_with_duplicates_keeps_its_clean_copy_and_edges_across_traces():
    """A city with a duplicated triangle: the duplicate-free copy, its planar faces and (with
    diffraction) its edges are computed once and reused by the next trace, to the same map."""
    _, city, scenario = _city_with_a_duplicate()
    first = trace(city, scenario, progress=False)
    clean, dropped, _ = city.__dict__["_derived"]["tracer.faces"][1]
    assert dropped == 1 and clean is not city and clean.num_faces == city.num_faces - 1
    wedges = clean.__dict__["_derived"]["tracer.wedges"][1]
    again = trace(city, scenario, progress=False)
    assert city.__dict__["_derived"]["tracer.faces"][1][0] is clean
    assert clean.__dict__["_derived"]["tracer.wedges"][1] is wedges and wedges.num_wedges > 0
    np.testing.assert_array_equal(first.rx_power_dbm, again.rx_power_dbm)
    np.testing.assert_array_equal(first.rx_power_dbm, trace(clean, scenario, progress=False).rx_power_dbm)


def test_faces_and_edges_come_from_the_disk_cache_in_a_new_process(tmp_path, monkeypatch):
    """A copy of a city with a duplicated triangle (as another process, or the next command, has
    it: nothing kept in memory) reads its planar faces, duplicates and edges from the disk cache,
    without computing them, and traces the same map to the bit as without the cache; a damaged
    entry is computed again; another content is another entry (the edges are keyed by the
    duplicate-free city, so the city without its duplicate shares them)."""
    import pickle

    from raytrace import tracer as tracer_module

    _use_cache(monkeypatch, tmp_path)
    box, city, scenario = _city_with_a_duplicate()
    monkeypatch.setenv("SINROUTE_NO_CACHE", "1")
    expected = trace(pickle.loads(pickle.dumps(city)), scenario, progress=False, return_paths=True)
    assert not (tmp_path / "cache").exists()
    monkeypatch.delenv("SINROUTE_NO_CACHE")
    first = trace(pickle.loads(pickle.dumps(city)), scenario, progress=False)
    entries = sorted((tmp_path / "cache" / "traced").glob("*.npz"))
    assert len(entries) == 2  # the faces (with the duplicates) and the edges

    def refuse(*args, **kwargs):
        raise AssertionError("computed again")

    for name in ("planar_faces", "city_wedges", "duplicate_faces"):
        monkeypatch.setattr(tracer_module, name, refuse)
    copy = pickle.loads(pickle.dumps(city))
    cached, cached_paths = trace(copy, scenario, progress=False, return_paths=True)
    clean, dropped, _ = copy.__dict__["_derived"]["tracer.faces"][1]
    assert dropped == 1 and clean.num_faces == city.num_faces - 1
    assert clean.report["duplicate_faces_dropped"] == 1
    for result in (first, cached):
        np.testing.assert_array_equal(result.rx_power_dbm, expected[0].rx_power_dbm)
    for name in ("tx", "rx", "power_dbm", "vertices_m", "delay_s"):
        assert np.array_equal(getattr(cached_paths, name), getattr(expected[1], name)), name
    monkeypatch.undo()
    _use_cache(monkeypatch, tmp_path)

    entries[0].write_bytes(entries[0].read_bytes()[:100])  # cut
    again = trace(pickle.loads(pickle.dumps(city)), scenario, progress=False)
    np.testing.assert_array_equal(again.rx_power_dbm, expected[0].rx_power_dbm)
    assert entries[0].stat().st_size > 100  # written again
    trace(box, scenario, progress=False)  # without the duplicate: another entry of faces; its edges
    assert len(list((tmp_path / "cache" / "traced").glob("*.npz"))) == 3  # are those of the clean copy


@pytest.mark.parametrize("damage", ["material as float", "normal of 2 columns", "big-endian tri_data",
                                    "offsets cut short", "edges emptied", "face index out of range"])
def test_stored_faces_or_edges_that_do_not_fit_the_city_are_computed_again(tmp_path, monkeypatch, damage):
    """An entry of the traced cache under the right names but with other dtypes, shapes or
    indices (edited, or of another layout) is not used: the trace computes them again, equal to
    a trace without the cache, and the entry is replaced by a good one. (An edit that keeps every
    array consistent, such as no edges at all with offsets to match, cannot be told from a city
    without edges; the key, a hash of the city's content, and the zip's checksums guard against
    accidents, not against forgery in the user's own cache.)"""
    import pickle

    _use_cache(monkeypatch, tmp_path)
    _, city, scenario = _city_with_a_duplicate()
    expected = trace(pickle.loads(pickle.dumps(city)), scenario, progress=False)
    entries = {}
    for entry in (tmp_path / "cache" / "traced").glob("*.npz"):
        with np.load(entry) as stored:
            entries["wedges" if "face_wedges" in stored.files else "faces"] = (entry, dict(stored))
    which, change = {
        "material as float": ("faces", lambda a: {**a, "material": a["material"].astype(float)}),
        "normal of 2 columns": ("faces", lambda a: {**a, "normal": a["normal"][:, :2]}),
        "big-endian tri_data": ("faces", lambda a: {**a, "tri_data": a["tri_data"].astype(">f8")}),
        "offsets cut short": ("wedges", lambda a: {**a, "face_wedge_offsets": a["face_wedge_offsets"][:-1]}),
        "edges emptied": ("wedges", lambda a: {k: v[:0] if k != "face_wedge_offsets" else v for k, v in a.items()}),
        "face index out of range": ("wedges", lambda a: {**a, "face_0": a["face_0"] + 10_000}),
    }[damage]
    entry, arrays = entries[which]
    np.savez(entry, **change(arrays))
    again = trace(pickle.loads(pickle.dumps(city)), scenario, progress=False)
    np.testing.assert_array_equal(again.rx_power_dbm, expected.rx_power_dbm)
    with np.load(entry) as stored:
        assert all(np.array_equal(stored[k], v) and stored[k].dtype == v.dtype for k, v in arrays.items())


def test_paths_are_clear_exactly_when_every_segment_is():
    """The obstruction test of whole paths, leg by leg from the receiver back (each leg only for
    the paths still clear), against every segment tested: the same answer, paths of 1 to 4 legs."""
    from maps.procedural import procedural_city
    from raytrace.rays import segments_blocked
    from raytrace.tracer import paths_clear

    city = procedural_city("pisa-like", seed=0)
    rng = np.random.default_rng(5)
    for legs in (1, 2, 3, 4):
        vertices = rng.uniform([0, 0, 2], [1000, 1000, 60], (3000, legs + 1, 3))
        starts, ends = vertices[:, :-1].reshape(-1, 3), vertices[:, 1:].reshape(-1, 3)
        every = ~segments_blocked(city, starts, ends).reshape(len(vertices), legs).any(axis=1)
        assert np.array_equal(paths_clear(city, vertices), every)
        assert 0 < every.sum() < len(every)  # some paths of each length blocked, some clear


def test_cell_averages_are_the_linear_mean_over_each_cells_points():
    """``samples_per_cell = k``: in free space each cell's power is the mean, in watts, of Friis'
    power at its k x k points (centred sub-cells); 1 is the centre's; the setting is recorded."""
    from dataclasses import replace

    scenario = _small_scenario(nx=4, ny=3, cell_m=60.0)
    centre = trace(empty_city(), scenario, progress=False)
    averaged = trace(empty_city(), replace(scenario, grid=replace(scenario.grid, samples_per_cell=3)), progress=False)
    assert averaged.rx_power_dbm.shape == centre.rx_power_dbm.shape
    assert averaged.meta["cell_average"]["samples_per_cell"] == 3 and averaged.meta["scenario"]["grid"]["samples_per_cell"] == 3
    offsets = (np.arange(3) - 1) * 20.0  # sub-cell centres of a 60 m cell
    for i, tx in enumerate(scenario.tx):
        expected = np.zeros((3, 4))
        for dy in offsets:
            for dx in offsets:
                gx, gy = np.meshgrid(scenario.grid.x_m + dx, scenario.grid.y_m + dy)
                d = np.sqrt((gx - tx.x_m) ** 2 + (gy - tx.y_m) ** 2 + (150.0 - tx.height_m) ** 2)
                expected += 10 ** ((tx.power_dbm - free_space_path_loss_db(d, scenario.radio.frequency_hz)) / 10) / 9
        np.testing.assert_allclose(averaged.rx_power_dbm[i], 10 * np.log10(expected), atol=1e-9)
    # near a station the average differs from the centre; far from it, barely
    assert np.max(np.abs(averaged.rx_power_dbm - centre.rx_power_dbm)) > 0.05
    with pytest.raises(InputError, match="samples_per_cell"):
        trace(empty_city(), replace(scenario, grid=replace(scenario.grid, samples_per_cell=2)), return_paths=True)


def test_samples_per_cell_is_checked_and_round_trips_through_toml(tmp_path):
    from raytrace.scenario import load_scenario, scenario_to_toml

    scenario = default_scenario()
    from dataclasses import replace

    path = tmp_path / "s.toml"
    path.write_text(scenario_to_toml(replace(scenario, grid=replace(scenario.grid, samples_per_cell=4))))
    assert load_scenario(path).grid.samples_per_cell == 4
    path.write_text(path.read_text().replace("samples_per_cell = 4", "samples_per_cell = 40"))
    with pytest.raises(InputError, match="grid.samples_per_cell: must be an integer from 1 to 16"):
        load_scenario(path)


def test_a_dual_polarised_receiver_takes_the_power_of_both_polarisations():
    """grid.polarization = "VH": the V and H receivers' maps, powers added (what Sionna RT's
    RadioMapSolver counts); after oblique reflections off walls turned to the grid the H part is
    real power a V antenna does not take. Paths and coherent sums, per antenna, are refused."""
    from dataclasses import replace

    from raytrace.scenario import TracerSettings, scenario_from_dict

    box = trimesh.creation.box([60.0, 20.0, 40.0])
    box.apply_transform(trimesh.transformations.rotation_matrix(np.radians(30), [0, 0, 1]))
    box.apply_translation([100.0, 100.0, 20.0])
    city = city_from_parts([(box, "concrete", 0), (ground_plane(-200.0, -200.0, 400.0, 400.0), "concrete", -1)], [40.0])
    base = Scenario(grid=Grid(x0_m=10.0, y0_m=10.0, nx=10, ny=10, cell_m=20.0, altitude_m=60.0),
                    tx=(Transmitter("a", 30.0, 150.0, 10.0, 0.0),), tracer=TracerSettings(max_reflections=2))
    maps = {p: trace(city, replace(base, grid=replace(base.grid, polarization=p)), progress=False).rx_power_dbm
            for p in ("V", "H", "VH")}
    h_reaches = np.isfinite(maps["H"])
    assert h_reaches.any() and (maps["H"][h_reaches] < maps["V"][h_reaches]).all()  # some cross-polarised power
    with np.errstate(divide="ignore"):
        expected = 10 * np.log10(10 ** (maps["V"] / 10) + 10 ** (maps["H"] / 10))
    np.testing.assert_allclose(maps["VH"], expected)
    assert (maps["VH"] >= maps["V"]).all()
    diffracting = replace(base, tracer=replace(base.tracer, diffraction=True))  # D, R-D, D-R take both too
    lit = {p: trace(city, replace(diffracting, grid=replace(base.grid, polarization=p)), progress=False).rx_power_dbm
           for p in ("V", "H", "VH")}
    with np.errstate(divide="ignore"):
        np.testing.assert_allclose(lit["VH"], 10 * np.log10(10 ** (lit["V"] / 10) + 10 ** (lit["H"] / 10)))
    vh = replace(base, grid=replace(base.grid, polarization="VH"))
    with pytest.raises(InputError, match="per receiving antenna"):
        trace(city, vh, progress=False, return_paths=True)
    with pytest.raises(InputError, match="incoherent"):
        trace(city, replace(vh, tracer=replace(vh.tracer, combine="coherent")), progress=False)
    with pytest.raises(InputError, match="tx"):
        scenario_from_dict({"tx": [{"name": "a", "x_m": 0.0, "y_m": 0.0, "polarization": "VH"}]})
    tx = [{"name": "a", "x_m": 0.0, "y_m": 0.0}]
    assert scenario_from_dict({"grid": {"polarization": "VH"}, "tx": tx}).grid.polarization == "VH"
