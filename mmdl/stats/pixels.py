"""Pixel fractions of point-source maps: how many pixels are negative, how many are not exactly zero.

A catalogue binned into pixels (the paper's source maps, the mock's) is zero except where a source
sits, and never negative. A network output or a correction that adds a diffuse, zero-mean field
makes many pixels slightly non-zero and about half of those negative; neither shows in the counts
of bright pixels or in the power spectrum, and this catches both.
"""

from __future__ import annotations

import numpy as np

from mmdl.stats.counts import pixel_fluxes


def source_pixel_fractions(m, nu_ghz: float = 148.0, mask=None) -> dict:
    """Fractions of the pixels (counted, not area-weighted; inside ``mask > 0``) of a uK_CMB source map
    at ``nu_ghz`` [GHz] that are negative, non-zero (!= 0) and positive, and the most negative and
    the largest pixel flux [mJy]: {"negative", "nonzero", "positive", "min_mjy", "max_mjy",
    "n_pixels"}."""
    flux = np.asarray(pixel_fluxes(m, nu_ghz, mask), dtype=float).ravel()
    n = flux.size
    if n == 0:
        raise ValueError("no pixels selected")
    return {"negative": float(np.count_nonzero(flux < 0) / n), "nonzero": float(np.count_nonzero(flux) / n),
            "positive": float(np.count_nonzero(flux > 0) / n), "min_mjy": float(flux.min()),
            "max_mjy": float(flux.max()), "n_pixels": int(n)}
