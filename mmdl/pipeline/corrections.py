"""Post-network corrections: pixel tables and transfer functions (kappa, ksz, tsz), point-source
recalibration and the kappa mixing.

Everything comes from the model's calibration (``mmdl.pipeline.model``). A smooth field may first
get a monotone pixel table (its raw values onto the reference's quantiles). The transfer
functions are a separable 2-D Fourier filter outer(py, px) and a 1-D harmonic filter on C_ell
scale (applied as almxfl). Each is the identity when absent. Point sources (cib, radio) at 148 GHz are corrected in mJy per pixel
(``mmdl.sky.sources``, or the model's own quantile tables, optionally after collapsing the
network's source blobs to single pixels) and cut at the preset's flux cut. A model may also carry,
per foreground X, a harmonic mixing X' = X + synth((beta_l - 1) X_lm + alpha_l kappa_lm) fitted
(``mmdl.train.transfer.kappa_mixing``) so that X has the reference's auto spectrum and its cross
spectrum with the corrected kappa.
"""

from __future__ import annotations

import os

import numpy as np

from mmdl.geometry.harmonics import car_alm, synthesize_into
from mmdl.sky import apply_flux_cut, cib_flux_correction, mjy_to_uk, radio_flux_correction, uk_to_mjy
from mmdl.sky.sources import collapse_peaks, map_fluxes

REFERENCE_GHZ = 148


def apply_transfer_2d(m: np.ndarray, py: np.ndarray, px: np.ndarray) -> np.ndarray:
    """Filter a CAR map (ny, nx) by outer(py, px) in 2-D Fourier space (numpy FFT order, symmetric)."""
    import ducc0

    ny, nx = m.shape
    if py.shape != (ny,) or px.shape != (nx,):
        raise ValueError(f"2-D transfer function of shape ({py.size}, {px.size}) does not fit a ({ny}, {nx}) map")
    threads = max(1, int(os.environ.get("DUCC0_NUM_THREADS", "1") or 1))  # set per worker (set_threads)
    f = ducc0.fft.r2c(np.ascontiguousarray(m, np.float32), axes=(0, 1), nthreads=threads)
    f *= (py[:, None] * px[None, : nx // 2 + 1]).astype(np.float32)
    return ducc0.fft.c2r(f, axes=(0, 1), lastsize=nx, forward=False, inorm=2, nthreads=threads)


def apply_pixel_table(m: np.ndarray, table_in: np.ndarray, table_out: np.ndarray) -> np.ndarray:
    """Monotone map of pixel values (``mmdl.train.transfer.pixel_table``): interpolated inside the
    table, scaled by the end ratio beyond it when the ends keep their sign (else held at the end)."""
    m = np.asarray(m, np.float64)
    out = np.interp(m, table_in, table_out)
    for beyond, x0, y0 in ((m < table_in[0], table_in[0], table_out[0]), (m > table_in[-1], table_in[-1], table_out[-1])):
        if x0 != 0 and y0 / x0 > 0:
            out[beyond] = m[beyond] * (y0 / x0)
    return out.astype(np.float32)


def apply_transfer_1d(m, geometry, fl: np.ndarray, lmax: int, out=None) -> np.ndarray:
    """Filter a full-sky CAR map (array or memmap) by the harmonic transfer function fl (ell = 0..)
    up to lmax; analysis and synthesis go band by band, writing into ``out`` (default: new array)."""
    from pixell import curvedsky

    lmax = min(lmax, len(fl) - 1)
    alm = curvedsky.almxfl(car_alm(m, geometry.shape, geometry.wcs, lmax), fl[: lmax + 1])
    return synthesize_into(alm, lmax, geometry.shape, geometry.wcs, out)


def apply_kappa_mixing(m, kappa_alm: np.ndarray, geometry, alpha: np.ndarray, beta: np.ndarray, lmax: int,
                       out=None) -> np.ndarray:
    """m + synth((beta - 1) m_lm + alpha kappa_lm) for a full-sky CAR map ``m`` (ny, nx) and the alm
    of the corrected kappa at ``lmax`` (alpha, beta: ell = 0.., padded with the identity); band by
    band into ``out`` (may be ``m``: the analysis completes before the synthesis writes)."""
    from pixell import curvedsky

    n = lmax + 1  # a mixing calibrated to a lower lmax is the identity above it
    a, b = np.zeros(n), np.ones(n)
    a[: min(n, len(alpha))] = alpha[:n]
    b[: min(n, len(beta))] = beta[:n]
    delta = curvedsky.almxfl(car_alm(m, geometry.shape, geometry.wcs, lmax), b - 1.0) + curvedsky.almxfl(kappa_alm, a)
    return synthesize_into(delta, lmax, geometry.shape, geometry.wcs, out, base=m)


def correct_sources(cib_uk: np.ndarray, radio_uk: np.ndarray, pixel_area_sr: np.ndarray, flux_cut_mjy: float,
                    calibration: dict | None = None):
    """148 GHz source maps [uK_CMB] -> corrected and cut [uK_CMB]; ``pixel_area_sr`` broadcasts (rows, 1).

    A model calibrated by ``mmdl.train.transfer`` carries quantile tables ``src_<comp>_in/_out``
    [mJy], used instead of the paper's fixed corrections (which were fitted to the paper's networks),
    and, where ``src_<comp>_peaks`` is set, applied to the network's blobs collapsed to single
    pixels (:func:`mmdl.sky.sources.collapse_peaks`; pass whole rows, with one halo row above and
    below a block of the map, as :func:`correct_source_rows` does)."""
    cal = calibration or {}
    fixed = {"cib": cib_flux_correction, "radio": radio_flux_correction}
    out = []
    for comp, m in (("cib", cib_uk), ("radio", radio_uk)):
        mjy = uk_to_mjy(m, REFERENCE_GHZ, pixel_area_sr)
        if f"src_{comp}_in" in cal:
            if int(cal.get(f"src_{comp}_peaks", 0)):
                mjy = collapse_peaks(mjy)
            mjy = map_fluxes(mjy, cal[f"src_{comp}_in"], cal[f"src_{comp}_out"])
        else:
            mjy = fixed[comp](mjy)
        out.append(apply_flux_cut(mjy, flux_cut_mjy))
    cib, radio = out
    return (mjy_to_uk(cib, REFERENCE_GHZ, pixel_area_sr).astype(np.float32),
            mjy_to_uk(radio, REFERENCE_GHZ, pixel_area_sr).astype(np.float32))


def correct_source_rows(cib, radio, y0: int, y1: int, area_of_rows, flux_cut_mjy: float, calibration=None):
    """Rows [y0, y1) of the corrected 148 GHz (cib, radio) maps [uK_CMB] from full-map arrays,
    reading one halo row on each side so that the peak collapse sees every neighbour.
    ``area_of_rows(a, b)`` -> pixel areas [sr] of rows a:b, shape (b - a, 1)."""
    a, b = max(0, y0 - 1), min(cib.shape[0], y1 + 1)
    c, r = correct_sources(np.asarray(cib[a:b]), np.asarray(radio[a:b]), area_of_rows(a, b), flux_cut_mjy,
                           calibration)
    return c[y0 - a:y1 - a], r[y0 - a:y1 - a]
