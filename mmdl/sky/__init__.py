"""Sky physics: unit conversions, tSZ and source frequency scaling, source post-processing,
the network normalisation and the theory spectra. Pure numpy; units are in every name or docstring.
"""

from mmdl.sky.normalization import NORMALIZATION, normalize, unnormalize
from mmdl.sky.sources import apply_flux_cut, cib_flux_correction, radio_flux_correction
from mmdl.sky.spectra import theory_spectra
from mmdl.sky.spectral_index import (
    SPECTRAL_INDEX_FREQUENCIES_GHZ,
    draw_spectral_indices,
    scale_source_flux,
    spectral_index_table,
)
from mmdl.sky.tsz import tsz_ratio, tsz_spectral_function
from mmdl.sky.units import (
    T_CMB_K,
    jysr_to_uk,
    mjy_to_uk,
    uk_to_jysr,
    uk_to_mjy,
)

__all__ = [
    "NORMALIZATION",
    "SPECTRAL_INDEX_FREQUENCIES_GHZ",
    "T_CMB_K",
    "apply_flux_cut",
    "cib_flux_correction",
    "draw_spectral_indices",
    "jysr_to_uk",
    "mjy_to_uk",
    "normalize",
    "radio_flux_correction",
    "scale_source_flux",
    "spectral_index_table",
    "theory_spectra",
    "tsz_ratio",
    "tsz_spectral_function",
    "uk_to_jysr",
    "uk_to_mjy",
    "unnormalize",
]
