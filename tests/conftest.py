import os
import tempfile
from pathlib import Path

import numpy as np
import pytest

from raytrace.channelmap import ChannelMap
from raytrace.physics import thermal_noise_dbm

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
# the tests' city cache (infra.cache) lives in a folder of their own, never the user's
os.environ["SINROUTE_CACHE_DIR"] = tempfile.mkdtemp(prefix="sinroute-test-cache-")


def make_channel_map(rx_power_dbm, cell_m=50.0, **kwargs) -> ChannelMap:
    """A hand-made ChannelMap over a regular grid from a (num_tx, ny, nx) power array [dBm], or a
    layered one from (num_tx, nz, ny, nx) (give ``altitude_m``)."""
    rx_power_dbm = np.asarray(rx_power_dbm, dtype=float)
    num_tx, ny, nx = rx_power_dbm.shape[0], rx_power_dbm.shape[-2], rx_power_dbm.shape[-1]
    defaults = dict(
        x_m=cell_m / 2 + cell_m * np.arange(nx),
        y_m=cell_m / 2 + cell_m * np.arange(ny),
        z_m=150.0,
        rx_power_dbm=rx_power_dbm,
        tx_names=[f"t{i}" for i in range(num_tx)],
        tx_xyz_m=np.zeros((num_tx, 3)),
        tx_power_dbm=np.full(num_tx, 23.0),
        frequency_hz=28e9,
        bandwidth_hz=400e6,
        noise_figure_db=3.0,
        noise_dbm=thermal_noise_dbm(400e6, 3.0),
        meta={"source": "test"},
    )
    defaults.update(kwargs)
    return ChannelMap(**defaults)


@pytest.fixture
def small_scenario_toml(tmp_path) -> Path:
    """A 6 x 5 grid version of the paper's scenario, quick to trace."""
    path = tmp_path / "small.toml"
    path.write_text(
        """
[grid]
x0_m = 100.0
y0_m = 100.0
nx = 6
ny = 5
cell_m = 150.0
altitude_m = 150.0

[[tx]]
name = "a"
x_m = 170.0
y_m = 210.0

[[tx]]
name = "b"
x_m = 810.0
y_m = 160.0

[[tx]]
name = "c"
x_m = 520.0
y_m = 480.0
"""
    )
    return path


@pytest.fixture(scope="session")
def traced_map(tmp_path_factory):
    """8 x 6 cells of 100 m over the pisa-like city, four stations: a small but real map."""
    from maps.procedural import procedural_city
    from raytrace.scenario import Grid, Scenario, Transmitter
    from raytrace.tracer import trace

    scenario = Scenario(grid=Grid(x0_m=100, y0_m=100, nx=8, ny=6, cell_m=100, altitude_m=150),
                        tx=(Transmitter("a", 170, 210), Transmitter("b", 810, 160), Transmitter("c", 520, 480),
                            Transmitter("d", 200, 600)))
    path = tmp_path_factory.mktemp("maps") / "traced.npz"
    trace(procedural_city("pisa-like", seed=0), scenario, progress=False).save(path)
    return str(path)
