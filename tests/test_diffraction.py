"""Edge diffraction (UTD) against closed forms and the other tracers' paths.

The half-plane against Sommerfeld's exact solution; the transition function against the Fresnel
integrals and its asymptotic series; the compiled lossy wedge coefficients against the formulas
written out; a knife edge through the tracer against the Fresnel integral; the total field
continuous across the shadow and reflection boundaries of a building corner; reciprocity; a corner's single diffracted path against the coefficient written
out; candidates against exhaustive enumeration; InSite's own diffracted paths on Rosslyn; the
switch in scenarios, InSite projects and outputs; and the traces without diffraction unchanged.
"""

import collections
from dataclasses import replace

import numpy as np
import pytest
import trimesh
from scipy.special import fresnel

from maps.city import city_from_parts
from maps.materials import MATERIALS, fixed_material
from raytrace.diffraction import candidate_wedges
from raytrace.edges import city_wedges
from raytrace.faces import planar_faces
from raytrace.physics import free_space_path_loss_db, wavelength_m
from raytrace.rays import tolerance_m
from raytrace.reflection import fresnel_half_space, utd_wedge_coefficients
from raytrace.scenario import Grid, RxPoint, Scenario, TracerSettings, Transmitter, default_scenario
from raytrace.specular import candidate_sequences
from raytrace.tracer import diffracted_paths, trace

from .conftest import SHARED
from .test_specular import _town

FREQUENCY_HZ = 28e9
K = 2 * np.pi / wavelength_m(FREQUENCY_HZ)
PEC = fixed_material("pec", 1.0, 1e7)  # |R| = 1 - 1e-3
ROSSLYN = SHARED / "data" / "insite" / "lasseufpa__5gm-rwi-simulation" / "example" / "2018_02_04_insiteproject_ita"
LA = SHARED / "data" / "insite" / "jmoraispk__DeepMIMO" / "la_3p5ghz"


def _pairs_off_own_faces(faces, wedges):
    """Every (wedge, face) pair but a wedge with one of its own two faces: (wedge (m,), face (m,))."""
    pair_w, pair_f = (v.ravel() for v in np.meshgrid(np.arange(wedges.num_wedges), np.arange(faces.num_faces)))
    keep = (pair_f != wedges.face_0[pair_w]) & (pair_f != wedges.face_n[pair_w])
    return pair_w[keep], pair_f[keep]


def _python_frames(kind, faces, wedges, tx, wedge, face):
    """(before, after, tx distance, frame): what :func:`raytrace.diffraction.diffraction_points`
    hands its kernels for candidates (``wedge``, ``face``) of ``kind`` from ``tx`` (the faces before
    and after the edge, -1 for none; the transmitter's signed distance from the face before it), and
    ``frame(s)``, candidate s's :func:`~raytrace.diffraction._candidate_frame` run as Python."""
    from raytrace import diffraction

    none = np.full(len(wedge), -1)
    before, after = (face, none) if kind == "R-D" else (none, face) if kind == "D-R" else (none, none)
    sources, distance = np.tile(tx, (len(wedge), 1)), np.zeros(len(wedge))
    if kind == "R-D":  # the transmitter's image in the face before the edge
        distance = faces.normal[face] @ tx - faces.offset_m[face]
        sources = tx - 2.0 * distance[:, None] * faces.normal[face]
    out = np.empty(diffraction._FRAME_SIZE)

    def frame(s):
        diffraction._candidate_frame.py_func(s, wedge, before, after, sources, wedges.origin_m, wedges.direction,
                                             wedges.length_m, distance, wedges.normal_0, wedges.normal_n,
                                             faces.normal, faces.offset_m, faces.lo_m, faces.hi_m, out)
        return out

    return before, after, distance, frame


def _fresnel_from_minus_infinity(a):
    """int_{-inf}^{a} e^{-j t^2} dt."""
    s, c = fresnel(a * np.sqrt(2 / np.pi))
    return np.sqrt(np.pi / 2) * ((0.5 + c) - 1j * (0.5 + s))


def _sommerfeld_half_plane(rho, phi, phi_prime, soft):
    """Exact total field of a plane wave e^{jk rho cos(phi - phi')} on a perfectly conducting
    half-plane along phi = 0 (Sommerfeld), e^{j omega t}."""
    def u(xi):
        return (np.exp(0.25j * np.pi) / np.sqrt(np.pi) * np.exp(1j * K * rho * np.cos(xi))
                * _fresnel_from_minus_infinity(np.sqrt(2 * K * rho) * np.cos(xi / 2)))
    return u(phi - phi_prime) + (-1 if soft else 1) * u(phi + phi_prime)


@pytest.mark.parametrize("soft", [True, False])
@pytest.mark.parametrize("phi_prime_deg", [20.0, 60.0, 100.0, 140.0])
@pytest.mark.parametrize("rho_m", [0.3, 30.0])
def test_half_plane_equals_sommerfeld_from_deep_shadow_to_lit(soft, phi_prime_deg, rho_m):
    """UTD total field (incident and reflected plane waves where they exist, plus the diffracted
    cylindrical wave, L = rho) of a perfectly conducting half-plane (n = 2) against the exact
    solution, over every observation angle: lit, both boundaries and the deep shadow."""
    phi_prime = np.radians(phi_prime_deg)
    phi = np.linspace(0.01, 2 * np.pi - 0.01, 4001)
    r = -1.0 if soft else 1.0
    total = np.where(np.abs(phi - phi_prime) < np.pi, np.exp(1j * K * rho_m * np.cos(phi - phi_prime)), 0)
    total = total + np.where(phi + phi_prime < np.pi, r * np.exp(1j * K * rho_m * np.cos(phi + phi_prime)), 0)
    total = total + np.where(phi + phi_prime > 3 * np.pi, r * np.exp(1j * K * rho_m * np.cos(phi + phi_prime)), 0)
    d_soft, d_hard = utd_wedge_coefficients(phi, phi_prime, 2.0, np.pi / 2, rho_m, FREQUENCY_HZ)
    total = total + (d_soft if soft else d_hard) * np.exp(-1j * K * rho_m) / np.sqrt(rho_m)
    exact = _sommerfeld_half_plane(rho_m, phi, phi_prime, soft)
    exact_db, utd_db = 20 * np.log10(np.abs(exact)), 20 * np.log10(np.abs(total))
    shown = exact_db > -60  # the soft field vanishes on the screen itself
    assert exact_db[shown].min() < -15  # the deep shadow is in the sweep
    assert np.max(np.abs(utd_db - exact_db)[shown]) < 0.5


def _wedge_series(rho, phi, phi_prime, n, soft):
    from raytrace.knife_edge import wedge_series_field

    return wedge_series_field(K * rho, phi, phi_prime, n, soft)


@pytest.mark.parametrize("soft", [True, False])
@pytest.mark.parametrize("phi_prime_deg", [30.0, 100.0])
def test_right_angled_wedge_equals_the_eigenfunction_series(soft, phi_prime_deg):
    """A perfectly conducting building corner (n = 1.5), 0.3 m (28 wavelengths) from the edge:
    the UTD total field against the exact series, over the whole exterior."""
    n, rho = 1.5, 0.3
    phi_prime = np.radians(phi_prime_deg)
    phi = np.linspace(0.02, n * np.pi - 0.02, 1501)
    r = -1.0 if soft else 1.0
    total = np.where(np.abs(phi - phi_prime) < np.pi, np.exp(1j * K * rho * np.cos(phi - phi_prime)), 0)
    total = total + np.where(phi + phi_prime < np.pi, r * np.exp(1j * K * rho * np.cos(phi + phi_prime)), 0)
    total = total + np.where(phi + phi_prime > (2 * n - 1) * np.pi,
                             r * np.exp(1j * K * rho * np.cos(phi + phi_prime - 2 * n * np.pi)), 0)
    d_soft, d_hard = utd_wedge_coefficients(phi, phi_prime, n, np.pi / 2, rho, FREQUENCY_HZ)
    total = total + (d_soft if soft else d_hard) * np.exp(-1j * K * rho) / np.sqrt(rho)
    exact_db = 20 * np.log10(np.abs(_wedge_series(rho, phi, phi_prime, n, soft)))
    shown = exact_db > -50
    assert exact_db[shown].min() < -25
    np.testing.assert_allclose(20 * np.log10(np.abs(total))[shown], exact_db[shown], atol=0.5)


def _knife_edge_city(apex_z_m=50.0, half_angle_deg=0.9, depth_m=2000.0, half_length_m=20000.0):
    """A perfectly conducting ridge along y with its sharp edge (exterior angle 358.2 deg) at
    x = 0, z = ``apex_z_m``: a knife edge."""
    from shapely.geometry import Polygon

    w = depth_m * np.tan(np.radians(half_angle_deg))
    prism = trimesh.creation.extrude_polygon(Polygon([(0, 0), (-w, -depth_m), (w, -depth_m)]), 2 * half_length_m)
    prism.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))  # extruded along y
    prism.apply_translation([0, half_length_m, apex_z_m])
    return city_from_parts([(prism, "pec", 0)], [depth_m], custom_materials={"pec": PEC})


@pytest.mark.parametrize("polarization", ["V", "H"])
def test_knife_edge_through_the_tracer_equals_the_fresnel_integral(polarization):
    """Transmitter and receivers 500 m either side of the edge, the receivers from 6 m above the
    edge's line of sight (lit, nu = -2.6) to 30 m below it (nu = 13, -35 dB): line of sight and
    diffracted path summed coherently against E / E0 = (1 + j) / 2 int_nu^inf e^{-j pi t^2 / 2} dt."""
    city = _knife_edge_city()
    wedges = city_wedges(city, planar_faces(city))
    assert np.isclose(wedges.n, 2.0, atol=0.02).sum() == 1  # the ridge (the other edges are right angles)
    d1 = d2 = 500.0
    dz = np.linspace(6.0, -30.0, 37)
    scenario = Scenario(grid=Grid(polarization=polarization),
                        tx=(Transmitter("a", -d1, 0.0, 50.0, 0.0, polarization=polarization),),
                        rx=tuple(RxPoint(d2, 0.0, 50.0 + z) for z in dz),
                        tracer=TracerSettings(max_reflections=0, diffraction=True, combine="coherent"))
    cm, paths = trace(city, scenario, progress=False, return_paths=True)
    assert collections.Counter(paths.interactions) == {"D": 37, "": int((dz > 0).sum())}
    relative_db = cm.rx_power_dbm[0, 0] + free_space_path_loss_db(np.hypot(d1 + d2, dz), FREQUENCY_HZ)
    nu = -dz * d1 / (d1 + d2) * np.sqrt(2 / wavelength_m(FREQUENCY_HZ) * (1 / d1 + 1 / d2))
    s, c = fresnel(nu)
    knife_db = 20 * np.log10(np.abs((1 + 1j) / 2 * ((0.5 - c) - 1j * (0.5 - s))))
    assert knife_db.min() < -34
    np.testing.assert_allclose(relative_db, knife_db, atol=0.5)


def _corner_city(material="concrete"):
    """A 40 x 40 x 60 m block with a corner at the origin: the 0-face on y = 0 (facing -y), the
    n-face on x = 0 (facing -x). No ground."""
    box = trimesh.creation.box([40.0, 40.0, 60.0])
    box.apply_translation([20.0, 20.0, 30.0])
    return city_from_parts([(box, material, 0)], [60.0])


def _field(paths, num_rx):
    """Complex sum (num_rx,) of every path's amplitude (power and phase of the PathSet)."""
    amplitude = np.sqrt(10 ** (paths.power_dbm / 10)) * np.exp(1j * np.radians(paths.phase_deg))
    return np.bincount(paths.rx, amplitude.real, num_rx) + 1j * np.bincount(paths.rx, amplitude.imag, num_rx)


@pytest.mark.parametrize("polarization", ["V", "H"])
def test_total_field_is_continuous_across_the_shadow_and_reflection_boundaries(polarization):
    """A lossy corner lit from (30, -40): the line of sight ends at the incident shadow boundary
    (x = -30, y = 40), the reflection off the 0-face at the reflection boundary (x = -30, y = -40).
    The field of every path summed, extrapolated to each boundary from either side (receivers
    0.3 and 0.6 mm off it; the line of sight and the reflection interfere in fringes a centimetre
    apart): the diffracted field fills the jump of geometrical optics (the whole line of sight, or
    the reflection's dB) to within 0.5 dB."""
    city = _corner_city()
    offsets = np.array([-6e-4, -3e-4, 3e-4, 6e-4])
    ys = np.concatenate([40.0 + offsets, -40.0 + offsets])
    scenario = Scenario(grid=Grid(polarization=polarization),
                        tx=(Transmitter("a", 30.0, -40.0, 10.0, 0.0, polarization=polarization),),
                        rx=tuple(RxPoint(-30.0, float(y), 10.0) for y in ys),
                        tracer=TracerSettings(max_reflections=1, diffraction=True, combine="coherent"))
    _, paths = trace(city, scenario, progress=False, return_paths=True)
    los = np.isin(np.arange(8), paths.rx[paths.interactions == ""])
    reflected = np.isin(np.arange(8), paths.rx[paths.interactions == "R"])
    assert los.tolist() == [True, True, False, False, True, True, True, True]
    assert reflected.tolist() == [False, False, False, False, True, True, False, False]

    def jump_db(field):
        below, above = 2 * field[1] - field[0], 2 * field[2] - field[3]  # linear extrapolation to the boundary
        return abs(20 * np.log10(max(abs(above), 1e-300) / max(abs(below), 1e-300)))

    total = _field(paths, 8)
    geometric = _field(replace_paths(paths, paths.interactions != "D"), 8)
    for side in (slice(0, 4), slice(4, 8)):
        assert jump_db(total[side]) < 0.5
        assert jump_db(geometric[side]) > 1.0  # what the diffracted field makes up for


def replace_paths(paths, keep):
    """The PathSet's paths ``keep`` (bool mask) only, for the fields above."""
    from raytrace.paths import PathSet

    vertices = [paths.vertices(i) for i in np.flatnonzero(keep)]
    sizes = [len(v) for v in vertices]
    return PathSet(tx=paths.tx[keep], rx=paths.rx[keep], interactions=paths.interactions[keep],
                   vertices_m=np.concatenate(vertices) if vertices else np.zeros((0, 3)),
                   vertex_offsets=np.r_[0, np.cumsum(sizes)].astype(np.int64), power_dbm=paths.power_dbm[keep],
                   phase_deg=paths.phase_deg[keep], delay_s=paths.delay_s[keep],
                   arrival_theta_deg=paths.arrival_theta_deg[keep], arrival_phi_deg=paths.arrival_phi_deg[keep],
                   departure_theta_deg=paths.departure_theta_deg[keep],
                   departure_phi_deg=paths.departure_phi_deg[keep])


@pytest.mark.parametrize("polarization, soft", [("V", True), ("H", False)])
def test_a_building_corner_gives_the_keller_point_and_the_utd_gain(polarization, soft):
    """Around the vertical corner of a concrete block, no line of sight, no reflection: one
    diffracted path, its point on the edge where both rays make the same angle with it, and its
    gain |D|^2 (s + s') / (s s') (lambda / 4 pi (s + s'))^2, soft for V (along the edge), hard for H."""
    city = _corner_city()
    tx, rx = np.array([30.0, -40.0, 10.0]), np.array([-30.0, 60.0, 25.0])
    scenario = Scenario(grid=Grid(polarization=polarization),
                        tx=(Transmitter("a", *tx, 0.0, polarization=polarization),), rx=(RxPoint(*rx),),
                        tracer=TracerSettings(max_reflections=0, diffraction=True))
    _, paths = trace(city, scenario, progress=False, return_paths=True)
    corner = [i for i in range(paths.num_paths) if np.allclose(paths.vertices(i)[1][:2], 0.0, atol=1e-9)]
    assert len(corner) == 1 and paths.interactions[corner[0]] == "D"
    d_tx, d_rx = np.hypot(*tx[:2]), np.hypot(*rx[:2])
    z = tx[2] + (rx[2] - tx[2]) * d_tx / (d_tx + d_rx)  # the unfolded straight line
    q = paths.vertices(corner[0])[1]
    assert q[2] == pytest.approx(z, abs=1e-9)
    s_in, s_out = np.linalg.norm(q - tx), np.linalg.norm(rx - q)
    assert (q[2] - tx[2]) / s_in == pytest.approx((rx[2] - q[2]) / s_out, abs=1e-12)  # Keller's cone
    # the coefficient written out: phi from the 0-face (y = 0, pointing +x) towards -y
    phi_prime = np.arctan2(-tx[1], tx[0])
    phi = np.arctan2(-rx[1], rx[0]) % (2 * np.pi)
    beta0 = np.arccos(abs(q[2] - tx[2]) / s_in)
    eta = MATERIALS["concrete"].complex_relative_permittivity(FREQUENCY_HZ)

    def mean_r(psi_a, psi_b):
        ra = fresnel_half_space(eta, np.arccos(np.sin(beta0) * abs(np.sin(psi_a))))
        rb = fresnel_half_space(eta, np.arccos(np.sin(beta0) * abs(np.sin(psi_b))))
        return (ra[0] + rb[0]) / 2, (ra[1] + rb[1]) / 2

    r0, rn = mean_r(phi_prime, phi), mean_r(1.5 * np.pi - phi, 1.5 * np.pi - phi_prime)
    d = utd_wedge_coefficients(phi, phi_prime, 1.5, beta0, s_in * s_out * np.sin(beta0) ** 2 / (s_in + s_out),
                               FREQUENCY_HZ, r0, rn)[0 if soft else 1]
    length = s_in + s_out
    expected_db = (-free_space_path_loss_db(length, FREQUENCY_HZ) + 20 * np.log10(abs(d))
                   + 10 * np.log10(length / (s_in * s_out)))
    assert paths.power_dbm[corner[0]] == pytest.approx(expected_db, abs=0.05)  # E also has a small cross part
    assert np.all(paths.power_dbm <= -free_space_path_loss_db(paths.length_m, FREQUENCY_HZ) + 1e-9)




def test_the_transition_function_equals_the_fresnel_integrals_and_its_asymptotic_series():
    """F(x) / sqrt(x), compiled (a series and a continued fraction on either side of x = 6.25,
    the fraction's depth changing at x = 16, 36; F's asymptotic series from x = 100), against
    scipy's Fresnel integrals where they keep their digits (x <= 100), its value at 0, the
    continued fraction beyond x = 100 (two ways of computing it agree), and the first five terms of
    the asymptotic series at large x, where 1/2 - C(v) cancels:
    F(x) = 1 + j/(2x) - 3/(4x^2) - j 15/(8x^3) + 105/(16x^4) + ..."""
    from raytrace.reflection import _erfcx_diagonal, utd_transition, utd_transition_over_sqrt

    edges = np.array([6.25, 16.0, 36.0, 100.0])
    x = np.concatenate([[0.0, 1e-12, 1e-6], np.linspace(0.01, 100.0, 2001), edges * (1 - 1e-12), edges,
                        edges * (1 + 1e-12)])
    s, c = fresnel(np.sqrt(2 * x / np.pi))
    expected = 2j * np.exp(1j * x) * np.sqrt(np.pi / 2) * ((0.5 - c) - 1j * (0.5 - s))
    np.testing.assert_allclose(utd_transition_over_sqrt(x), expected, rtol=1e-12, atol=0)
    assert utd_transition_over_sqrt(0.0) == pytest.approx(np.sqrt(np.pi) * np.exp(0.25j * np.pi), abs=1e-15)
    large = np.logspace(4, 9, 51)
    series = 1 + 1j / (2 * large) - 3 / (4 * large ** 2) - 15j / (8 * large ** 3) + 105 / (16 * large ** 4)
    np.testing.assert_allclose(utd_transition(large), series, rtol=1e-14, atol=0)
    beyond = np.concatenate([[100.0, 100.0 * (1 + 1e-12)], np.geomspace(100.0, 1e7, 400)])
    fraction = [1j * np.sqrt(np.pi) * np.exp(-0.25j * np.pi) * _erfcx_diagonal(np.sqrt(v)) for v in beyond]
    np.testing.assert_allclose(utd_transition_over_sqrt(beyond), fraction, rtol=2e-15, atol=0)
    assert utd_transition_over_sqrt(x.reshape(-1, 3)[:2]).shape == (2, 3)


def test_the_compiled_wedge_coefficients_are_the_slab_and_utd_formulas():
    """A lossy wedge's (D_s, D_h) as the tracer computes them (one compiled pass) against the
    formulas written out with the numpy coefficients: slab and half-space faces, each face at
    Luebbers' grazing angles of the path and of the reverse path, averaged."""
    from raytrace.reflection import lossy_wedge_coefficients, slab_coefficients

    rng = np.random.default_rng(3)
    p = 500
    n = rng.choice([1.5, 1.75, 2.0], p)
    phi_prime, phi = rng.uniform(0.01, 1.0, p) * n * np.pi, rng.uniform(0.0, 1.0, p) * n * np.pi
    cos_beta, distance = rng.uniform(0.0, 0.99, p), rng.uniform(0.1, 300.0, p)
    eta = np.array([5.24 - 0.44j, 6.31 - 0.9j, 3.0 - 0.05j])
    thickness = np.array([0.0, 0.1, 0.3])
    m0, mn = rng.integers(0, 3, p), rng.integers(0, 3, p)
    lam = wavelength_m(FREQUENCY_HZ)
    soft, hard = np.empty(p, dtype=complex), np.empty(p, dtype=complex)
    lossy_wedge_coefficients(phi, phi_prime, n, cos_beta, distance, m0, mn, eta, thickness, lam, soft, hard)
    sin_beta = np.sqrt(1 - cos_beta ** 2)

    def face(m, psi):
        theta = np.arccos(np.clip(sin_beta * np.abs(np.sin(psi)), 0, 1))
        out = [np.empty(p, dtype=complex), np.empty(p, dtype=complex)]
        for i in range(p):
            if thickness[m[i]]:
                pair = slab_coefficients(eta[m[i]], theta[i], thickness[m[i]], FREQUENCY_HZ)[0]
            else:
                pair = fresnel_half_space(eta[m[i]], theta[i])
            out[0][i], out[1][i] = pair
        return out

    def mean(a, b):
        return (a[0] + b[0]) / 2, (a[1] + b[1]) / 2

    r0 = mean(face(m0, phi_prime), face(m0, phi))
    rn = mean(face(mn, n * np.pi - phi), face(mn, n * np.pi - phi_prime))
    d_soft, d_hard = utd_wedge_coefficients(phi, phi_prime, n, np.arccos(cos_beta), distance, FREQUENCY_HZ, r0, rn)
    np.testing.assert_allclose(soft, d_soft, rtol=1e-12)
    np.testing.assert_allclose(hard, d_hard, rtol=1e-12)
    assert np.all(np.abs(soft - hard) > 0) and np.all(np.isfinite(soft))


def _one_link(a, b, **tracer):
    return Scenario(grid=Grid(x0_m=b[0], y0_m=b[1], nx=1, ny=1, cell_m=1.0, altitude_m=b[2]),
                    tx=(Transmitter("a", a[0], a[1], a[2], 0.0),), tracer=TracerSettings(**tracer))


def test_swapping_tx_and_rx_gives_the_same_diffracted_paths():
    """D, R-D and D-R paths off lossy concrete and brick: each path one way is a path the other
    way (R-D becomes D-R) with the same gain."""
    city = _town()
    rng = np.random.default_rng(3)
    matched = found = 0
    for _ in range(5):
        a = np.r_[rng.uniform(-150, 150, 2), rng.uniform(5, 40)]
        b = np.r_[rng.uniform(-150, 150, 2), rng.uniform(5, 40)]
        runs = [trace(city, _one_link(p, q, max_reflections=1, diffraction=True, rays_per_tx=200_000), progress=False,
                      return_paths=True)[1] for p, q in ((a, b), (b, a))]
        keyed = []
        for paths in runs:
            table = {}
            for i in np.flatnonzero(np.char.find(paths.interactions.astype(str), "D") >= 0):
                table[tuple(np.round(paths.vertices(i), 6).ravel())] = paths.power_dbm[i]
            keyed.append(table)
        forward, backward = keyed
        reverse = {tuple(np.asarray(k).reshape(-1, 3)[::-1].ravel()): v for k, v in backward.items()}
        common = set(forward) & set(reverse)
        for key in common:
            assert forward[key] == pytest.approx(reverse[key], abs=1e-6)
        matched += len(common)
        found += max(len(forward), len(reverse))
    # a D-R path's candidate comes from rays on the Keller cone, its reverse R-D's from rays
    # bounced off the face: now and then one side misses a path the other finds
    assert matched > 30 and matched >= 0.9 * found


@pytest.mark.parametrize("turned", [False, True])
def test_keller_cone_rays_lie_on_the_cone_and_are_numpys_to_the_bit(turned):
    """The compiled Keller cone directions are numpy's broadcast sum to the bit, unit, at the
    incident ray's angle to the edge, and outside the wedge; each sample's own offset turns its
    rays by that fraction of a step."""
    from raytrace.diffraction import _CONE_MARGIN_RAD, keller_cone_directions

    city = _town()
    wedges = city_wedges(city, planar_faces(city))
    rng = np.random.default_rng(3)
    wedge = rng.integers(0, wedges.num_wedges, 200)
    incident = rng.normal(size=(200, 3))
    incident /= np.linalg.norm(incident, axis=1, keepdims=True)
    offset = rng.uniform(0.0, 1.0, 200) if turned else 0.5
    ours = keller_cone_directions(wedges, wedge, incident, 24, offset)
    e = wedges.direction[wedge]
    cos_beta = np.einsum("ij,ij->i", incident, e)
    sin_beta = np.sqrt(np.maximum(0.0, 1.0 - cos_beta ** 2))
    steps = np.arange(24)[None, :] + np.broadcast_to(offset, (200,))[:, None]
    phi = _CONE_MARGIN_RAD + (np.pi * wedges.n[wedge] - 2.0 * _CONE_MARGIN_RAD)[:, None] * steps / 24
    around = (np.cos(phi)[..., None] * wedges.tangent_0[wedge][:, None]
              + np.sin(phi)[..., None] * wedges.normal_0[wedge][:, None])
    assert np.array_equal(ours, cos_beta[:, None, None] * e[:, None] + sin_beta[:, None, None] * around)
    np.testing.assert_allclose(np.linalg.norm(ours, axis=2), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("qkj,qj->qk", ours, e), np.repeat(cos_beta[:, None], 24, axis=1), atol=1e-12)
    front = np.maximum(np.einsum("qkj,qj->qk", ours, wedges.normal_0[wedge]), np.einsum("qkj,qj->qk", ours, wedges.normal_n[wedge]))
    assert np.all(front > -1e-12)  # every ray leaves the wedge (in front of one of its faces)


def test_cone_rays_made_for_embree_hit_what_first_faces_finds():
    """The Keller-cone rays made in the ray engine's frame in one pass hit exactly the faces
    :func:`first_faces` finds for the same rays given as arrays."""
    from raytrace.diffraction import cone_first_faces, keller_cone_directions
    from raytrace.rays import first_faces

    city = _town()
    wedges = city_wedges(city, planar_faces(city))
    rng = np.random.default_rng(6)
    sample = rng.choice(len(wedges.sample_m), 300, replace=False)
    wedge = wedges.sample_wedge[sample]
    incident = wedges.sample_m[sample] - np.array([-120.0, 10.0, 30.0])
    incident /= np.linalg.norm(incident, axis=1, keepdims=True)
    offset = rng.uniform(0.0, 1.0, 300)
    ray, tri = cone_first_faces(city, wedges, wedges.sample_m[sample], wedge, incident, offset, 24)
    directions = keller_cone_directions(wedges, wedge, incident, 24, offset).reshape(-1, 3)
    expected = first_faces(city, np.repeat(wedges.sample_m[sample], 24, axis=0), directions)
    assert len(ray) > 1000
    assert np.array_equal(ray, expected[0]) and np.array_equal(tri, expected[1])


def test_candidates_find_the_paths_exhaustive_enumeration_finds():
    """Candidates of the town against every wedge (D) and every (face, wedge) pair (R-D, D-R)."""
    city = _town()
    faces, tolerance = planar_faces(city), tolerance_m(city)
    wedges = city_wedges(city, faces)
    assert wedges.num_wedges == 24  # 12 edges a block, less the 4 it stands on (ground in front of a face)
    reflective = np.ones(faces.num_faces, dtype=bool)
    rng = np.random.default_rng(1)
    rx = np.column_stack([rng.uniform(-150, 150, 150), rng.uniform(-150, 150, 150), rng.uniform(2, 80, 150)])
    every_wedge = np.arange(wedges.num_wedges)
    pair_w, pair_f = _pairs_off_own_faces(faces, wedges)
    for tx in (np.array([0.0, 0.0, 12.0]), np.array([-120.0, 10.0, 5.0])):
        face_pairs = candidate_sequences(city, faces, tx, 2, 100_000, reflective, tolerance)[1]
        d, rd, dr = candidate_wedges(city, faces, wedges, tx, reflective, face_pairs, True, tolerance)
        for kind, found, everything, share in (("D", (d, d), (every_wedge, every_wedge), 1.0),
                                               ("R-D", (rd[:, 1], rd[:, 0]), (pair_w, pair_f), 1.0),
                                               ("D-R", (dr[:, 0], dr[:, 1]), (pair_w, pair_f), 0.95)):
            sets = []
            for wedge, face in (found, everything):
                index, receivers, _, _ = diffracted_paths(city, faces, wedges, tx, rx, kind, wedge, face, tolerance)
                sets.append(set(zip(wedge[index], face[index], receivers)))
            assert len(sets[1]) > 100, kind
            assert sets[0] <= sets[1] and len(sets[0]) >= share * len(sets[1]), kind


@pytest.mark.parametrize("kind", ["D", "R-D", "D-R"])
def test_the_receiver_tree_skips_only_receivers_no_diffracted_path_reaches(kind):
    """diffraction_points with the receiver tree (any leaf size) finds exactly the points of
    testing every (candidate, receiver) pair, in the same order (candidate, then receiver): also
    where the fill pass walks the tree again, for candidates with paths in more leaves than the
    count pass keeps (one receiver a leaf)."""
    from raytrace.diffraction import LEAVES_KEPT, diffraction_points
    from raytrace.receivers import ReceiverTree, receiver_tree

    city = _town()
    faces, tol = planar_faces(city), tolerance_m(city)
    wedges = city_wedges(city, faces)
    rng = np.random.default_rng(4)
    rx = np.column_stack([rng.uniform(-150, 150, 90), rng.uniform(-150, 150, 90), rng.uniform(2, 80, 90)])
    rx[:30, 2] = 40.0  # some flat boxes too
    n = len(rx)
    # one leaf whose box is far larger than the town: never skipped, so every pair is tested
    every_pair = ReceiverTree(np.arange(n), np.full((1, 3), -1e9), np.full((1, 3), 1e9), np.array([0]),
                              np.array([n]), np.array([-1]), np.array([-1]))
    every_wedge = np.arange(wedges.num_wedges)
    wedge, face = (every_wedge, np.full(wedges.num_wedges, -1)) if kind == "D" else _pairs_off_own_faces(faces, wedges)
    ways = np.zeros(2, dtype=np.int64)
    for tx in (np.array([0.0, 0.0, 12.0]), np.array([-120.0, 10.0, 5.0])):
        expected = diffraction_points(faces, wedges, tx, rx, kind, wedge, face, tol, every_pair)
        assert len(expected[0]) > 20
        assert np.all(np.diff(expected[0] * n + expected[1]) > 0)  # by candidate, then receiver
        per_candidate = np.bincount(expected[0])
        ways += [(per_candidate > LEAVES_KEPT).sum(), ((per_candidate > 0) & (per_candidate <= LEAVES_KEPT)).sum()]
        for leaf in (n, 16, 4, 1):
            found = diffraction_points(faces, wedges, tx, rx, kind, wedge, face, tol, receiver_tree(rx, leaf))
            assert all(np.array_equal(a, b) for a, b in zip(found, expected)), leaf
    # with one receiver a leaf, both ways of the fill pass: the kept leaves alone, and the tree again
    assert (ways >= 2).all(), ways


@pytest.mark.parametrize("kind", ["D", "R-D", "D-R"])
def test_the_compiled_kernel_skips_only_pairs_the_full_test_rejects(kind):
    """What the kernel skips without the full test of a (candidate, receiver) pair (the tree's
    boxes, the leaves' vector pre-test) the full test, run as Python, rejects too: every pair
    tested one by one gives exactly the kernel's points."""
    from raytrace import diffraction

    city = _town()
    faces, tol = planar_faces(city), tolerance_m(city)
    wedges = city_wedges(city, faces)
    rng = np.random.default_rng(5)
    rx = np.column_stack([rng.uniform(-150, 150, 60), rng.uniform(-150, 150, 60), rng.uniform(2, 80, 60)])
    wedge, face = _pairs_off_own_faces(faces, wedges)
    if kind == "D":
        wedge, face = np.arange(wedges.num_wedges), np.full(wedges.num_wedges, -1)
    for tx in (np.array([0.0, 0.0, 12.0]), np.array([-120.0, 10.0, 5.0])):
        index, rx_index, points = diffraction.diffraction_points(faces, wedges, tx, rx, kind, wedge, face, tol)
        found = {(int(s), int(r)): p for s, r, p in zip(index, rx_index, points)}
        assert len(found) > 20
        before, after, distance, frame_of = _python_frames(kind, faces, wedges, tx, wedge, face)
        # candidates with a path and as many without, every receiver of each tested in Python
        with_path = np.unique(index)
        rest = np.setdiff1d(np.arange(len(wedge)), with_path)
        without = rng.choice(rest, min(len(rest), len(with_path)), replace=False)
        one = np.empty((2 if kind != "D" else 1, 3))
        for s in np.concatenate([with_path, without]):
            frame = frame_of(s)
            reaches = frame[11] > tol and distance[s] * frame[31] >= 0  # not from behind the face (R-D)
            for r in range(len(rx)):
                hit = reaches and diffraction._diffraction_point.py_func(
                    frame, r, wedge[s], before[s], after[s], rx, wedges.normal_0, wedges.normal_n, faces.normal,
                    faces.offset_m, faces.lo_m, faces.hi_m, faces.tri_offsets, faces.tri_data, tol, one)
                assert hit == ((s, r) in found), (s, r)
                if hit:
                    np.testing.assert_array_equal(one, found[(s, r)])


@pytest.mark.parametrize("kind", ["R-D", "D-R"])
def test_a_box_skipped_whole_holds_no_receiver_with_a_path(kind, monkeypatch):
    """The tree's box test (:func:`raytrace.diffraction._box_has_no_path`, with its bound of the
    reflection point) never skips a box in which a receiver has a path: receivers spread over each
    skipped box (its corners, its centre, random points) all fail the full test. And it skips boxes
    the other bounds keep, by the reflection's bound alone."""
    from raytrace import diffraction

    city = _town()
    faces, tol = planar_faces(city), tolerance_m(city)
    wedges = city_wedges(city, faces)
    rng = np.random.default_rng(11)
    wedge, face = _pairs_off_own_faces(faces, wedges)
    before, after, distance, frame_of = _python_frames(kind, faces, wedges, np.array([0.0, 0.0, 12.0]), wedge, face)
    one = np.empty((2, 3))
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=float)
    skipped = by_bounce = with_path = 0
    for s in rng.choice(len(wedge), 150, replace=False):
        frame = frame_of(s)
        if frame[11] <= tol or distance[s] * frame[31] < 0:
            continue
        for _ in range(12):
            lo = np.array([rng.uniform(-150, 130), rng.uniform(-150, 130), rng.uniform(0, 70)])
            hi = lo + rng.uniform(1, 60, 3) * rng.choice([0.1, 1.0], 3)
            rx = np.vstack([lo + corners * (hi - lo), (lo + hi) / 2, lo + rng.uniform(0, 1, (30, 3)) * (hi - lo)])
            reached = [diffraction._diffraction_point.py_func(
                frame, r, wedge[s], before[s], after[s], rx, wedges.normal_0, wedges.normal_n, faces.normal,
                faces.offset_m, faces.lo_m, faces.hi_m, faces.tri_offsets, faces.tri_data, tol, one)
                for r in range(len(rx))]
            with_path += any(reached)
            if diffraction._box_has_no_path.py_func(frame, wedge[s], before[s], after[s], wedges.normal_0,
                                                    wedges.normal_n, tol, lo, hi):
                skipped += 1
                assert not any(reached), (s, lo, hi)
                with monkeypatch.context() as patch:  # the same test without the reflection's bound
                    patch.setattr(diffraction, "_bounces_off_face", lambda *args: False)
                    by_bounce += not diffraction._box_has_no_path.py_func(frame, wedge[s], before[s], after[s],
                                                                          wedges.normal_0, wedges.normal_n, tol, lo, hi)
    assert with_path > 20 and skipped > 100 and by_bounce > 20


def test_receivers_inside_buildings_get_no_diffracted_path():
    city = _corner_city()
    scenario = Scenario(grid=Grid(x0_m=-30.0, y0_m=-30.0, nx=4, ny=4, cell_m=20.0, altitude_m=10.0),
                        tx=(Transmitter("a", -20.0, -50.0, 10.0, 0.0),),
                        tracer=TracerSettings(max_reflections=1, diffraction=True))
    cm = trace(city, scenario, progress=False)
    inside = cm.blocked
    assert inside.sum() == 4 and np.all(np.isneginf(cm.rx_power_dbm[0][inside]))
    assert np.isfinite(cm.rx_power_dbm[0][~inside]).all()  # the diffracted field reaches behind the block


def test_without_diffraction_the_trace_is_unchanged_and_with_it_only_adds_paths():
    """Off is the default and traces what the tracer traced before; on keeps every specular path
    (same points, same gains) and adds D, R-D and D-R; a layered trace equals its layers alone."""
    from maps.procedural import procedural_city

    assert TracerSettings().diffraction is False
    city = procedural_city("pisa-like", seed=0)
    base = default_scenario()
    grid = replace(base.grid, x0_m=100.0, y0_m=100.0, nx=5, ny=4, cell_m=200.0, altitude_m=30.0)
    off_scenario = replace(base, grid=grid, tx=base.tx[:2])
    on_scenario = replace(off_scenario, tracer=replace(off_scenario.tracer, diffraction=True))
    off, off_paths = trace(city, off_scenario, progress=False, return_paths=True)
    on, on_paths = trace(city, on_scenario, progress=False, return_paths=True)
    assert "D" not in "".join(off_paths.interactions)
    assert {"D", "R-D", "D-R"} <= set(on_paths.interactions)
    assert on.meta["tracer"]["mechanisms"] == ["los", "specular x2", "diffraction x1 (UTD: D, R-D, D-R)"]
    assert off.meta["tracer"]["mechanisms"] == ["los", "specular x2"] and "diffracted_paths" not in off.meta
    specular = np.char.find(on_paths.interactions.astype(str), "D") < 0
    assert specular.sum() == off_paths.num_paths
    np.testing.assert_allclose(on_paths.power_dbm[specular], off_paths.power_dbm, atol=1e-9)
    gain = np.zeros(2 * grid.nx * grid.ny)
    np.add.at(gain, on_paths.tx[specular] * grid.nx * grid.ny + on_paths.rx[specular],
              10 ** (on_paths.power_dbm[specular] / 10))
    with np.errstate(divide="ignore"):
        np.testing.assert_allclose(10 * np.log10(gain).reshape(off.rx_power_dbm.shape), off.rx_power_dbm, atol=1e-9)
    assert np.all(on.rx_power_dbm >= off.rx_power_dbm - 1e-9)
    assert np.isfinite(on.rx_power_dbm).sum() > np.isfinite(off.rx_power_dbm).sum()  # shadowed cells filled
    layered = trace(city, replace(on_scenario, grid=replace(grid, altitudes_m=(30.0, 60.0))), progress=False)
    high = trace(city, replace(on_scenario, grid=replace(grid, altitude_m=60.0)), progress=False)
    np.testing.assert_allclose(layered.rx_power_dbm[:, 0], on.rx_power_dbm, atol=1e-9)
    np.testing.assert_allclose(layered.rx_power_dbm[:, 1], high.rx_power_dbm, atol=1e-9)


def test_diffracted_paths_go_through_the_p2m_paths_files(tmp_path):
    from raytrace.insite import write_insite_outputs
    from raytrace.paths import read_paths_p2m

    city = _corner_city()
    scenario = Scenario(grid=Grid(x0_m=-60.0, y0_m=-60.0, nx=3, ny=3, cell_m=40.0, altitude_m=10.0),
                        tx=(Transmitter("a", 30.0, -40.0, 12.0, 0.0),),
                        tracer=TracerSettings(max_reflections=1, diffraction=True))
    cm, paths = trace(city, scenario, progress=False, return_paths=True)
    write_insite_outputs(cm, tmp_path / "p2m", paths=paths)
    back = read_paths_p2m(next((tmp_path / "p2m").glob("*.paths.*.p2m")))
    assert sorted(back.interactions) == sorted(paths.interactions) and "D" in set(back.interactions)
    np.testing.assert_allclose(np.sort(back.power_dbm), np.sort(paths.power_dbm), atol=1e-4)
    assert "max_wedge_diffractions 1" in next((tmp_path / "p2m").glob("*.setup")).read_text()


def _project_with_setup(folder, setup_text):
    """A copy of the LA project in ``folder`` (geometry linked) with another .setup."""
    folder.mkdir(parents=True)
    for name in ("buildings.city", "roads.city", "newTerrain.ter", "insite.txrx"):
        (folder / name).symlink_to(LA / "insite" / name)
    (folder / "insite.setup").write_text(setup_text)
    return folder


def test_an_insite_project_traces_diffraction_when_it_asks_for_it(tmp_path):
    from raytrace.insite_project import load_insite_project

    setup = (LA / "insite" / "insite.setup").read_text()
    assert "max_wedge_diffractions 0" in setup
    _, scenario, info = load_insite_project(_project_with_setup(tmp_path / "none", setup))
    assert not scenario.tracer.diffraction and not any("diffraction" in n for n in info["notes"])
    asked = setup.replace("max_wedge_diffractions 0", "max_wedge_diffractions 2")
    _, scenario, info = load_insite_project(_project_with_setup(tmp_path / "two", asked))
    assert scenario.tracer.diffraction and scenario.tracer.max_diffractions == 1
    assert any("asks for 2 wedge diffractions" in n for n in info["notes"])
    assert any("diffraction traced" in n for n in info["notes"])
    _, scenario, info = load_insite_project(ROSSLYN)  # an InSite 3.2 .setup without the key
    assert not scenario.tracer.diffraction
    assert any("no max_wedge_diffractions" in n for n in info["notes"])
    _, scenario, _ = load_insite_project(ROSSLYN, max_diffractions=1)
    assert scenario.tracer.diffraction


def _distance_to_wedges(point, wedges):
    t = np.clip(np.einsum("ij,ij->i", point - wedges.origin_m, wedges.direction), 0.0, wedges.length_m)
    return np.linalg.norm(wedges.origin_m + t[:, None] * wedges.direction - point, axis=1)


def test_rosslyn_diffracted_paths_match_insites_on_the_edges_of_its_geometry():
    """InSite's Tx-D-Rx paths of the Rosslyn export, against sinroute's to the same receivers (the
    paths file's own, which the export's .txrx and cars do not match: they were regenerated for
    another run, so the diffractions off cars have no geometry here). On every edge of the
    project's buildings, our diffraction point lies within 1 m of InSite's and the power within a
    few dB (InSite also applies the 60 GHz oxygen absorption, about 1.5 dB at 100 m, which the
    line-of-sight paths of the same receivers show)."""
    from raytrace.insite_project import load_insite_project
    from raytrace.paths import read_paths_p2m
    from raytrace.tracer import ground_elevation_m

    city, scenario, _ = load_insite_project(ROSSLYN, max_reflections=1, max_diffractions=1)
    insite = read_paths_p2m(ROSSLYN / "outputFilesExample" / "model.paths.t001_01.r002.p2m")
    receivers = np.array([insite.vertices(np.flatnonzero(insite.rx == r)[0])[-1] for r in range(10)])
    heights = receivers[:, 2] - ground_elevation_m(city, receivers[:, :2])
    scenario = replace(scenario, rx=tuple(RxPoint(x, y, h) for (x, y, _), h in zip(receivers, heights)))
    _, paths = trace(city, scenario, progress=False, return_paths=True)
    wedges = city_wedges(city, planar_faces(city))
    diffracted = np.flatnonzero(insite.interactions == "D")
    assert len(diffracted) == 18
    on_buildings, differences = 0, []
    for i in diffracted:
        point = insite.vertices(i)[1]
        if _distance_to_wedges(point, wedges).min() > 0.01:
            continue  # off a car of the other run
        on_buildings += 1
        ours = np.flatnonzero((paths.rx == insite.rx[i]) & (paths.interactions == "D"))
        distance = [np.linalg.norm(paths.vertices(j)[1] - point) for j in ours]
        assert min(distance) < 1.0
        differences.append(paths.power_dbm[ours[int(np.argmin(distance))]] - insite.power_dbm[i])
    assert on_buildings == 4
    assert np.median(np.abs(differences)) < 3.0
