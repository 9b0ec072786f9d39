"""Validation statistics of the paper (section 4, appendix E), computed the same way for any product.

Inputs are numpy arrays with a geometry: an ``xarray.DataArray`` from :func:`mmdl.open_product` (or
a cutout of one), a pixell ndmap, a HEALPix RING array, or a plain 2-D patch with ``pixel_size``
[arcmin]. Modules: ``spectra`` (auto/cross C_ell, binning, r_ell), ``pdf`` (one-point PDFs),
``minkowski`` (F, U, chi), ``counts`` (dN/dS), ``bispectra`` (binned and squeezed), ``lensing``
(TT quadratic estimator and foreground bias), ``scatter`` (realization scatter vs Knox); and the
checks that corrections cannot match by construction: ``anisotropy`` (grid-axis power: stripes,
tile seams), ``moments`` (band-filtered skewness, kurtosis, cross-moments with kappa, against a
Gaussian baseline), ``pixels`` (negative and non-zero fractions of source maps).
No torch. See docs/statistics.md.
"""

from mmdl.stats._maps import SkyMap, as_map, default_lmax
from mmdl.stats.anisotropy import axis_power_ratio, grid_axis_power, patch_corners, radial_taper
from mmdl.stats.bispectra import (
    bin_by_l,
    bispectrum,
    bispectrum_distance,
    bispectrum_variance,
    default_edges,
    flat_bispectrum,
    squeezed_bispectrum,
    triangle_counts,
)
from mmdl.stats.counts import pixel_fluxes, source_counts
from mmdl.stats.lensing import (
    beam_transfer,
    foreground_bias,
    lens_patch,
    observe,
    qe_normalization,
    reconstruct_kappa,
    reconstruction_cross,
)
from mmdl.stats.minkowski import (
    gaussian_minkowski,
    minkowski_distance,
    minkowski_functionals,
    minkowski_tiles,
)
from mmdl.stats.moments import (
    band_edges,
    band_moments,
    compare_moments,
    compare_to_gaussian,
    gaussian_pair,
    gaussian_pair_alm,
    moment_distance,
)
from mmdl.stats.pdf import one_point_pdf, pdf_distances
from mmdl.stats.pixels import source_pixel_fractions
from mmdl.stats.scatter import knox_binned_variance, knox_variance, scatter_ratio, spectrum_scatter
from mmdl.stats.spectra import (
    all_spectra,
    alm2cl,
    bin_spectrum,
    binned_spectrum,
    cross_correlation,
    flat_power_spectrum,
    log_edges,
    map2alm,
    power_spectrum,
)

__all__ = [
    "SkyMap",
    "all_spectra",
    "alm2cl",
    "as_map",
    "axis_power_ratio",
    "band_edges",
    "band_moments",
    "beam_transfer",
    "bin_by_l",
    "bin_spectrum",
    "binned_spectrum",
    "bispectrum",
    "bispectrum_distance",
    "bispectrum_variance",
    "compare_moments",
    "compare_to_gaussian",
    "cross_correlation",
    "default_edges",
    "default_lmax",
    "flat_bispectrum",
    "flat_power_spectrum",
    "foreground_bias",
    "gaussian_minkowski",
    "gaussian_pair",
    "gaussian_pair_alm",
    "grid_axis_power",
    "knox_binned_variance",
    "knox_variance",
    "lens_patch",
    "log_edges",
    "map2alm",
    "minkowski_distance",
    "minkowski_functionals",
    "minkowski_tiles",
    "moment_distance",
    "observe",
    "one_point_pdf",
    "patch_corners",
    "pdf_distances",
    "pixel_fluxes",
    "power_spectrum",
    "qe_normalization",
    "radial_taper",
    "reconstruct_kappa",
    "reconstruction_cross",
    "scatter_ratio",
    "source_counts",
    "source_pixel_fractions",
    "spectrum_scatter",
    "squeezed_bispectrum",
    "triangle_counts",
]
