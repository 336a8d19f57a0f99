"""ITU-R P.526's knife-edge losses (raytrace.knife_edge), the closed forms the tracers' shadow is
judged by: J(nu) against its known values and P.526's approximation, and the multiple-edge
methods against one edge and against each other's reversal."""

import math

import numpy as np
import pytest

from raytrace.knife_edge import (
    bullington_loss_db,
    deygout_loss_db,
    edge_nu,
    epstein_peterson_loss_db,
    fresnel_loss_db,
    taut_string,
)

LAMBDA = 299_792_458.0 / 28e9
METHODS = (deygout_loss_db, epstein_peterson_loss_db, bullington_loss_db)


def test_the_fresnel_loss_has_its_known_values():
    assert fresnel_loss_db(0.0) == pytest.approx(20 * math.log10(2), abs=1e-9)  # 6.02 dB at grazing
    for nu in (5.0, 20.0, 50.0):  # deep shadow: 20 log10(sqrt(2) pi nu)
        assert fresnel_loss_db(nu) == pytest.approx(20 * math.log10(math.sqrt(2) * math.pi * nu), abs=0.05)
    lit = fresnel_loss_db(np.linspace(-6, -0.8, 2000))
    assert lit.min() == pytest.approx(-1.37, abs=0.01)  # the first Fresnel zone's gain, |E/E0| = 1.17
    assert lit.max() < 1.2  # then a ripple about 0 dB
    nu = np.linspace(-0.7, 20, 300)
    approx = 6.9 + 20 * np.log10(np.sqrt((nu - 0.1) ** 2 + 1) + nu - 0.1)  # P.526 eq. 31
    assert np.abs(fresnel_loss_db(nu) - approx).max() < 0.6


@pytest.mark.parametrize("height", [-3.0, 0.0, 2.0, 25.0])
def test_every_method_over_one_edge_is_the_fresnel_loss(height):
    tx, rx, edge = (0.0, 10.0), (700.0, 10.0), (200.0, 10.0 + height)
    expected = fresnel_loss_db(edge_nu(200.0, 500.0, height, LAMBDA))
    for method in METHODS:
        assert method([edge], tx, rx, LAMBDA) == pytest.approx(float(expected), abs=1e-9)


def test_an_edge_well_below_the_string_takes_nothing():
    tx, rx, main = (0.0, 20.0), (600.0, 2.0), (300.0, 30.0)
    low = (100.0, 5.0)  # tens of Fresnel zones below the rays
    for method in METHODS:
        assert method([low, main], tx, rx, LAMBDA) == pytest.approx(method([main], tx, rx, LAMBDA), abs=1e-6)
    assert taut_string([low, main], tx, rx) == [main]


def test_two_edges_cost_more_than_either_and_every_method_is_reciprocal():
    tx, rx, edges = (0.0, 20.0), (400.0, 5.0), [(150.0, 30.0), (220.0, 31.0)]
    one = max(m([e], tx, rx, LAMBDA) for m in (deygout_loss_db,) for e in edges)
    mirrored = [(400.0 - d, h) for d, h in edges]
    for method in METHODS:
        loss = method(edges, tx, rx, LAMBDA)
        assert loss >= one - 1e-9 or method is bullington_loss_db
        assert method(mirrored, (0.0, 5.0), (400.0, 20.0), LAMBDA) == pytest.approx(loss, abs=1e-6)
    assert deygout_loss_db(edges, tx, rx, LAMBDA) > one + 3  # the second edge adds its own loss
    assert bullington_loss_db(edges, tx, rx, LAMBDA) < deygout_loss_db(edges, tx, rx, LAMBDA)


def test_edges_outside_the_path_are_refused():
    with pytest.raises(ValueError):
        deygout_loss_db([(-5.0, 3.0)], (0.0, 0.0), (10.0, 0.0), LAMBDA)
    with pytest.raises(ValueError):
        bullington_loss_db([(5.0, float("nan"))], (0.0, 0.0), (10.0, 0.0), LAMBDA)
