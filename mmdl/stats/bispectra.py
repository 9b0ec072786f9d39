"""Binned bispectra (the paper's Figures: equilateral-type binning by l = sqrt(l1^2 + l2^2 + l3^2), and
the squeezed configuration l1 fixed, l2 = l3).

The binned estimator: filter the map into ell shells b (M_b = the map's modes with ell in b), integrate
the product of three filtered maps over the sky, and divide by the same integral for unit-spectrum
maps (the number of triangles, N_b1b2b3):

    B(b1, b2, b3) = int dOmega M_b1 M_b2 M_b3 / N_b1b2b3.

Curved sky: the filtered maps are synthesised from the alm on a Gauss-Legendre grid that integrates
the triple products exactly, and N = (1/8 pi) int dmu prod_i sum_{l in b_i} (2l+1) P_l(mu)
(= sum over the bins of h^2_{l1l2l3}); B is then the h^2-weighted mean reduced bispectrum
b_{l1l2l3}, in [map units^3 sr^2]. Flat patches: the same with FFTs (mean over triangles of the
flat-sky B, same units). A mask multiplies the map; B is divided by the sky mean of mask^3.
For a Gaussian field B is zero; for the local type x + f (x^2 - <x^2>) it is, to leading order,
2 f (C_l1 C_l2 + C_l2 C_l3 + C_l1 C_l3) averaged the same way (``tests/test_stats.py``).
"""

from __future__ import annotations

import functools
import itertools

import ducc0
import healpy as hp
import numpy as np
from scipy.special import roots_legendre

from mmdl.stats._maps import ARCMIN, as_map
from mmdl.stats.spectra import flat_fft, flat_lgrid, map2alm, mask_correction


def default_edges(lmax: int, n: int = 12, lmin: int = 20) -> np.ndarray:
    """``n`` logarithmic bin edges from ``lmin`` to ``lmax`` + 1 (integers)."""
    return np.unique(np.round(np.geomspace(lmin, lmax + 1, n + 1)).astype(int))


@functools.lru_cache(maxsize=8)
def _gauss_legendre(n: int):
    """Gauss-Legendre nodes and weights on [-1, 1] (scipy; numpy's leggauss is O(n^3))."""
    return roots_legendre(n)


def _legendre(lmax: int, mu: np.ndarray) -> np.ndarray:
    """(2l+1) P_l(mu) for l = 0..lmax at ``mu`` (shape (lmax+1, len(mu)))."""
    out = np.empty((lmax + 1, len(mu)))
    p0, p1 = np.ones_like(mu), mu.copy()
    out[0] = p0
    if lmax >= 1:
        out[1] = p1
    for ell in range(2, lmax + 1):
        p0, p1 = p1, ((2 * ell - 1) * mu * p1 - (ell - 1) * p0) / ell
        out[ell] = p1
    return out * (2 * np.arange(lmax + 1.0) + 1)[:, None]


def triangle_counts(edges, lmax: int | None = None, weights=None):
    """N_b1b2b3 = sum_{l_i in b_i} h^2_{l1 l2 l3} for every bin triplet (array (nb, nb, nb)).

    ``weights`` (len lmax+1 per leg, or None) multiply (2l+1) in each leg's sum, e.g. C_ell for the
    Gaussian variance or the analytic expectations. Exact: Gauss-Legendre in mu of order 3 lmax / 2.
    """
    edges = np.asarray(edges)
    lmax = int(edges[-1] - 1) if lmax is None else lmax
    mu, wq = _gauss_legendre(int(3 * lmax // 2 + 2))
    leg = _legendre(lmax, mu)
    sums = []
    for lo, hi in itertools.pairwise(edges):
        w = np.zeros(lmax + 1)
        w[lo:min(hi, lmax + 1)] = 1.0
        if weights is not None:
            w = w * np.asarray(weights)[: lmax + 1]
        sums.append(w @ leg)
    s = np.array(sums)
    return np.einsum("q,aq,bq,cq->abc", wq, s, s, s) / (8 * np.pi)


def _gl_maps(alm, lmax, bins, nthreads=0):
    """Filtered maps (float32) of ``alm`` in each (lo, hi) of ``bins`` on the Gauss-Legendre grid that
    integrates triple products exactly, and the grid's quadrature weight per ring [sr per pixel]."""
    ntheta = int(3 * lmax // 2 + 2)
    nphi = 3 * lmax + 2
    wring = ducc0.sht.experimental.get_gridweights("GL", ntheta) / nphi
    ell = np.arange(lmax + 1)
    maps = []
    for lo, hi in bins:
        f = ((ell >= lo) & (ell < hi)).astype(float)
        a = hp.almxfl(alm, f).astype(np.complex128)
        m = ducc0.sht.experimental.synthesis_2d(alm=a[None], spin=0, lmax=lmax, geometry="GL", ntheta=ntheta,
                                               nphi=nphi, nthreads=nthreads)[0]
        maps.append(m.astype(np.float32))
    return maps, wring.astype(np.float32)


def _triplets(nb, counts, rel=1e-9):
    top = counts.max()
    return [(a, b, c) for a in range(nb) for b in range(a, nb) for c in range(b, nb)
            if counts[a, b, c] > rel * top]


def _integrals(maps, wring, triplets):
    out = {}
    cache_key, prod = None, None
    for a, b, c in triplets:
        if cache_key != (a, b):
            prod = (maps[a] * maps[b] * wring[:, None]).ravel()
            cache_key = (a, b)
        out[(a, b, c)] = float(np.dot(prod, maps[c].ravel()))
    return out


def _result(edges, triplets, integrals, counts, corr, lcen):
    t = np.array(triplets, dtype=int).reshape(-1, 3)
    b = np.array([integrals[tuple(x)] for x in t]) / np.array([counts[tuple(x)] for x in t]) / corr
    l1, l2, l3 = (lcen[t[:, i]] for i in range(3))
    return {"bins": t, "l1": l1, "l2": l2, "l3": l3, "l": np.sqrt(l1**2 + l2**2 + l3**2), "B": b,
            "N": np.array([counts[tuple(x)] for x in t]), "edges": np.asarray(edges)}


def _bin_centres(edges):
    edges = np.asarray(edges, dtype=float)
    return 0.5 * (edges[:-1] + edges[1:] - 1)


def bispectrum(m, edges=None, lmax: int | None = None, mask=None, alm=None, nthreads: int = 0) -> dict:
    """Binned bispectrum of a full-sky map (CAR or HEALPix) for every bin triplet b1 <= b2 <= b3 that
    holds triangles. ``edges``: ell bin edges (default 12 log bins from 20 to lmax); ``alm`` skips
    the analysis (then ``m`` may be None).

    Returns {"bins" (n, 3) bin indices, "l1", "l2", "l3" (bin centres), "l" = sqrt(l1^2+l2^2+l3^2),
    "B" [units^3 sr^2], "N" (triangle counts), "edges"}.
    """
    if alm is None:
        alm = map2alm(m, lmax, mask)
    lmax_a = hp.Alm.getlmax(len(alm))
    edges = default_edges(lmax_a) if edges is None else np.asarray(edges)
    lmax = int(min(lmax_a, edges[-1] - 1))
    alm = _truncate(alm, lmax_a, lmax)
    counts = triangle_counts(edges, lmax)
    trip = _triplets(len(edges) - 1, counts)
    maps, wring = _gl_maps(alm, lmax, list(itertools.pairwise(edges)), nthreads)
    corr = _mask3(m, mask)
    return _result(edges, trip, _integrals(maps, wring, trip), counts, corr, _bin_centres(edges))


def squeezed_bispectrum(m, l1_bin=(30, 41), edges=None, lmax: int | None = None, mask=None, alm=None,
                        nthreads: int = 0) -> dict:
    """Squeezed binned bispectrum B(l1 in ``l1_bin``, b, b): one short leg (the paper: l1 = 35), the
    two long legs in the same bin b of ``edges`` (default 12 log bins from 100 to lmax).

    Returns {"l1", "l" (long-leg bin centres), "B" [units^3 sr^2], "N", "edges"}.
    """
    if alm is None:
        alm = map2alm(m, lmax, mask)
    lmax_a = hp.Alm.getlmax(len(alm))
    edges = default_edges(lmax_a, lmin=100) if edges is None else np.asarray(edges)
    lmax = int(min(lmax_a, edges[-1] - 1))
    alm = _truncate(alm, lmax_a, lmax)
    all_edges = [tuple(l1_bin)] + list(itertools.pairwise(edges))
    maps, wring = _gl_maps(alm, lmax, all_edges, nthreads)
    counts = triangle_counts_pairs(all_edges, lmax)
    short = (maps[0] * wring[:, None]).ravel()
    b, n = [], []
    for i in range(1, len(all_edges)):
        n.append(counts[i])
        b.append(float(np.dot(short, (maps[i] * maps[i]).ravel())) / counts[i] if counts[i] > 0 else np.nan)
    corr = _mask3(m, mask)
    return {"l1": 0.5 * (l1_bin[0] + l1_bin[1] - 1), "l": _bin_centres(edges), "B": np.array(b) / corr,
            "N": np.array(n), "edges": edges}


def triangle_counts_pairs(bins, lmax):
    """N(b0, b_i, b_i) for the first bin b0 of ``bins`` against each bin (list of (lo, hi))."""
    mu, wq = _gauss_legendre(int(3 * lmax // 2 + 2))
    leg = _legendre(lmax, mu)
    sums = []
    for lo, hi in bins:
        w = np.zeros(lmax + 1)
        w[lo:min(hi, lmax + 1)] = 1.0
        sums.append(w @ leg)
    return [float(np.sum(wq * sums[0] * s * s) / (8 * np.pi)) for s in sums]


def _truncate(alm, lmax_in, lmax_out):
    if lmax_in == lmax_out:
        return alm
    return hp.resize_alm(alm, lmax_in, lmax_in, lmax_out, lmax_out)


def _mask3(m, mask):
    if mask is None:
        return 1.0
    sm = as_map(m)
    area = np.broadcast_to(sm.pixel_area(), sm.shape)
    return float((np.asarray(mask, float) ** 3 * area).sum() / area.sum())


def bin_by_l(result: dict, edges) -> tuple[np.ndarray, np.ndarray]:
    """Average B over triplets by l = sqrt(l1^2 + l2^2 + l3^2) in ``edges`` (weights N): the paper's
    one-dimensional bispectrum plot. Returns (l centres, B)."""
    idx = np.digitize(result["l"], edges) - 1
    lc, bb = [], []
    for i in range(len(edges) - 1):
        sel = idx == i
        if sel.any():
            w = result["N"][sel]
            lc.append(float(np.sum(result["l"][sel] * w) / w.sum()))
            bb.append(float(np.sum(result["B"][sel] * w) / w.sum()))
    return np.array(lc), np.array(bb)


# ----------------------------------------------------------------------------- flat patches

def flat_bispectrum(patch, edges, pixel_size=None, window=None) -> dict:
    """Binned flat-sky bispectrum of a 2-D patch (FFT; the patch is treated as periodic: apodize it
    with ``window`` otherwise). ``pixel_size`` [arcmin] (dy, dx) for plain arrays. Returns the same
    keys as :func:`bispectrum`, B in [units^3 sr^2]."""
    sm = as_map(patch, pixel_size=pixel_size)
    if sm.kind != "patch":
        raise ValueError("flat_bispectrum needs a patch; use bispectrum for full-sky maps")
    w = 1.0 if window is None else np.asarray(window, float)
    d = sm.data * w
    _, _, lmod = flat_lgrid(d.shape, sm.pixel_size)
    mk = flat_fft(d, sm.pixel_size)
    edges = np.asarray(edges)
    maps, units = [], []
    for lo, hi in itertools.pairwise(edges):
        sel = (lmod >= lo) & (lmod < hi)
        maps.append(np.fft.ifft2(np.where(sel, mk, 0)).real)
        units.append(np.fft.ifft2(sel.astype(float)).real)
    nb = len(edges) - 1
    counts = np.zeros((nb, nb, nb))
    for a in range(nb):
        for b in range(a, nb):
            p = units[a] * units[b]
            for c in range(b, nb):
                counts[a, b, c] = np.sum(p * units[c])
    trip = _triplets(nb, counts, rel=1e-6)
    ints = {(a, b, c): float(np.sum(maps[a] * maps[b] * maps[c])) for a, b, c in trip}
    area = d.shape[0] * d.shape[1] * sm.pixel_size[0] * sm.pixel_size[1] * ARCMIN**2
    # ratio of the sums is the triangle mean of a(l1) a(l2) a(l3) in continuous units; divide by area
    corr = float(np.mean(np.broadcast_to(w, d.shape) ** 3)) * area
    res = _result(edges, trip, ints, counts, corr, _bin_centres(edges))
    return res


def bispectrum_variance(cl, result: dict) -> np.ndarray:
    """Gaussian variance of each binned B of a full-sky :func:`bispectrum` result, for a field of
    spectrum ``cl`` (ell = 0..): g sum_{l in bins} h^2 C_l1 C_l2 C_l3 / N^2, g = 6, 2, 1 for three,
    two or no equal bins (leading order; the binned estimator's noise floor)."""
    edges = result["edges"]
    lmax = int(edges[-1] - 1)
    ccc = triangle_counts(edges, lmax, weights=np.asarray(cl, dtype=float)[: lmax + 1])
    t = result["bins"]
    g = np.where((t[:, 0] == t[:, 1]) & (t[:, 1] == t[:, 2]), 6.0,
                 np.where((t[:, 0] == t[:, 1]) | (t[:, 1] == t[:, 2]), 2.0, 1.0))
    return g * ccc[t[:, 0], t[:, 1], t[:, 2]] / result["N"] ** 2


def bispectrum_distance(b1: dict, b2: dict, cl1=None, cl2=None) -> float:
    """Distance of two binned bispectra on the same bins. With the spectra ``cl1``, ``cl2`` of the two
    maps: rms over triplets of (B1 - B2) / sqrt(var1 + var2) (Gaussian errors; about 1 for two
    independent skies of the same statistics). Without: median of |B1 - B2| / |B2|."""
    if cl1 is not None and cl2 is not None:
        var = bispectrum_variance(cl1, b1) + bispectrum_variance(cl2, b2)
        ok = var > 0
        return (float(np.sqrt(np.mean((b1["B"][ok] - b2["B"][ok]) ** 2 / var[ok]))) if ok.any()
                else float("nan"))
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.abs(b1["B"] - b2["B"]) / np.abs(b2["B"])
    r = r[np.isfinite(r)]
    return float(np.median(r)) if len(r) else float("nan")


__all__ = [
    "bin_by_l",
    "bispectrum",
    "bispectrum_distance",
    "default_edges",
    "flat_bispectrum",
    "mask_correction",
    "squeezed_bispectrum",
    "triangle_counts",
]
