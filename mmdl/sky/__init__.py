"""Sky physics: unit conversions, tSZ and source frequency scaling, source post-processing,
the network normalisation and the theory spectra. Pure numpy; units are in every name or docstring.
"""

from mmdl.sky.normalization import NORMALIZATION, normalize, unnormalize
from mmdl.sky.sources import cib_flux_correction, radio_flux_correction, apply_flux_cut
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
    "NORMALIZATION", "normalize", "unnormalize",
    "cib_flux_correction", "radio_flux_correction", "apply_flux_cut",
    "theory_spectra",
    "SPECTRAL_INDEX_FREQUENCIES_GHZ", "draw_spectral_indices", "scale_source_flux", "spectral_index_table",
    "tsz_ratio", "tsz_spectral_function",
    "T_CMB_K", "jysr_to_uk", "mjy_to_uk", "uk_to_jysr", "uk_to_mjy",
]
