import numpy as np
import pytest

from raytrace.physics import (
    dbm_to_w,
    free_space_path_loss_db,
    thermal_noise_dbm,
    w_to_dbm,
    wavelength_m,
)


def test_free_space_loss_28ghz_100m():
    assert free_space_path_loss_db(100.0, 28e9) == pytest.approx(101.39, abs=0.005)


@pytest.mark.parametrize("distance_m", [1.0, 37.5, 1000.0, 12345.0])
@pytest.mark.parametrize("frequency_hz", [3.5e9, 28e9, 60e9])
def test_free_space_loss_is_friis(distance_m, frequency_hz):
    lam = 299_792_458.0 / frequency_hz
    friis_gain = (lam / (4 * np.pi * distance_m)) ** 2
    np.testing.assert_allclose(free_space_path_loss_db(distance_m, frequency_hz), -10 * np.log10(friis_gain))


def test_loss_grows_6db_per_doubling():
    loss = free_space_path_loss_db(np.array([100.0, 200.0, 400.0]), 28e9)
    np.testing.assert_allclose(np.diff(loss), 20 * np.log10(2.0))


def test_noise_floor_400mhz_3db():
    assert thermal_noise_dbm(400e6, 3.0, 290.0) == pytest.approx(-84.95, abs=0.006)
    # the rounded -174 dBm/Hz convention differs by 0.03 dB
    assert -174 + 10 * np.log10(400e6) + 3 == pytest.approx(-84.98, abs=0.005)


def test_dbm_w_round_trip_and_zero():
    values = np.array([-120.0, -30.0, 0.0, 23.0, 30.0])
    np.testing.assert_allclose(w_to_dbm(dbm_to_w(values)), values)
    assert dbm_to_w(30.0) == pytest.approx(1.0)
    assert dbm_to_w(-np.inf) == 0.0
    assert w_to_dbm(0.0) == -np.inf


def test_wavelength():
    assert wavelength_m(28e9) == pytest.approx(0.010707, rel=1e-4)
