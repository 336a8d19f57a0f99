"""Closed-form radio physics: free-space loss, thermal noise, dB conversions.

Pure functions on floats or numpy arrays. Powers are linear [W] inside, dB/dBm at the edges.
"""

from __future__ import annotations

import numpy as np

SPEED_OF_LIGHT_MPS = 299_792_458.0
BOLTZMANN_J_PER_K = 1.380649e-23


def wavelength_m(frequency_hz):
    """Wavelength [m] of a carrier at ``frequency_hz`` [Hz]."""
    return SPEED_OF_LIGHT_MPS / np.asarray(frequency_hz, dtype=float)


def free_space_path_loss_db(distance_m, frequency_hz):
    """Friis free-space path loss between isotropic antennas [dB]: 20 log10(4 pi d / lambda).

    Parameters
    ----------
    distance_m : float or array [m], > 0
    frequency_hz : float [Hz]
    """
    distance_m = np.asarray(distance_m, dtype=float)
    return 20.0 * np.log10(4.0 * np.pi * distance_m / wavelength_m(frequency_hz))


def dbm_to_w(power_dbm):
    """[dBm] -> [W]; -inf dBm gives 0 W."""
    return np.power(10.0, (np.asarray(power_dbm, dtype=float) - 30.0) / 10.0)


def w_to_dbm(power_w):
    """[W] -> [dBm]; 0 W gives -inf dBm (without a warning)."""
    power_w = np.asarray(power_w, dtype=float)
    with np.errstate(divide="ignore"):
        return 10.0 * np.log10(power_w) + 30.0


def thermal_noise_dbm(bandwidth_hz, noise_figure_db=0.0, temperature_k=290.0):
    """Receiver noise power k T B F [dBm].

    400 MHz, 3 dB, 290 K gives -84.95 dBm (the rounded -174 dBm/Hz convention gives -84.98).
    """
    noise_w = BOLTZMANN_J_PER_K * float(temperature_k) * float(bandwidth_hz)
    return float(w_to_dbm(noise_w)) + float(noise_figure_db)
