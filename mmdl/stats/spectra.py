"""Auto and cross power spectra, binning, and cross-correlation coefficients.

Curved sky (full-sky CAR, HEALPix): spherical-harmonic transforms (pixell ``map2alm`` with CAR
quadrature, healpy ``map2alm``), C_ell on ell = 0..lmax. Flat patches: FFT with explicit pixel sizes,
binned in |ell|. Units: [map units]^2 sr (kappa: sr). Masks multiply the map; spectra are divided by
the mean of mask^2 over the sphere (or patch), the usual f_sky correction of pseudo-C_ell.
"""

from __future__ import annotations

import itertools

import healpy as hp
import numpy as np
from pixell import curvedsky

from mmdl.stats._maps import ARCMIN, SkyMap, as_map, default_lmax, patch_pixel_size


def map2alm(m, lmax: int | None = None, mask=None, wcs=None) -> np.ndarray:
    """alm (healpy/pixell triangular layout, mmax = lmax) of a full-sky CAR or HEALPix map,
    multiplied by ``mask`` first when given. ``lmax`` defaults to the resolution's band limit."""
    sm = as_map(m, wcs=wcs)
    lmax = default_lmax(sm) if lmax is None else int(lmax)
    data = sm.data if mask is None else sm.data * np.asarray(mask)
    if sm.kind == "car":
        return curvedsky.map2alm(sm.enmap(data), lmax=lmax)
    if sm.kind == "healpix":
        return hp.map2alm(data, lmax=lmax, iter=3)
    raise ValueError("map2alm needs a full-sky map (CAR or HEALPix); use flat_power_spectrum for patches")


def mask_correction(m, mask=None) -> float:
    """Mean of mask^2 over the map's area (1 without a mask): divide pseudo-C_ell by it."""
    if mask is None:
        return 1.0
    sm = as_map(m)
    area = np.broadcast_to(sm.pixel_area(), sm.shape)
    w = np.asarray(mask, dtype=float)
    return float((w**2 * area).sum() / area.sum())


def alm2cl(alm1, alm2=None) -> np.ndarray:
    """C_ell = sum_m Re(a1 a2*) / (2 ell + 1) for ell = 0..lmax."""
    return hp.alm2cl(alm1, alm2)


def power_spectrum(m1, m2=None, lmax: int | None = None, mask=None) -> np.ndarray:
    """Auto (or cross with ``m2``) C_ell, ell = 0..lmax, of full-sky maps; [units^2 sr]."""
    a1 = map2alm(m1, lmax, mask)
    a2 = None if m2 is None else map2alm(m2, lmax, mask)
    return alm2cl(a1, a2) / mask_correction(m1, mask)


def all_spectra(maps: dict, lmax: int | None = None, mask=None, pairs=None) -> dict:
    """All auto and cross C_ell (ell = 0..lmax) of a dict of full-sky maps {name: map}, one alm each.

    Returns {(a, b): C_ell} for a <= b in the dict order (or the given ``pairs``).
    """
    names = list(maps)
    first = as_map(maps[names[0]])
    lmax = default_lmax(first) if lmax is None else int(lmax)
    alms = {k: map2alm(v, lmax, mask) for k, v in maps.items()}
    corr = mask_correction(first, mask)
    if pairs is None:
        pairs = [(a, b) for i, a in enumerate(names) for b in names[i:]]
    return {(a, b): alm2cl(alms[a], alms[b]) / corr for a, b in pairs}


def bin_spectrum(cl, edges, weights=None):
    """Average C_ell over ell in [edges[i], edges[i+1]) (weights default 2 ell + 1).

    Returns (ell_centres, binned) where the centre is the weighted mean ell of the bin.
    """
    cl = np.asarray(cl, dtype=float)
    ell = np.arange(cl.shape[-1])
    edges = np.asarray(edges)
    w = (2 * ell + 1.0) if weights is None else np.asarray(weights, dtype=float)
    centres, out = [], []
    for lo, hi in itertools.pairwise(edges):
        sel = (ell >= lo) & (ell < hi)
        if not sel.any():
            centres.append(np.nan)
            out.append(np.full(cl.shape[:-1], np.nan))
            continue
        ws = w[sel]
        centres.append(float((ell[sel] * ws).sum() / ws.sum()))
        out.append((cl[..., sel] * ws).sum(-1) / ws.sum())
    return np.asarray(centres), np.moveaxis(np.asarray(out), 0, -1)


def log_edges(lmin: float, lmax: float, n: int) -> np.ndarray:
    """``n`` logarithmic bins from lmin to lmax, as integer edges (duplicates dropped)."""
    return np.unique(np.round(np.geomspace(lmin, lmax + 1, n + 1)).astype(int))


def cross_correlation(cl12, cl11, cl22) -> np.ndarray:
    """Cross-correlation coefficient r_ell = C^12 / sqrt(C^11 C^22) (NaN where an auto is <= 0)."""
    cl12, cl11, cl22 = (np.asarray(c, dtype=float) for c in (cl12, cl11, cl22))
    den = np.sqrt(np.clip(cl11 * cl22, 0, None))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, cl12 / den, np.nan)


# ----------------------------------------------------------------------------- flat patches

def flat_lgrid(shape, pixel_size):
    """(ly, lx, |l|) Fourier grids [rad^-1] of a patch of ``shape`` with ``pixel_size`` (dy, dx) [arcmin]."""
    dy, dx = (p * ARCMIN for p in pixel_size)
    ly = 2 * np.pi * np.fft.fftfreq(shape[-2], dy)
    lx = 2 * np.pi * np.fft.fftfreq(shape[-1], dx)
    ly, lx = np.meshgrid(ly, lx, indexing="ij")
    return ly, lx, np.hypot(ly, lx)


def flat_fft(m, pixel_size):
    """Continuous-convention Fourier transform a(l) = dy dx FFT(m) [units sr] of a patch."""
    dy, dx = (p * ARCMIN for p in pixel_size)
    return np.fft.fft2(m) * dy * dx


def bin_2d(values, lmod, edges):
    """Mean of ``values`` in annuli of |l| (``edges``); returns (centres, binned, counts)."""
    idx = np.digitize(lmod.ravel(), edges) - 1
    n = len(edges) - 1
    ok = (idx >= 0) & (idx < n)
    counts = np.bincount(idx[ok], minlength=n).astype(float)
    sums = np.bincount(idx[ok], weights=values.ravel()[ok], minlength=n)
    lsum = np.bincount(idx[ok], weights=lmod.ravel()[ok], minlength=n)
    with np.errstate(invalid="ignore", divide="ignore"):
        return lsum / counts, sums / counts, counts


def flat_power_spectrum(m1, m2=None, edges=None, pixel_size=None, window=None):
    """Binned flat-sky auto/cross spectrum of a patch: (ell_centres, C_ell [units^2 sr], n_modes).

    ``pixel_size`` (dy, dx) [arcmin] for plain arrays (ndmaps and products know theirs). ``window``
    multiplies both maps; the spectrum is divided by mean(window^2). ``edges`` default: 30 linear bins
    up to the Nyquist |l|.
    """
    s1 = as_map(m1, pixel_size=pixel_size) if not isinstance(m1, SkyMap) else m1
    if s1.kind != "patch":
        s1 = SkyMap(s1.data, "patch", wcs=s1.wcs, pixel_size=_car_pixel_size(s1))
    d1 = s1.data
    d2 = d1 if m2 is None else as_map(m2, pixel_size=s1.pixel_size).data
    w = 1.0 if window is None else np.asarray(window, dtype=float)
    wcorr = float(np.mean(np.broadcast_to(w, d1.shape[-2:]) ** 2))
    _ly, _lx, lmod = flat_lgrid(d1.shape, s1.pixel_size)
    if edges is None:
        edges = np.linspace(0, np.pi / (max(s1.pixel_size) * ARCMIN), 31)
    a1 = flat_fft(d1 * w, s1.pixel_size)
    a2 = a1 if m2 is None else flat_fft(d2 * w, s1.pixel_size)
    area = d1.shape[-2] * d1.shape[-1] * s1.pixel_size[0] * s1.pixel_size[1] * ARCMIN**2
    p2d = (a1 * np.conj(a2)).real / area / wcorr
    centres, cl, counts = bin_2d(p2d, lmod, np.asarray(edges, dtype=float))
    return centres, cl, counts


def _car_pixel_size(sm: SkyMap):
    return patch_pixel_size(sm.shape, sm.wcs)


def binned_spectrum(m1, m2=None, edges=None, lmax: int | None = None, mask=None):
    """(ell_centres, binned C_ell) for any map kind: harmonic for full skies, FFT for patches."""
    sm = as_map(m1)
    if sm.kind == "patch":
        c, cl, _ = flat_power_spectrum(sm, m2, edges=edges, window=mask)
        return c, cl
    cl = power_spectrum(sm, None if m2 is None else as_map(m2), lmax=lmax, mask=mask)
    lmax = len(cl) - 1
    edges = log_edges(2, lmax, 30) if edges is None else edges
    return bin_spectrum(cl, edges)
