"""Reflection coefficients against their closed-form limits (ITU-R P.2040)."""

import numpy as np
import pytest

from maps.materials import MATERIALS
from raytrace.reflection import fresnel_half_space, slab_coefficients

THETA = np.radians(np.linspace(0.0, 89.0, 90))


def test_normal_incidence():
    eps = 7.0
    r_te, r_tm = fresnel_half_space(eps, 0.0)
    expected = (1 - np.sqrt(eps)) / (1 + np.sqrt(eps))
    assert r_te == pytest.approx(expected) and r_tm == pytest.approx(-expected)


def test_grazing_incidence_reflects_everything():
    eta = MATERIALS["paper_concrete"].complex_relative_permittivity(28e9)
    r_te, r_tm = fresnel_half_space(eta, np.radians(89.999))
    assert r_te == pytest.approx(-1.0, abs=1e-3) and r_tm == pytest.approx(-1.0, abs=1e-3)


def test_brewster_angle_for_a_lossless_half_space():
    eps = 5.24
    _, r_tm = fresnel_half_space(eps, np.arctan(np.sqrt(eps)))
    assert abs(r_tm) < 1e-12


def test_lossless_half_space_conserves_energy_and_losses_only_absorb():
    r_te, r_tm = fresnel_half_space(4.0, THETA)
    assert np.all(np.abs(r_te) <= 1) and np.all(np.abs(r_tm) <= 1)
    eta = MATERIALS["concrete"].complex_relative_permittivity(28e9)
    r_te_lossy, r_tm_lossy = fresnel_half_space(eta, THETA)
    assert np.all(np.abs(r_te_lossy) <= 1) and np.all(np.abs(r_tm_lossy) <= 1)


def test_vanishing_slab_reflects_nothing():
    (r_te, r_tm), (t_te, t_tm) = slab_coefficients(5.24 - 0.3j, THETA, 0.0, 28e9)
    np.testing.assert_allclose(np.abs(r_te), 0, atol=1e-12)
    np.testing.assert_allclose(np.abs(t_te), 1, atol=1e-12)


def test_thick_lossy_slab_is_the_half_space():
    eta = MATERIALS["concrete"].complex_relative_permittivity(28e9)
    (r_te, r_tm), (t_te, _) = slab_coefficients(eta, THETA, 2.0, 28e9)
    h_te, h_tm = fresnel_half_space(eta, THETA)
    np.testing.assert_allclose(r_te, h_te, atol=1e-9)
    np.testing.assert_allclose(r_tm, h_tm, atol=1e-9)
    assert np.all(np.abs(t_te) < 1e-6)


@pytest.mark.parametrize("thickness_m", [0.003, 0.05, 0.1, 0.3])
def test_lossless_slab_conserves_energy(thickness_m):
    (r_te, r_tm), (t_te, t_tm) = slab_coefficients(6.31, THETA, thickness_m, 28e9)
    np.testing.assert_allclose(np.abs(r_te) ** 2 + np.abs(t_te) ** 2, 1.0, atol=1e-12)
    np.testing.assert_allclose(np.abs(r_tm) ** 2 + np.abs(t_tm) ** 2, 1.0, atol=1e-12)


def test_half_wave_slab_is_transparent_at_normal_incidence():
    eps, frequency = 4.0, 28e9
    wavelength_in_slab = 299_792_458.0 / frequency / np.sqrt(eps)
    (r_te, _), (t_te, _) = slab_coefficients(eps, 0.0, wavelength_in_slab / 2, frequency)
    assert abs(r_te) < 1e-12 and abs(t_te) == pytest.approx(1.0)
