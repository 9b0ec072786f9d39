"""Spectral-index statistics from a source catalogue, as the paper's appendix table was made.

alpha_nu = ln(S_nu / S_148) / ln(nu / 148) per source, for sources with 0 < S_148 <= the flux cut
(7 mJy) and positive flux at every frequency; the table is the mean vector and covariance matrix over
nu = 30, 90, 219, 277, 350 GHz.
"""

from __future__ import annotations

import numpy as np

from mmdl.products import FREQUENCIES_GHZ as CATALOG_FREQUENCIES
from mmdl.sky.spectral_index import SPECTRAL_INDEX_FREQUENCIES_GHZ


def spectral_indices(flux: np.ndarray, flux_cut_mjy: float = 7.0) -> np.ndarray:
    """(n_selected, 5) indices from fluxes (n, 6) [mJy] at ``CATALOG_FREQUENCIES``."""
    flux = np.asarray(flux, np.float64)
    if flux.ndim != 2 or flux.shape[1] != len(CATALOG_FREQUENCIES):
        raise ValueError(f"fluxes must be (n, {len(CATALOG_FREQUENCIES)}) at {CATALOG_FREQUENCIES} GHz; "
                         f"got {flux.shape}")
    s148 = flux[:, CATALOG_FREQUENCIES.index(148)]
    keep = (s148 > 0) & (s148 <= flux_cut_mjy) & np.all(flux > 0, axis=1)
    cols = [CATALOG_FREQUENCIES.index(nu) for nu in SPECTRAL_INDEX_FREQUENCIES_GHZ]
    nus = np.array(SPECTRAL_INDEX_FREQUENCIES_GHZ, float)
    return np.log(flux[keep][:, cols] / s148[keep, None]) / np.log(nus / 148.0)


def spectral_index_statistics(flux: np.ndarray, flux_cut_mjy: float = 7.0
                              ) -> tuple[np.ndarray, np.ndarray, int]:
    """(mean (5,), covariance (5, 5), number of sources used) of the spectral indices."""
    alpha = spectral_indices(flux, flux_cut_mjy)
    if len(alpha) < 10:
        raise ValueError(f"only {len(alpha)} sources with 0 < S_148 <= {flux_cut_mjy} mJy: "
                         f"too few for a covariance")
    return alpha.mean(axis=0), np.cov(alpha, rowvar=False), len(alpha)

