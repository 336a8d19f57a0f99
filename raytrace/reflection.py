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
