import json

import numpy as np
import pytest

from infra.errors import InputError
from raytrace.channelmap import ChannelMap
from raytrace.physics import dbm_to_w

from .conftest import make_channel_map


def test_sinr_and_serving_by_hand():
    # 2 stations over a 1 x 3 grid: cell 0 only t0, cell 1 both equal, cell 2 none.
    power = np.array([[[-60.0, -70.0, -np.inf]], [[-np.inf, -70.0, -np.inf]]])
    cm = make_channel_map(power)
    noise_w = dbm_to_w(cm.noise_dbm)
    expected0 = 10 * np.log10(dbm_to_w(-60.0) / noise_w)
    expected1 = 10 * np.log10(dbm_to_w(-70.0) / (noise_w + dbm_to_w(-70.0)))
    np.testing.assert_allclose(cm.sinr_db[0, :2], [expected0, expected1])
    assert cm.sinr_db[0, 2] == -np.inf
    assert cm.serving.tolist() == [[0, 0, -1]]


def test_sinr_is_computed_in_linear_watts():
    # Three equal interferers at the noise level: SINR = P / (N + 2P) with P = N -> -4.77 dB.
    cm0 = make_channel_map(np.zeros((1, 1, 1)))
    p = cm0.noise_dbm
    cm = make_channel_map(np.full((3, 1, 1), p))
    assert cm.sinr_db[0, 0] == pytest.approx(-10 * np.log10(3.0), abs=1e-9)


def test_serving_is_strongest_station():
    rng = np.random.default_rng(3)
    power = rng.uniform(-110, -50, size=(4, 5, 6))
    cm = make_channel_map(power)
    np.testing.assert_array_equal(cm.serving, np.argmax(power, axis=0))
    # SINR of the serving station is the highest SINR of any station.
    p_w = dbm_to_w(power)
    sinr_each = p_w / (cm.noise_w + p_w.sum(axis=0) - p_w)
    np.testing.assert_allclose(cm.sinr_db, 10 * np.log10(sinr_each.max(axis=0)))


def test_save_load_round_trip(tmp_path):
    power = np.array([[[-60.0, -np.inf], [-75.5, -80.0]]])
    cm = make_channel_map(power, z_m=np.array([[150.0, 151.0], [152.0, 153.0]]), meta={"source": "x", "n": [1, 2]})
    path = cm.save(tmp_path / "m.npz")
    back = ChannelMap.load(path)
    for name in ("x_m", "y_m", "z_m", "rx_power_dbm", "tx_xyz_m", "tx_power_dbm"):
        np.testing.assert_array_equal(getattr(back, name), getattr(cm, name))
    assert back.tx_names.tolist() == cm.tx_names.tolist()
    assert back.meta == cm.meta
    assert back.noise_dbm == cm.noise_dbm
    with np.load(path) as raw:
        assert int(raw["schema_version"]) == 2
        assert "sinr_db" not in raw.files and "serving" not in raw.files  # derived, never stored
        assert json.loads(str(raw["meta"])) == {"source": "x", "n": [1, 2]}


def test_bad_shapes_are_input_errors():
    with pytest.raises(InputError, match="rx_power_dbm: has shape"):
        make_channel_map(np.zeros((2, 3, 4)), tx_names=["a"], tx_xyz_m=np.zeros((1, 3)), tx_power_dbm=[0.0])
    with pytest.raises(InputError, match="NaN"):
        make_channel_map(np.full((1, 2, 2), np.nan))


def test_load_rejects_other_files(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(InputError, match="bad.npz"):
        ChannelMap.load(bad)
    other = tmp_path / "other.npz"
    np.savez(other, a=np.zeros(3))
    with pytest.raises(InputError, match="schema_version"):
        ChannelMap.load(other)
