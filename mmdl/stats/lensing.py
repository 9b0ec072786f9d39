"""Temperature quadratic-estimator lensing reconstruction on flat patches (Hu & Okamoto 2002), its cross
spectrum with the input kappa, and the percent bias from foregrounds (the paper's Figures on 4-point
functions: CMB multipoles l in [100, 3000], white noise 10 uK-arcmin, 1.3' Gaussian beam).

Conventions: continuous flat-sky Fourier transforms a(l) = int d^2x m(x) e^{-i l.x}; the lensed
response f(l1, l2) = (L.l1) C_l1 + (L.l2) C_l2 with the lensed C^TT (close to the gradient spectrum);
kappa(L) = L^2 phi(L) / 2. The patch is treated as periodic: apodize real-sky patches first. Products
of filtered fields are formed on a 2x finer grid (Fourier zero-padding), so nothing aliases.
"""

from __future__ import annotations

import numpy as np
from pixell import enmap, lensing

from mmdl.stats._maps import ARCMIN, as_map
from mmdl.stats.spectra import flat_lgrid, flat_power_spectrum

PAPER = {"lmin": 100, "lmax": 3000, "noise_uk_arcmin": 10.0, "beam_fwhm_arcmin": 1.3}


def beam_transfer(ell, fwhm_arcmin: float) -> np.ndarray:
    """Gaussian beam B_l = exp(-l(l+1) sigma^2 / 2), sigma = FWHM / sqrt(8 ln 2)."""
    sigma = fwhm_arcmin * ARCMIN / np.sqrt(8 * np.log(2))
    return np.exp(-0.5 * ell * (ell + 1) * sigma**2)


def noise_power(noise_uk_arcmin: float) -> float:
    """White-noise N_l [uK^2 sr] of a map with ``noise_uk_arcmin`` [uK arcmin]."""
    return float((noise_uk_arcmin * ARCMIN) ** 2)


def observe(t, pixel_size=None, beam_fwhm_arcmin: float = PAPER["beam_fwhm_arcmin"],
            noise_uk_arcmin: float = PAPER["noise_uk_arcmin"], seed=0) -> np.ndarray:
    """Convolve a patch [uK] with a Gaussian beam and add white noise (FFT; periodic patch)."""
    sm = as_map(t, pixel_size=pixel_size)
    _, _, lmod = flat_lgrid(sm.shape, sm.pixel_size)
    out = np.fft.ifft2(np.fft.fft2(sm.data) * beam_transfer(lmod, beam_fwhm_arcmin)).real
    if noise_uk_arcmin:
        rng = np.random.default_rng(seed)
        pix_arcmin = np.sqrt(sm.pixel_size[0] * sm.pixel_size[1])
        out = out + rng.standard_normal(sm.shape) * noise_uk_arcmin / pix_arcmin
    return out


def _embed(x, shape2):
    """Place a Fourier array (fft order) into a larger Fourier grid (zero-padding = band-limited
    upsampling)."""
    ny, nx = x.shape
    iy = np.fft.fftfreq(ny, 1 / ny).astype(int) % shape2[0]
    ix = np.fft.fftfreq(nx, 1 / nx).astype(int) % shape2[1]
    z = np.zeros(shape2, dtype=complex)
    z[np.ix_(iy, ix)] = x
    return z, (iy, ix)


def _conv(x, y, area):
    """int d^2l/(2 pi)^2 X(l) Y(L - l) on the grid of X (continuous convention), without aliasing."""
    shape2 = (2 * x.shape[0], 2 * x.shape[1])
    zx, (iy, ix) = _embed(x, shape2)
    zy, _ = _embed(y, shape2)
    n2 = shape2[0] * shape2[1]
    prod = np.fft.ifft2(zx) * np.fft.ifft2(zy)
    return (n2 / area) * np.fft.fft2(prod)[np.ix_(iy, ix)]


def _filters(shape, pixel_size, cl_tt, cl_total, lmin, lmax):
    ly, lx, lmod = flat_lgrid(shape, pixel_size)
    ell = np.arange(len(cl_tt))
    band = (lmod >= lmin) & (lmod <= lmax)
    c = np.interp(lmod, ell, cl_tt)
    ctot = np.interp(lmod, ell, cl_total)
    inv = np.where(band, 1.0 / np.where(band, ctot, 1.0), 0.0)
    return ly, lx, lmod, c, inv


def qe_normalization(shape, pixel_size, cl_tt, cl_total, lmin=PAPER["lmin"],
                     lmax=PAPER["lmax"]) -> np.ndarray:
    """A(L) of the TT estimator for phi on the patch's Fourier grid [sr]; kappa noise N0 = L^4 A / 4."""
    ly, lx, _, c, inv = _filters(shape, pixel_size, cl_tt, cl_total, lmin, lmax)
    area = shape[0] * shape[1] * pixel_size[0] * pixel_size[1] * ARCMIN**2
    comp = {"y": ly, "x": lx}
    total = np.zeros(shape, dtype=complex)
    for i, j, mult in (("x", "x", 1), ("y", "y", 1), ("x", "y", 2)):
        t1 = _conv(comp[i] * comp[j] * c**2 * inv, inv, area)
        t2 = _conv(comp[i] * c * inv, comp[j] * c * inv, area)
        total += mult * comp[i] * comp[j] * (t1 + t2)
    ainv = total.real
    with np.errstate(divide="ignore"):
        return np.where(ainv > 0, 1.0 / np.where(ainv > 0, ainv, 1.0), 0.0)


def reconstruct_kappa(t_obs, cl_tt, pixel_size=None, lmin=PAPER["lmin"], lmax=PAPER["lmax"],
                      beam_fwhm_arcmin=PAPER["beam_fwhm_arcmin"], noise_uk_arcmin=PAPER["noise_uk_arcmin"],
                      cl_extra=None, norm=None):
    """TT quadratic-estimator kappa map of an observed (beam-convolved, noisy) temperature patch [uK].

    ``cl_tt``: lensed C^TT [uK^2 sr] on ell = 0.. (response and filter); the filter's total power is
    C^TT + N_l / B_l^2 (+ ``cl_extra``, e.g. foreground power). Returns (kappa_hat map, A(L) grid).
    """
    sm = as_map(t_obs, pixel_size=pixel_size)
    nyq = np.pi / (max(sm.pixel_size) * ARCMIN)
    if lmax > nyq:
        raise ValueError(f"lmax {lmax} exceeds the patch's Nyquist multipole {nyq:.0f}; use a finer patch")
    cl_tt = np.asarray(cl_tt, dtype=float)
    ell = np.arange(len(cl_tt))
    bl = beam_transfer(ell, beam_fwhm_arcmin)
    with np.errstate(divide="ignore", over="ignore"):
        ntot = cl_tt + noise_power(noise_uk_arcmin) / np.maximum(bl, 1e-30) ** 2
    if cl_extra is not None:
        ntot = ntot + np.asarray(cl_extra, dtype=float)[: len(ntot)]
    ly, lx, lmod, c, inv = _filters(sm.shape, sm.pixel_size, cl_tt, ntot, lmin, lmax)
    area = sm.shape[0] * sm.shape[1] * sm.pixel_size[0] * sm.pixel_size[1] * ARCMIN**2
    dy, dx = (p * ARCMIN for p in sm.pixel_size)
    tl = np.fft.fft2(sm.data) * dy * dx
    b2d = beam_transfer(lmod, beam_fwhm_arcmin)
    tl = np.where(inv > 0, tl / np.maximum(b2d, 1e-30), 0.0)
    w = tl * inv
    phi_un = ly * _conv(ly * c * w, w, area) + lx * _conv(lx * c * w, w, area)
    a = qe_normalization(sm.shape, sm.pixel_size, cl_tt, ntot, lmin, lmax) if norm is None else norm
    kappa_l = 0.5 * lmod**2 * a * phi_un
    kappa_l[0, 0] = 0
    return np.fft.ifft2(kappa_l).real / (dy * dx), a


def reconstruction_cross(kappa_hat, kappa_in, edges, pixel_size=None, window=None):
    """(L centres, C_L^{kappa_hat kappa_in}, C_L^{kappa_in kappa_in}) binned in ``edges``."""
    sm = as_map(kappa_in, pixel_size=pixel_size)
    lc, cross, _ = flat_power_spectrum(sm, kappa_hat, edges=edges, window=window)
    _, auto, _ = flat_power_spectrum(sm, edges=edges, window=window)
    return lc, cross, auto


def foreground_bias(cross_biased, cross_clean) -> np.ndarray:
    """Percent bias 100 (C_L^{k_hat[T+fg] k} / C_L^{k_hat[T] k} - 1) of the reconstruction-input cross
    spectrum."""
    return 100.0 * (np.asarray(cross_biased) / np.asarray(cross_clean) - 1.0)


def lens_patch(t_unlensed, kappa, order: int = 3):
    """Lens a CAR patch (pixell ndmap, periodic) by a kappa patch on the same geometry:
    phi(L) = 2 kappa(L) / L^2, displacement grad phi, pixell ``lensing.lens_map``."""
    sm = as_map(kappa)
    _, _, lmod = flat_lgrid(sm.shape, sm.pixel_size)
    kl = np.fft.fft2(sm.data)
    with np.errstate(divide="ignore", invalid="ignore"):
        phil = np.where(lmod > 0, 2 * kl / np.where(lmod > 0, lmod, 1.0) ** 2, 0.0)
    phi = enmap.ndmap(np.fft.ifft2(phil).real, t_unlensed.wcs)
    return lensing.lens_map(t_unlensed, enmap.grad(phi), order=order)
