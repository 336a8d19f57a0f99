import numpy as np
import trimesh

from maps.city import city_from_parts
from maps.buildings import ground_plane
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


def _small_scenario(**grid):
    values = dict(x0_m=-200.0, y0_m=-150.0, nx=9, ny=7, cell_m=50.0, altitude_m=150.0)
    values.update(grid)
    return Scenario(grid=Grid(**values), tx=(Transmitter("a", 0.0, 0.0, 25.0, 23.0), Transmitter("b", 300.0, 100.0, 30.0, 10.0)))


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


def test_tx_below_a_roof_is_blocked_everywhere():
    city = _box_city(center=[0.0, 0.0, 30.0], size=[40.0, 40.0, 60.0])
    scenario = Scenario(grid=Grid(x0_m=-100, y0_m=-100, nx=5, ny=5, cell_m=50, altitude_m=150),
                        tx=(Transmitter("in", 0.0, 0.0, 25.0),))
    cm = trace(city, scenario, progress=False)
    assert np.all(np.isneginf(cm.rx_power_dbm))
    assert np.all(cm.serving == -1)
