"""Knife-edge diffraction loss over a terrain or building profile, after ITU-R P.526.

The closed forms a tracer's shadow is judged by (``scripts/judge_shadow.py``): the loss of one
knife edge, the Fresnel integral J(nu) of P.526 section 4.1 (exact for a thin screen in the
paraxial region, where it equals the exact half-plane solution for either polarisation), and the
three classical methods P.526 gives for several edges: Deygout's (main edge, then the sub-paths
either side, recursively), Epstein and Peterson's (each edge of the profile's taut string between
its neighbours) and Bullington's (one equivalent edge where the steepest rays from both ends meet);
and the exact total field of a plane wave on a perfectly conducting wedge of any angle (a
building's corner), the eigenfunction series (:func:`wedge_series_field`).

A profile is a list of edges (distance from the transmitter along the path [m], height [m]) in a
vertical plane through both ends; heights and ends share one datum. Losses are in dB, positive.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import fresnel, jv

#: Below this nu an edge takes nothing from the field in Deygout's and Epstein and Peterson's
#: methods (P.526: J(nu) holds for nu > -0.78, where it is about 0 dB).
NU_NEGLIGIBLE = -0.78


def fresnel_loss_db(nu) -> np.ndarray:
    """J(nu) [dB] of P.526 (eq. 26 and 27): -20 log10 |(1 + j)/2 int_nu^inf exp(-j pi t^2 / 2) dt|,
    6.02 dB at grazing (nu = 0), about 12.95 + 20 log10 nu deep in the shadow, negative (a gain of
    up to 1.2 dB) in the lit region's first Fresnel zones."""
    s, c = fresnel(np.asarray(nu, dtype=float))
    return -20.0 * np.log10(np.hypot(1.0 - c - s, c - s) / 2.0)


def edge_nu(d_before_m: float, d_after_m: float, h_m: float, wavelength_m: float) -> float:
    """nu of an edge ``h_m`` above the line between its two neighbours, ``d_before_m`` and
    ``d_after_m`` from them (P.526 eq. 26: h sqrt(2 / lambda (1/d1 + 1/d2)))."""
    return h_m * math.sqrt(2.0 / wavelength_m * (1.0 / d_before_m + 1.0 / d_after_m))


def _height_above_line(a: tuple, b: tuple, p: tuple) -> float:
    """Height of p above the straight line from a to b, at p's distance."""
    return p[1] - (a[1] + (b[1] - a[1]) * (p[0] - a[0]) / (b[0] - a[0]))


def _checked(edges, tx, rx) -> list[tuple[float, float]]:
    tx, rx = (float(tx[0]), float(tx[1])), (float(rx[0]), float(rx[1]))
    if not (all(map(math.isfinite, (*tx, *rx))) and rx[0] > tx[0]):
        raise ValueError("the receiver must lie beyond the transmitter, at finite coordinates")
    inside = sorted((float(d), float(h)) for d, h in edges)
    if not all(math.isfinite(d) and math.isfinite(h) and tx[0] < d < rx[0] for d, h in inside):
        raise ValueError("every edge must lie strictly between the transmitter and the receiver")
    return inside


def _main_edge(edges, a, b, wavelength_m) -> tuple[int, float]:
    """Index and nu of the edge of largest nu between a and b (-1, -inf with none)."""
    best, best_nu = -1, -math.inf
    for i, p in enumerate(edges):
        nu = edge_nu(p[0] - a[0], b[0] - p[0], _height_above_line(a, b, p), wavelength_m)
        if nu > best_nu:
            best, best_nu = i, nu
    return best, best_nu


def deygout_loss_db(edges, tx, rx, wavelength_m: float) -> float:
    """Deygout's method (P.526 section 4.5.1's construction, recursive): the edge of largest nu
    between tx and rx takes J(nu); the sub-paths tx-edge and edge-rx are treated alike; edges of
    nu below :data:`NU_NEGLIGIBLE` stop the recursion. Over one edge, J(nu) itself."""
    edges = _checked(edges, tx, rx)
    total = 0.0
    pending = [((float(tx[0]), float(tx[1])), (float(rx[0]), float(rx[1])), edges, True)]
    while pending:  # each sub-path holds fewer edges than its parent: at most len(edges) rounds
        a, b, inside, first = pending.pop()
        if not inside:
            continue
        i, nu = _main_edge(inside, a, b, wavelength_m)
        if nu <= NU_NEGLIGIBLE and not first:
            continue
        total += float(fresnel_loss_db(nu))
        pending.append((a, inside[i], inside[:i], False))
        pending.append((inside[i], b, inside[i + 1:], False))
    return total


def taut_string(edges, tx, rx) -> list[tuple[float, float]]:
    """The edges a string stretched from tx to rx over the profile rests on (its upper convex
    hull), in order."""
    points = [(float(tx[0]), float(tx[1])), *_checked(edges, tx, rx), (float(rx[0]), float(rx[1]))]
    hull: list[tuple[float, float]] = []
    for p in points:
        while len(hull) >= 2 and _height_above_line(hull[-2], p, hull[-1]) <= 0.0:
            hull.pop()
        hull.append(p)
    return hull[1:-1]


def epstein_peterson_loss_db(edges, tx, rx, wavelength_m: float) -> float:
    """Epstein and Peterson's method: each edge of the taut string takes J(nu) of its height
    above the line joining its neighbours on the string (ends included). With no edge on the
    string (line of sight clears every edge), the edge of largest nu, as for one edge."""
    string = taut_string(edges, tx, rx)
    if not string:
        _, nu = _main_edge(_checked(edges, tx, rx), tx, rx, wavelength_m)
        return float(fresnel_loss_db(nu)) if nu > -math.inf else 0.0
    points = [(float(tx[0]), float(tx[1])), *string, (float(rx[0]), float(rx[1]))]
    total = 0.0
    for a, p, b in zip(points, points[1:], points[2:]):
        total += float(fresnel_loss_db(edge_nu(p[0] - a[0], b[0] - p[0], _height_above_line(a, b, p), wavelength_m)))
    return total


def bullington_loss_db(edges, tx, rx, wavelength_m: float) -> float:
    """Bullington's method (P.526 section 4.5's general method): the steepest ray from tx over the
    profile and the steepest from rx meet at one equivalent edge, of loss J(nu); with line of
    sight over every edge, the edge of largest nu."""
    edges = _checked(edges, tx, rx)
    tx, rx = (float(tx[0]), float(tx[1])), (float(rx[0]), float(rx[1]))
    if not edges:
        return 0.0
    d = rx[0] - tx[0]
    slope_tx = max((h - tx[1]) / (x - tx[0]) for x, h in edges)
    slope_rx = max((h - rx[1]) / (rx[0] - x) for x, h in edges)
    slope_los = (rx[1] - tx[1]) / d
    if slope_tx <= slope_los:  # line of sight: the edge that comes closest
        _, nu = _main_edge(edges, tx, rx, wavelength_m)
        return float(fresnel_loss_db(nu))
    # tx[1] + slope_tx * x = rx[1] + slope_rx * (d - x)
    x = (rx[1] + slope_rx * d - tx[1]) / (slope_tx + slope_rx)
    apex = (tx[0] + x, tx[1] + slope_tx * x)
    return float(fresnel_loss_db(edge_nu(x, d - x, _height_above_line(tx, rx, apex), wavelength_m)))


def wedge_series_field(k_rho: float, phi, phi_prime: float, n: float, soft: bool) -> np.ndarray:
    """Exact total field (complex, incident amplitude 1) of a plane wave on a perfectly conducting
    wedge of exterior angle n pi (faces at phi = 0 and n pi; ``phi``, ``phi_prime`` [rad] from the
    0-face), at ``k_rho`` (wavenumber x distance from the edge): the eigenfunction series in Bessel
    functions of order m / n, summed to well past k rho (each term beyond it is vanishingly small).
    ``soft``: the field vanishes on the faces (E parallel to the edge); else its normal derivative."""
    if not (math.isfinite(k_rho) and 0 < k_rho <= 1e6 and 1.0 <= n <= 2.0):
        raise ValueError("k_rho must be in (0, 1e6] and n in [1, 2]")
    phi = np.atleast_1d(np.asarray(phi, dtype=float))
    m = np.arange(1 if soft else 0, int(k_rho * n + 60 * n))
    order = m / n
    terms = jv(order, k_rho) * 1j ** order
    if soft:
        return 4 / n * np.sum(terms[:, None] * np.sin(order[:, None] * phi_prime) * np.sin(order[:, None] * phi), axis=0)
    weight = np.where(m == 0, 1.0, 2.0)
    return 2 / n * np.sum((weight * terms)[:, None] * np.cos(order[:, None] * phi_prime) * np.cos(order[:, None] * phi),
                          axis=0)
