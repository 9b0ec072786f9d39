"""Non-relativistic thermal Sunyaev-Zel'dovich spectral function."""

import numpy as np

from mmdl.products import REFERENCE_FREQUENCY_GHZ
from mmdl.sky.units import dimensionless_frequency


def tsz_spectral_function(nu_ghz):
    """f(x) = x coth(x/2) - 4 with x = h nu / k T_CMB; Delta T / T_CMB = f(x) y. Dimensionless."""
    x = dimensionless_frequency(nu_ghz)
    return x / np.tanh(x / 2) - 4.0


def tsz_ratio(nu_ghz, reference_ghz=REFERENCE_FREQUENCY_GHZ):
    """f(nu) / f(reference): multiply a tSZ map in uK_CMB at ``reference_ghz`` to get it at ``nu_ghz``."""
    return tsz_spectral_function(nu_ghz) / tsz_spectral_function(reference_ghz)


def projected_beta_profile(x, x_max):
    """Line-of-sight projection of the pressure profile P ~ (1 + r^2)^(-3/2) (a beta model, beta = 1)
    truncated at the sphere r = x_max, radii in core radii:
    2 sqrt(x_max^2 - x^2) / ((1 + x^2) sqrt(1 + x_max^2)) for x < x_max, 0 beyond (>= 0; shape of x).

    Untruncated it is 2 / (1 + x^2): full width at half maximum 2 core radii."""
    x2 = np.square(x)
    return 2 * np.sqrt(np.maximum(x_max**2 - x2, 0.0)) / ((1 + x2) * np.sqrt(1 + x_max**2))


def projected_beta_area(x_max):
    """Integral of :func:`projected_beta_profile` over the plane [core radii^2]: the volume integral of P,
    4 pi (asinh x_max - x_max / sqrt(1 + x_max^2))."""
    return 4 * np.pi * (np.arcsinh(x_max) - x_max / np.sqrt(1 + x_max**2))
