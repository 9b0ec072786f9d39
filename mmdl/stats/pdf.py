"""One-point PDFs of maps normalised to unit variance, and distances between PDFs."""

from __future__ import annotations

import numpy as np

from mmdl.stats._maps import as_map

DEFAULT_BINS = np.linspace(-6.0, 6.0, 121)


def one_point_pdf(m, bins=None, mask=None, subtract_mean: bool = False):
    """Histogram density of the pixel values of ``m`` divided by their standard deviation (the paper's
    normalisation: unit variance; ``subtract_mean`` also centres them).

    Pixels are weighted by solid angle (CAR rows differ; HEALPix and patches are equal-area) and
    restricted to ``mask > 0``. Returns (bin_centres [sigma], density [1/sigma]); the density
    integrates to the fraction of pixels inside the bins (1 when the bins cover all values).
    """
    sm = as_map(m)
    bins = DEFAULT_BINS if bins is None else np.asarray(bins, dtype=float)
    area = np.broadcast_to(sm.pixel_area(), sm.shape)
    sel = np.ones(sm.shape, bool) if mask is None else np.asarray(mask) > 0
    x, w = sm.data[..., sel].ravel(), np.broadcast_to(area, sm.data.shape)[..., sel].ravel()
    mean = np.average(x, weights=w)
    std = np.sqrt(np.average((x - mean) ** 2, weights=w))
    if not std > 0:
        raise ValueError("the map is constant: its one-point PDF is undefined")
    v = (x - mean) / std if subtract_mean else x / std
    hist, _ = np.histogram(v, bins=bins, weights=w)
    return 0.5 * (bins[1:] + bins[:-1]), hist / (w.sum() * np.diff(bins))


def pdf_distances(bins_or_centres, p1, p2) -> dict:
    """L1 distance (integral |p1 - p2| dx) and Kolmogorov-Smirnov distance (max |CDF1 - CDF2|) of two
    densities on the same bins (``bins`` edges, or equally spaced centres)."""
    x = np.asarray(bins_or_centres, dtype=float)
    p1, p2 = np.asarray(p1, float), np.asarray(p2, float)
    width = np.diff(x) if len(x) == len(p1) + 1 else np.full(len(p1), np.diff(x).mean())
    c1, c2 = np.cumsum(p1 * width), np.cumsum(p2 * width)
    return {"l1": float(np.sum(np.abs(p1 - p2) * width)), "ks": float(np.max(np.abs(c1 - c2)))}
