"""Antenna patterns with polarisation, for the tracer's transmitters and receivers.

An antenna is a power pattern G(theta', phi') in its own frame (x' boresight, z' up) and a
polarisation: the field points along theta-hat' (``V``) or phi-hat' (``H``), as in polarisation
model 2 of 3GPP TR 38.901 (7.3-4) and Sionna RT's ``polarization="V"/"H"``. The frame is turned
by the azimuth and the mechanical downtilt of TR 38.901 7.1.3 (R = Rz(alpha) Ry(beta), a
positive downtilt pointing the boresight below the horizon).

Patterns (``PATTERNS``):

- ``isotropic``: G = 1 in every direction (0 dBi); not physical, but what tracers compare on.
- ``dipole``: a half-wave dipole along z', G = 1.641 (cos(pi/2 cos t) / sin t)^2, 2.15 dBi.
- ``tr38901``: the sector element of TR 38.901 Table 7.3-1: 8 dBi at boresight, 65 degree
  half-power beams in azimuth and elevation, 30 dB front-to-back and side-lobe floor.

:meth:`Antenna.field` gives, for directions in the global frame (unit vectors pointing away from
the antenna), the real field vector sqrt(G) * polarisation unit vector in the global frame: the
tracer carries it through the reflections and projects it on the receiver's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PATTERNS = ("isotropic", "dipole", "tr38901")
POLARIZATIONS = ("V", "H")
DIPOLE_DIRECTIVITY = 1.6409  # 2 / integral_0^pi cos^2(pi/2 cos t) / sin t dt
TR38901_MAX_GAIN_DBI = 8.0


def _rotation(azimuth_deg: float, downtilt_deg: float) -> np.ndarray:
    """Local -> global rotation Rz(alpha) Ry(beta) of TR 38.901 (7.1-1) with gamma = 0."""
    a, b = np.radians(azimuth_deg), np.radians(downtilt_deg)
    rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[np.cos(b), 0.0, np.sin(b)], [0.0, 1.0, 0.0], [-np.sin(b), 0.0, np.cos(b)]])
    return rz @ ry


def pattern_gain(pattern: str, theta_rad, phi_rad) -> np.ndarray:
    """Linear power gain of ``pattern`` at local angles (theta from z', phi from x')."""
    theta_rad, phi_rad = np.asarray(theta_rad, dtype=float), np.asarray(phi_rad, dtype=float)
    if pattern == "isotropic":
        return np.ones(np.broadcast(theta_rad, phi_rad).shape)
    if pattern == "dipole":
        sin_t = np.sin(theta_rad)
        with np.errstate(divide="ignore", invalid="ignore"):
            shape = np.where(sin_t > 1e-9, np.cos(0.5 * np.pi * np.cos(theta_rad)) / np.where(sin_t > 1e-9, sin_t, 1.0), 0.0)
        return DIPOLE_DIRECTIVITY * shape ** 2 * np.ones_like(phi_rad)
    if pattern == "tr38901":
        theta_deg = np.degrees(theta_rad)
        phi_deg = (np.degrees(phi_rad) + 180.0) % 360.0 - 180.0
        vertical = -np.minimum(12.0 * ((theta_deg - 90.0) / 65.0) ** 2, 30.0)
        horizontal = -np.minimum(12.0 * (phi_deg / 65.0) ** 2, 30.0)
        attenuation = -np.minimum(-(vertical + horizontal), 30.0)
        return 10.0 ** ((TR38901_MAX_GAIN_DBI + attenuation) / 10.0)
    raise ValueError(f"unknown antenna pattern {pattern!r}; known: {', '.join(PATTERNS)}")


def spherical_angles(direction: np.ndarray):
    """(theta, phi) [rad] of unit vectors (n, 3); theta from z, phi from x."""
    direction = np.asarray(direction, dtype=float)
    return np.arccos(np.clip(direction[..., 2], -1.0, 1.0)), np.arctan2(direction[..., 1], direction[..., 0])


def spherical_unit_vectors(direction: np.ndarray):
    """(theta, phi, theta_hat, phi_hat) of unit vectors (n, 3); theta from z, phi from x."""
    theta, phi = spherical_angles(direction)
    ct, st, cp, sp = np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi)
    theta_hat = np.stack([ct * cp, ct * sp, -st], axis=-1)
    phi_hat = np.stack([-sp, cp, np.zeros_like(phi)], axis=-1)
    return theta, phi, theta_hat, phi_hat


@dataclass(frozen=True)
class Antenna:
    """One antenna element: pattern, polarisation, and the orientation of its frame.

    azimuth_deg : boresight bearing, counter-clockwise from +x (east) [deg];
    downtilt_deg : mechanical downtilt, positive below the horizon [deg].
    """

    pattern: str = "isotropic"
    polarization: str = "V"
    azimuth_deg: float = 0.0
    downtilt_deg: float = 0.0

    def __post_init__(self):
        if self.pattern not in PATTERNS:
            raise ValueError(f"unknown antenna pattern {self.pattern!r}; known: {', '.join(PATTERNS)}")
        if self.polarization not in POLARIZATIONS:
            raise ValueError(f"unknown polarization {self.polarization!r}; known: {', '.join(POLARIZATIONS)}")

    @property
    def rotation(self) -> np.ndarray:
        return _rotation(self.azimuth_deg, self.downtilt_deg)

    @property
    def max_gain_dbi(self) -> float:
        """The pattern's largest gain [dBi] (at boresight; the dipole's broadside)."""
        return {"isotropic": 0.0, "dipole": 10.0 * float(np.log10(DIPOLE_DIRECTIVITY)),
                "tr38901": TR38901_MAX_GAIN_DBI}[self.pattern]

    def gain(self, direction: np.ndarray) -> np.ndarray:
        """Linear power gain towards global unit ``direction`` (n, 3)."""
        local = np.asarray(direction, dtype=float) @ self.rotation  # R^T d, row-wise
        theta, phi = spherical_angles(local)
        return pattern_gain(self.pattern, theta, phi)

    def field(self, direction: np.ndarray) -> np.ndarray:
        """(n, 3) real field vector sqrt(G) e_pol in the global frame towards ``direction`` (n, 3)."""
        rotation = self.rotation
        local = np.asarray(direction, dtype=float) @ rotation
        theta, phi, theta_hat, phi_hat = spherical_unit_vectors(local)
        unit = theta_hat if self.polarization == "V" else phi_hat
        amplitude = np.sqrt(pattern_gain(self.pattern, theta, phi))
        return (amplitude[..., None] * unit) @ rotation.T
