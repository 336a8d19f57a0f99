"""Reflection and transmission coefficients of a material, for the specular tracer.

Pure functions on numpy arrays. ``eta`` is the complex relative permittivity
eps_r - j sigma / (eps_0 omega) (ITU-R P.2040 eq. 9b, :meth:`maps.materials.Material.complex_relative_permittivity`);
``theta_rad`` the angle of incidence from the surface normal. TE: electric field perpendicular
to the plane of incidence; TM: parallel to it.

- :func:`fresnel_half_space`: the interface of two half-spaces (air and the material),
  ITU-R P.2040 eqs. (31a, b), for the paper's concrete treated as a half-space.
- :func:`slab_coefficients`: a single layer of thickness d in air, ITU-R P.2040 eqs. (37)-(39):
  multiple reflections inside the slab summed, as Sionna RT's and InSite's materials are slabs.
"""

from __future__ import annotations

import numpy as np

from .physics import wavelength_m


def _root(eta, theta_rad):
    """sqrt(eta - sin^2 theta), the branch with non-positive imaginary part (waves decay in a lossy medium)."""
    root = np.sqrt(np.asarray(eta, dtype=complex) - np.sin(theta_rad) ** 2 + 0j)
    return np.where(root.imag > 0, -root, root)


def fresnel_half_space(eta, theta_rad):
    """(r_te, r_tm): reflection coefficients of a half-space, complex, same shape as the inputs.

    r_te = (cos t - sqrt(eta - sin^2 t)) / (cos t + sqrt(eta - sin^2 t))
    r_tm = (eta cos t - sqrt(eta - sin^2 t)) / (eta cos t + sqrt(eta - sin^2 t))
    """
    eta = np.asarray(eta, dtype=complex)
    cos_t = np.cos(theta_rad)
    root = _root(eta, theta_rad)
    r_te = (cos_t - root) / (cos_t + root)
    r_tm = (eta * cos_t - root) / (eta * cos_t + root)
    return r_te, r_tm


def slab_coefficients(eta, theta_rad, thickness_m, frequency_hz):
    """((r_te, r_tm), (t_te, t_tm)): reflection and transmission of a slab of ``thickness_m`` [m].

    With r' the half-space coefficient and q = (2 pi d / lambda) sqrt(eta - sin^2 t):
    R = r' (1 - e^{-j2q}) / (1 - r'^2 e^{-j2q}),  T = (1 - r'^2) e^{-jq} / (1 - r'^2 e^{-j2q}).
    (T's phase is referred to the slab's entry point; the tracer adds the free-space phase.)
    A thin slab reflects nothing; a thick lossy one reflects like the half-space.
    """
    q = 2.0 * np.pi * np.asarray(thickness_m, dtype=float) / wavelength_m(frequency_hz) * _root(eta, theta_rad)
    phase_2q = np.exp(-2j * q)
    out_r, out_t = [], []
    for r in fresnel_half_space(eta, theta_rad):
        denominator = 1.0 - r ** 2 * phase_2q
        out_r.append(r * (1.0 - phase_2q) / denominator)
        out_t.append((1.0 - r ** 2) * np.exp(-1j * q) / denominator)
    return tuple(out_r), tuple(out_t)


# ---- wedge diffraction (UTD) ----------------------------------------------------------------


def utd_transition_over_sqrt(x):
    """F(x) / sqrt(x) for x >= 0, with F the transition function of the UTD (Kouyoumjian and Pathak):

    F(x) = 2j sqrt(x) e^{jx} int_{sqrt(x)}^inf e^{-j tau^2} d tau,

    so F(x) / sqrt(x) = 2j e^{jx} int_{sqrt(x)}^inf e^{-j tau^2} d tau, finite at x = 0 (sqrt(pi) e^{j pi / 4});
    F(x) -> 1 for large x. The integral is sqrt(pi / 2) ((1/2 - C(v)) - j (1/2 - S(v))),
    v = sqrt(2 x / pi), with C and S the Fresnel integrals of :func:`scipy.special.fresnel`.
    """
    from scipy.special import fresnel

    x = np.maximum(np.asarray(x, dtype=float), 0.0)
    s, c = fresnel(np.sqrt(2.0 * x / np.pi))
    tail = np.sqrt(np.pi / 2.0) * ((0.5 - c) - 1j * (0.5 - s))
    return 2j * np.exp(1j * x) * tail


def utd_transition(x):
    """The UTD transition function F(x) (see :func:`utd_transition_over_sqrt`), x >= 0."""
    x = np.asarray(x, dtype=float)
    return np.sqrt(np.maximum(x, 0.0)) * utd_transition_over_sqrt(x)


def _cot_times_transition(beta, sign, n, kl):
    """cot((pi + sign beta) / 2n) F(kL a^sign(beta)), finite on the shadow and reflection boundaries.

    a^+-(beta) = 2 cos^2((2 pi n N^+- - beta) / 2), N^+- the integer nearest (beta +- pi) / (2 pi n).
    Written as cos(psi) (sqrt(x) / sin(psi)) (F(x) / sqrt(x)): on a boundary sin(psi) and sqrt(x)
    vanish together and their ratio tends to n sqrt(2 kL) sign(sin psi), which is used there.
    """
    psi = (np.pi + sign * beta) / (2.0 * n)
    whole = np.round((beta + sign * np.pi) / (2.0 * np.pi * n))
    half = np.cos((2.0 * np.pi * n * whole - beta) / 2.0)
    x = 2.0 * kl * half ** 2
    sin_psi, cos_psi = np.sin(psi), np.cos(psi)
    on_boundary = np.abs(sin_psi) < 1e-9
    limit = n * np.sqrt(2.0 * kl) * np.where(sin_psi < 0, -1.0, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(on_boundary, limit, np.sqrt(2.0 * kl) * np.abs(half) / np.where(on_boundary, 1.0, sin_psi))
    return cos_psi * ratio * utd_transition_over_sqrt(x)


def utd_wedge_coefficients(phi_rad, phi_prime_rad, n, beta0_rad, distance_m, frequency_hz, r0=(-1.0, 1.0),
                           rn=(-1.0, 1.0)):
    """(D_s, D_h): UTD diffraction coefficients of a wedge [sqrt(m)], complex, for e^{j omega t}.

    The four-term coefficient of Kouyoumjian and Pathak (Proc. IEEE 62(11), 1974, eq. 25) with the
    faces' reflection coefficients in the two reflection-boundary terms, Luebbers' heuristic for
    lossy wedges (IEEE Trans. AP 32(1), 1984; ITU-R P.526-15 section 4.3):

    D = -e^{-j pi/4} / (2n sqrt(2 pi k) sin beta0) [cot((pi + (phi - phi')) / 2n) F(kL a^+(phi - phi'))
        + cot((pi - (phi - phi')) / 2n) F(kL a^-(phi - phi')) + R_n cot((pi + (phi + phi')) / 2n) F(kL a^+(phi + phi'))
        + R_0 cot((pi - (phi + phi')) / 2n) F(kL a^-(phi + phi'))],

    soft (D_s, E along the edge) with the TE coefficients, hard (D_h) with the TM ones; a perfect
    conductor has R = -1 (TE) and +1 (TM), which gives Kouyoumjian and Pathak's -/+.

    Parameters
    ----------
    phi_rad, phi_prime_rad : array
        Angles of the diffracted and incident rays around the edge, from the 0-face, in (0, n pi) [rad].
    n : array
        Exterior angle of the wedge / pi (2 for a half-plane, 1.5 for a right-angled corner).
    beta0_rad : array
        Angle between the incident ray and the edge [rad] (the Keller cone's half-angle).
    distance_m : array
        The distance parameter L [m]: s s' sin^2 beta0 / (s + s') for a spherical wave.
    frequency_hz : float
    r0, rn : (r_te, r_tm) arrays
        Reflection coefficients of the 0-face and the n-face (default: a perfect conductor).
    """
    from .physics import wavelength_m

    k = 2.0 * np.pi / wavelength_m(frequency_hz)
    phi, phi_prime = np.asarray(phi_rad, dtype=float), np.asarray(phi_prime_rad, dtype=float)
    n = np.asarray(n, dtype=float)
    kl = k * np.asarray(distance_m, dtype=float)
    difference, total = phi - phi_prime, phi + phi_prime
    incident = _cot_times_transition(difference, 1.0, n, kl) + _cot_times_transition(difference, -1.0, n, kl)
    face_n = _cot_times_transition(total, 1.0, n, kl)
    face_0 = _cot_times_transition(total, -1.0, n, kl)
    factor = -np.exp(-0.25j * np.pi) / (2.0 * n * np.sqrt(2.0 * np.pi * k) * np.sin(beta0_rad))
    soft = factor * (incident + np.asarray(rn[0]) * face_n + np.asarray(r0[0]) * face_0)
    hard = factor * (incident + np.asarray(rn[1]) * face_n + np.asarray(r0[1]) * face_0)
    return soft, hard
