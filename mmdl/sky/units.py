"""Conversions between Jy/sr, mJy per pixel and uK_CMB (thermodynamic temperature).

The physical constants live here and nowhere else. T_CMB = 2.726 K as in the reference code.
"""

import numpy as np

T_CMB_K = 2.726
"""CMB monopole temperature [K] (the value used by the reference MillimeterDL code)."""
H_PLANCK = 6.62607015e-34  # [J s]
K_BOLTZMANN = 1.380649e-23  # [J/K]
C_LIGHT = 2.99792458e8  # [m/s]
JY = 1e-26  # [W m^-2 Hz^-1]


def dimensionless_frequency(nu_ghz):
    """x = h nu / (k T_CMB) for frequency ``nu_ghz`` [GHz]."""
    return H_PLANCK * np.asarray(nu_ghz, dtype=float) * 1e9 / (K_BOLTZMANN * T_CMB_K)


def jysr_to_uk(nu_ghz):
    """uK_CMB per Jy/sr at ``nu_ghz`` [GHz]: the inverse of dB_nu/dT at T_CMB, in uK / (Jy/sr)."""
    x = dimensionless_frequency(nu_ghz)
    # dB/dT = 2 k^3 T^2 / (h c)^2 * x^4 e^x / (e^x - 1)^2   [W m^-2 Hz^-1 sr^-1 K^-1]
    dbdt = 2 * K_BOLTZMANN**3 * T_CMB_K**2 / (H_PLANCK * C_LIGHT) ** 2 * x**4 / (4 * np.sinh(x / 2) ** 2)
    return 1e6 * JY / dbdt


def uk_to_jysr(nu_ghz):
    """Jy/sr per uK_CMB at ``nu_ghz`` [GHz]."""
    return 1.0 / jysr_to_uk(nu_ghz)


def mjy_to_uk(flux_mjy, nu_ghz, pixel_area_sr):
    """uK_CMB of a pixel holding ``flux_mjy`` [mJy] spread over ``pixel_area_sr`` [sr] at ``nu_ghz`` [GHz].

    ``pixel_area_sr`` may be a scalar or a map broadcastable to ``flux_mjy`` (e.g. pixell's pixsizemap).
    """
    return np.asarray(flux_mjy) * 1e-3 / np.asarray(pixel_area_sr) * jysr_to_uk(nu_ghz)


def uk_to_mjy(temp_uk, nu_ghz, pixel_area_sr):
    """Flux [mJy] in a pixel of ``pixel_area_sr`` [sr] at ``temp_uk`` [uK_CMB] and ``nu_ghz`` [GHz]."""
    return np.asarray(temp_uk) * uk_to_jysr(nu_ghz) * np.asarray(pixel_area_sr) * 1e3
