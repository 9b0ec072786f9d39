"""Source number counts dN/dS of point-source maps (cib, radio), per square degree per flux bin.

Every pixel with positive flux counts as one source (the stored maps carry one source per pixel
after the flux cut; where a source spreads over neighbouring pixels, each pixel counts).
"""

from __future__ import annotations

import numpy as np

from mmdl.sky.units import uk_to_mjy
from mmdl.stats._maps import as_map

SQDEG_PER_SR = (180 / np.pi) ** 2
DEFAULT_FLUX_EDGES_MJY = np.geomspace(0.1, 10.0, 21)


def pixel_fluxes(m, nu_ghz: float = 148.0, mask=None) -> np.ndarray:
    """Flux [mJy] of every pixel of a uK_CMB point-source map at ``nu_ghz`` [GHz] (inside ``mask > 0``)."""
    sm = as_map(m)
    flux = uk_to_mjy(sm.data, nu_ghz, sm.pixel_area())
    return flux if mask is None else flux[..., np.asarray(mask) > 0]


def source_counts(m, flux_edges_mjy=None, nu_ghz: float = 148.0, mask=None):
    """dN/dS of a point-source map in uK_CMB at ``nu_ghz`` [GHz].

    Returns (S [mJy, geometric bin centres], dN/dS [deg^-2 mJy^-1], N [deg^-2 per bin], n [raw counts]).
    """
    sm = as_map(m)
    edges = DEFAULT_FLUX_EDGES_MJY if flux_edges_mjy is None else np.asarray(flux_edges_mjy, dtype=float)
    flux = pixel_fluxes(sm, nu_ghz, mask).ravel()
    n, _ = np.histogram(flux[flux > 0], bins=edges)
    area_deg2 = sm.area_sr(mask) * SQDEG_PER_SR
    per_bin = n / area_deg2
    return np.sqrt(edges[1:] * edges[:-1]), per_bin / np.diff(edges), per_bin, n
