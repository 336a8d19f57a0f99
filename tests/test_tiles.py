"""Tiled traces (raytrace.tiles): equal to the untiled trace when each tile's geometry holds the
city, the reach and crop rules, and the command line."""

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from infra.errors import InputError
from maps.procedural import procedural_city
from raytrace.channelmap import ChannelMap
from raytrace.rays import tolerance_m
from raytrace.scenario import Transmitter, default_scenario
from raytrace.tiles import crop_city, crop_mask, tile_tasks, trace_tiled
from raytrace.tracer import trace


@pytest.fixture(scope="module")
def city():
    return procedural_city("pisa-like", seed=0)


def _scenario(layers=None, depth=1):
    scenario = default_scenario()
    grid = replace(scenario.grid, nx=11, ny=9, cell_m=90.0, x0_m=45.0, y0_m=60.0, altitudes_m=layers)
    return replace(scenario, grid=grid, tracer=replace(scenario.tracer, max_reflections=depth, rays_per_tx=20_000))


@pytest.mark.parametrize("layers", [None, (40.0, 120.0)])
def test_tiled_equals_untiled_when_the_margin_holds_the_city(city, layers):
    scenario = _scenario(layers, depth=2)
    whole = trace(city, scenario, progress=False)
    tiled = trace_tiled(city, scenario, 4, margin_m=2000.0, progress=False)
    assert tiled.rx_power_dbm.shape == whole.rx_power_dbm.shape
    assert np.array_equal(np.isfinite(whole.rx_power_dbm), np.isfinite(tiled.rx_power_dbm))
    both = np.isfinite(whole.rx_power_dbm)
    assert np.abs(whole.rx_power_dbm[both] - tiled.rx_power_dbm[both]).max() <= 0.01
    assert np.array_equal(whole.serving, tiled.serving)
    assert np.array_equal(whole.blocked, tiled.blocked) and np.allclose(whole.z_m, tiled.z_m)
    assert np.allclose(whole.tx_xyz_m, tiled.tx_xyz_m) and np.array_equal(whole.x_m, tiled.x_m)
    assert tiled.meta["tiles"]["count"] == 3 * 3 and tiled.meta["scenario"] == scenario.to_dict()


def test_a_tile_keeps_the_geometry_around_it_and_its_transmitters(city):
    scenario = _scenario()
    tasks = tile_tasks(city, scenario, 4, 50.0, tolerance_m(city))
    assert all(t["city"].num_faces < city.num_faces for t in tasks)
    for task in tasks:
        lo = np.asarray(task["city"].mesh.triangles)[:, :, :2].max(axis=1)
        grid = task["scenario"].grid
        tx = np.array([[t.x_m, t.y_m] for t in task["scenario"].tx])
        low = np.minimum(grid.x_m.min() - 45.0, tx[:, 0].min()) - 50.0
        assert (lo[:, 0] >= low - 1e-9).all()  # nothing entirely west of the box
    box = crop_city(city, crop_mask(city, np.array([0.0, 0.0]), np.array([100.0, 100.0])))
    assert 0 < box.num_faces < city.num_faces and box.crs == city.crs


def test_far_transmitters_are_left_out_of_a_tile(city):
    scenario = _scenario()
    far = Transmitter("far", 60_000.0, 400.0, 25.0, 23.0)  # 60 km away: below noise - 40 dB in free space
    scenario = replace(scenario, tx=(*scenario.tx, far))
    tasks = tile_tasks(city, scenario, 6, 100.0, tolerance_m(city))
    assert all(len(t["scenario"].tx) == 5 for t in tasks)
    tiled = trace_tiled(city, scenario, 6, margin_m=100.0, progress=False)
    assert np.isneginf(tiled.rx_power_dbm[-1]).all() and tiled.num_tx == 6


def test_bad_tile_arguments(city):
    with pytest.raises(InputError, match="--tile-cells: must be an integer from 2"):
        trace_tiled(city, _scenario(), 1)
    with pytest.raises(InputError, match="--tile-margin-m"):
        trace_tiled(city, _scenario(), 4, margin_m=float("nan"))


def test_trace_tile_cells_on_the_command_line(tmp_path):
    scenario = tmp_path / "s.toml"
    from raytrace.scenario import scenario_to_toml

    scenario.write_text(scenario_to_toml(_scenario(depth=0)))
    run = [sys.executable, "-m", "sinroute.cli", "trace", "--city", "pisa-like", "--scenario", str(scenario)]
    done = subprocess.run([*run, "--out", str(tmp_path / "t.npz"), "--tile-cells", "5", "--serial"],
                          capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    subprocess.run([*run, "--out", str(tmp_path / "w.npz")], check=True, capture_output=True, cwd=tmp_path)
    tiled, whole = ChannelMap.load(tmp_path / "t.npz"), ChannelMap.load(tmp_path / "w.npz")
    both = np.isfinite(whole.rx_power_dbm)
    assert np.abs(whole.rx_power_dbm[both] - tiled.rx_power_dbm[both]).max() <= 0.01
    assert json.loads(done.stdout)["out"].endswith("t.npz")
    bad = subprocess.run([*run, "--out", str(tmp_path / "x.npz"), "--serial"], capture_output=True, text=True)
    assert bad.returncode == 2 and "--serial: only with --tile-cells" in bad.stderr
    assert not (tmp_path / "x.npz").exists()


def test_tiles_with_diffraction_equal_the_untiled_trace(city):
    """The shared candidates feed the R-D candidates too (rays bounced once)."""
    scenario = _scenario(depth=1)
    scenario = replace(scenario, grid=replace(scenario.grid, nx=6, ny=5, altitude_m=30.0),
                       tracer=replace(scenario.tracer, diffraction=True))
    whole = trace(city, scenario, progress=False)
    tiled = trace_tiled(city, scenario, 3, margin_m=2000.0, progress=False)
    assert np.array_equal(np.isfinite(whole.rx_power_dbm), np.isfinite(tiled.rx_power_dbm))
    both = np.isfinite(whole.rx_power_dbm)
    assert np.abs(whole.rx_power_dbm[both] - tiled.rx_power_dbm[both]).max() <= 0.01
