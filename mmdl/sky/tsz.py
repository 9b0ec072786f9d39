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
