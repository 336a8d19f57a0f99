"""Reflection and transmission coefficients of a material, and the wedge diffraction coefficients.

Functions on numpy arrays, each running one compiled scalar function over them; the diffracted
paths' field kernel (:func:`raytrace.specular.path_field`) calls the scalar ones directly
(:func:`lossy_wedge`: a face's coefficients, the UTD transition function and the wedge's
coefficients in one pass). ``eta`` is the complex
relative permittivity eps_r - j sigma / (eps_0 omega) (ITU-R P.2040 eq. 9b, :meth:`maps.materials.Material.complex_relative_permittivity`);
``theta_rad`` the angle of incidence from the surface normal. TE: electric field perpendicular
to the plane of incidence; TM: parallel to it.

- :func:`fresnel_half_space`: the interface of two half-spaces (air and the material),
  ITU-R P.2040 eqs. (31a, b), for the paper's concrete treated as a half-space.
- :func:`slab_coefficients`: a single layer of thickness d in air, ITU-R P.2040 eqs. (37)-(39):
  multiple reflections inside the slab summed, as Sionna RT's and InSite's materials are slabs.
- :func:`utd_wedge_coefficients`, :func:`lossy_wedge_coefficients`: the UTD coefficients of a wedge.
"""

from __future__ import annotations

import numba
import numpy as np

from infra.jit import compile_kernel

from .physics import wavelength_m


@compile_kernel()
def _half_space(eta, cos_t):
    """(sqrt(eta - sin^2 theta), r_te, r_tm) of one incidence, cos theta = ``cos_t`` in [0, 1]: the
    root's branch with non-positive imaginary part (waves decay in a lossy medium)."""
    root = np.sqrt(eta - (1.0 - cos_t * cos_t) + 0j)
    if root.imag > 0:
        root = -root
    return root, (cos_t - root) / (cos_t + root), (eta * cos_t - root) / (eta * cos_t + root)


@compile_kernel()
def _slab(eta, cos_t, thickness_m, wavelength):
    """(r_te, r_tm, t_te, t_tm) of a slab at one incidence, cos theta = ``cos_t`` (see
    :func:`slab_coefficients`)."""
    root, r_te, r_tm = _half_space(eta, cos_t)
    q = 2.0 * np.pi * thickness_m / wavelength * root
    phase_q = np.exp(-1j * q)
    phase_2q = phase_q * phase_q
    below_te, below_tm = 1.0 - r_te * r_te * phase_2q, 1.0 - r_tm * r_tm * phase_2q
    return (r_te * (1.0 - phase_2q) / below_te, r_tm * (1.0 - phase_2q) / below_tm,
            (1.0 - r_te * r_te) * phase_q / below_te, (1.0 - r_tm * r_tm) * phase_q / below_tm)


@compile_kernel()
def face_coefficients(eta, thickness_m, cos_t, wavelength):
    """(r_te, r_tm) of one incidence, cos theta = ``cos_t`` in [0, 1], on a half-space
    (``thickness_m`` 0) or a slab (the kernels have the cosine, so no angle is computed)."""
    if thickness_m <= 0.0:
        _, r_te, r_tm = _half_space(eta, cos_t)
        return r_te, r_tm
    r_te, r_tm, _, _ = _slab(eta, cos_t, thickness_m, wavelength)
    return r_te, r_tm


@compile_kernel()
def _half_space_all(eta, theta, r_te, r_tm):
    for i in range(eta.shape[0]):
        _, r_te[i], r_tm[i] = _half_space(eta[i], np.cos(theta[i]))


@compile_kernel()
def _slab_all(eta, theta, thickness_m, wavelength, r_te, r_tm, t_te, t_tm):
    for i in range(eta.shape[0]):
        r_te[i], r_tm[i], t_te[i], t_tm[i] = _slab(eta[i], np.cos(theta[i]), thickness_m[i], wavelength)


def _flat(*arrays):
    """The arrays broadcast together, their shape, and each flattened contiguous."""
    arrays = np.broadcast_arrays(*arrays)
    return arrays[0].shape, [np.ascontiguousarray(a.ravel()) for a in arrays]


def fresnel_half_space(eta, theta_rad):
    """(r_te, r_tm): reflection coefficients of a half-space, complex, of the broadcast shape of
    the inputs.

    r_te = (cos t - sqrt(eta - sin^2 t)) / (cos t + sqrt(eta - sin^2 t))
    r_tm = (eta cos t - sqrt(eta - sin^2 t)) / (eta cos t + sqrt(eta - sin^2 t))
    """
    shape, (eta, theta) = _flat(np.asarray(eta, dtype=complex), np.asarray(theta_rad, dtype=float))
    out = [np.empty(eta.size, dtype=complex) for _ in range(2)]
    _half_space_all(eta, theta, *out)
    return tuple(o.reshape(shape) for o in out)


def slab_coefficients(eta, theta_rad, thickness_m, frequency_hz):
    """((r_te, r_tm), (t_te, t_tm)): reflection and transmission of a slab of ``thickness_m`` [m],
    complex, of the broadcast shape of the inputs.

    With r' the half-space coefficient and q = (2 pi d / lambda) sqrt(eta - sin^2 t):
    R = r' (1 - e^{-j2q}) / (1 - r'^2 e^{-j2q}),  T = (1 - r'^2) e^{-jq} / (1 - r'^2 e^{-j2q}).
    (T's phase is referred to the slab's entry point; the tracer adds the free-space phase.)
    A thin slab reflects nothing; a thick lossy one reflects like the half-space.
    """
    shape, (eta, theta, thickness) = _flat(np.asarray(eta, dtype=complex), np.asarray(theta_rad, dtype=float),
                                           np.asarray(thickness_m, dtype=float))
    out = [np.empty(eta.size, dtype=complex) for _ in range(4)]
    _slab_all(eta, theta, thickness, float(wavelength_m(frequency_hz)), *out)
    r_te, r_tm, t_te, t_tm = (o.reshape(shape) for o in out)
    return (r_te, r_tm), (t_te, t_tm)


# ---- wedge diffraction (UTD) ----------------------------------------------------------------
#
# Compiled scalar functions, so that the diffracted paths' coefficients (four transition
# functions and four pairs of face coefficients a path) run in one pass with their fields:
# :func:`raytrace.specular.path_field`'s kernel calls :func:`lossy_wedge` for every edge.

_SQRT_PI = float(np.sqrt(np.pi))
_EIGHTH_TURN = complex(np.exp(0.25j * np.pi))  # e^{j pi / 4}


@compile_kernel()
def _erfcx_diagonal(v):
    """e^{z^2} erfc(z) at z = e^{j pi / 4} v, v >= 0 (so z^2 = j v^2).

    Below v = 2.5 the series e^{z^2} erf(z) = (2 / sqrt(pi)) sum_n 2^n z^{2n+1} / (2n+1)!! (45
    terms: the last is below 1e-17 of the sum there); above, Laplace's continued fraction
    e^{z^2} erfc(z) = 1 / (sqrt(pi) (z + (1/2) / (z + 1 / (z + (3/2) / (z + ...))))), evaluated from
    the bottom with as many levels as reach 1e-14 against 30-digit arithmetic (mpmath) at the
    nearest v of its range: 48 below v = 4, 24 below 6, 12 below 10, then 8.
    """
    z = _EIGHTH_TURN * v
    z2 = z * z
    if v < 2.5:
        term = z
        total = z
        for i in range(1, 45):
            term = term * 2.0 * z2 / (2 * i + 1)
            total += term
        return np.exp(z2) - 2.0 / _SQRT_PI * total
    levels = 48 if v < 4.0 else 24 if v < 6.0 else 12 if v < 10.0 else 8
    t = z
    for i in range(levels, 0, -1):
        t = z + (0.5 * i) / t
    return 1.0 / (_SQRT_PI * t)


#: From this x on, F(x) / sqrt(x) is summed from F's asymptotic series (:func:`_asymptotic_over_sqrt`).
ASYMPTOTIC_FROM = 100.0


@compile_kernel()
def _asymptotic_over_sqrt(x):
    """F(x) / sqrt(x) of one x >= :data:`ASYMPTOTIC_FROM` from the asymptotic series
    F(x) = sum_n (2n - 1)!! (j / (2x))^n, up to the last term above 1e-17 (13 terms at x = 100,
    5 at 1e4; they fall by (2n + 1) / (2x) each, so for x >= 100 at most 20 are summed). Within 4e-16
    of 30-digit arithmetic (mpmath) over x = 100 to 1e9, where the continued fraction of
    :func:`_erfcx_diagonal` is within 7e-16, at about a fifth of its cost."""
    half_inverse = 0.5 / x
    term, total, size = 1.0 + 0j, 1.0 + 0j, 1.0
    for n in range(1, 20):
        size *= (2 * n - 1) * half_inverse
        if size < 1e-17:
            break
        term = term * 1j * ((2 * n - 1) * half_inverse)
        total += term
    return total / np.sqrt(x)


@compile_kernel()
def _transition_over_sqrt(x):
    """F(x) / sqrt(x) of one x >= 0 (see :func:`utd_transition_over_sqrt`)."""
    if x >= ASYMPTOTIC_FROM:
        return _asymptotic_over_sqrt(x)
    return 1j * _SQRT_PI / _EIGHTH_TURN * _erfcx_diagonal(np.sqrt(max(x, 0.0)))


@compile_kernel()
def _transition_over_sqrt_all(x, out):
    for i in range(x.shape[0]):
        out[i] = _transition_over_sqrt(x[i])


def utd_transition_over_sqrt(x):
    """F(x) / sqrt(x) for x >= 0, with F the transition function of the UTD (Kouyoumjian and Pathak):

    F(x) = 2j sqrt(x) e^{jx} int_{sqrt(x)}^inf e^{-j tau^2} d tau,

    so F(x) / sqrt(x) = 2j e^{jx} int_{sqrt(x)}^inf e^{-j tau^2} d tau, finite at x = 0 (sqrt(pi) e^{j pi / 4});
    F(x) -> 1 for large x. Turning the path of the integral by pi / 4 gives
    F(x) / sqrt(x) = j sqrt(pi) e^{-j pi / 4} e^{z^2} erfc(z) with z = e^{j pi / 4} sqrt(x), computed
    compiled (:func:`_erfcx_diagonal` below x = :data:`ASYMPTOTIC_FROM`, F's asymptotic series
    from there, :func:`_asymptotic_over_sqrt`; within 1e-13 of 30-digit arithmetic, where the
    Fresnel integrals C and S of :func:`scipy.special.fresnel` lose digits to 1/2 - C(v) at large x).
    """
    x = np.asarray(x, dtype=float)
    out = np.empty(x.size, dtype=complex)
    _transition_over_sqrt_all(np.ascontiguousarray(x.ravel()), out)
    return out.reshape(x.shape)


def utd_transition(x):
    """The UTD transition function F(x) (see :func:`utd_transition_over_sqrt`), x >= 0."""
    x = np.asarray(x, dtype=float)
    return np.sqrt(np.maximum(x, 0.0)) * utd_transition_over_sqrt(x)


@compile_kernel()
def _cot_times_transition(beta, sign, n, kl):
    """cot((pi + sign beta) / 2n) F(kL a^sign(beta)), finite on the shadow and reflection boundaries.

    a^+-(beta) = 2 cos^2((2 pi n N^+- - beta) / 2), N^+- the integer nearest (beta +- pi) / (2 pi n)
    (halves to even, as numpy's round). Written as cos(psi) (sqrt(x) / sin(psi)) (F(x) / sqrt(x)):
    on a boundary sin(psi) and sqrt(x) vanish together and their ratio tends to
    n sqrt(2 kL) sign(sin psi), which is used there.
    """
    psi = (np.pi + sign * beta) / (2.0 * n)
    whole = float(round((beta + sign * np.pi) / (2.0 * np.pi * n)))
    half = np.cos((2.0 * np.pi * n * whole - beta) / 2.0)
    x = 2.0 * kl * half * half
    sin_psi = np.sin(psi)
    if abs(sin_psi) < 1e-9:
        ratio = n * np.sqrt(2.0 * kl) * (-1.0 if sin_psi < 0 else 1.0)
    else:
        ratio = np.sqrt(2.0 * kl) * abs(half) / sin_psi
    return np.cos(psi) * ratio * _transition_over_sqrt(x)


@compile_kernel()
def _utd(phi, phi_prime, n, sin_beta, kl, k, r0_te, r0_tm, rn_te, rn_tm):
    """(D_s, D_h) of one wedge and pair of rays (see :func:`utd_wedge_coefficients`; ``kl`` = k L)."""
    difference, total = phi - phi_prime, phi + phi_prime
    incident = _cot_times_transition(difference, 1.0, n, kl) + _cot_times_transition(difference, -1.0, n, kl)
    face_n, face_0 = _cot_times_transition(total, 1.0, n, kl), _cot_times_transition(total, -1.0, n, kl)
    factor = -np.exp(-0.25j * np.pi) / (2.0 * n * np.sqrt(2.0 * np.pi * k) * sin_beta)
    return (factor * (incident + rn_te * face_n + r0_te * face_0),
            factor * (incident + rn_tm * face_n + r0_tm * face_0))


@compile_kernel()
def _utd_all(phi, phi_prime, n, beta0, distance, k, r0_te, r0_tm, rn_te, rn_tm, soft, hard):
    for i in range(phi.shape[0]):
        soft[i], hard[i] = _utd(phi[i], phi_prime[i], n[i], np.sin(beta0[i]), k * distance[i], k, r0_te[i], r0_tm[i],
                                rn_te[i], rn_tm[i])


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
    k = 2.0 * np.pi / float(wavelength_m(frequency_hz))
    shape, flat = _flat(*(np.asarray(a, dtype=float) for a in (phi_rad, phi_prime_rad, n, beta0_rad, distance_m)),
                        *(np.asarray(r, dtype=complex) for r in (*r0, *rn)))
    soft, hard = np.empty(flat[0].size, dtype=complex), np.empty(flat[0].size, dtype=complex)
    _utd_all(*flat[:5], k, *flat[5:], soft, hard)
    return soft.reshape(shape), hard.reshape(shape)


@compile_kernel()
def _averaged(eta, thickness_m, sin_beta, psi_forward, psi_reverse, wavelength):
    """A face's (r_te, r_tm) at Luebbers' grazing angles of the path and of the reverse path,
    averaged; incidence cos theta = sin beta0 |sin psi|."""
    te_a, tm_a = face_coefficients(eta, thickness_m, min(max(sin_beta * abs(np.sin(psi_forward)), 0.0), 1.0),
                                   wavelength)
    te_b, tm_b = face_coefficients(eta, thickness_m, min(max(sin_beta * abs(np.sin(psi_reverse)), 0.0), 1.0),
                                   wavelength)
    return 0.5 * (te_a + te_b), 0.5 * (tm_a + tm_b)


@compile_kernel()
def lossy_wedge(phi, phi_prime, n, cos_beta, distance, eta_0, thickness_0, eta_n, thickness_n, wavelength):
    """(D_s, D_h) of one wedge whose faces have ``eta_0``, ``thickness_0`` and ``eta_n``,
    ``thickness_n`` (0 for a half-space): :func:`utd_wedge_coefficients` with each face's
    coefficients averaged over the path and the reverse path (see :mod:`raytrace.diffraction`).
    ``cos_beta`` in [0, 1]."""
    sin_beta = np.sqrt(1.0 - cos_beta * cos_beta)
    r0_te, r0_tm = _averaged(eta_0, thickness_0, sin_beta, phi_prime, phi, wavelength)
    rn_te, rn_tm = _averaged(eta_n, thickness_n, sin_beta, n * np.pi - phi, n * np.pi - phi_prime, wavelength)
    k = 2.0 * np.pi / wavelength
    return _utd(phi, phi_prime, n, sin_beta, k * distance, k, r0_te, r0_tm, rn_te, rn_tm)


@compile_kernel(parallel=True)
def lossy_wedge_coefficients(phi, phi_prime, n, cos_beta, distance, material_0, material_n, eta, thickness_m,
                             wavelength, soft, hard):
    """:func:`lossy_wedge` into ``soft`` and ``hard`` (p,) of wedges whose faces are of
    ``material_0`` and ``material_n`` (p,) (rows of ``eta`` (M,) complex and ``thickness_m`` (M,),
    0 for a half-space)."""
    for i in numba.prange(phi.shape[0]):
        a, b = material_0[i], material_n[i]
        soft[i], hard[i] = lossy_wedge(phi[i], phi_prime[i], n[i], cos_beta[i], distance[i], eta[a], thickness_m[a],
                                       eta[b], thickness_m[b], wavelength)
