"""Post-processing of network point sources at 148 GHz, on fluxes in mJy per pixel (paper section 3.5).

The network over-produces bright CIB sources and mis-shapes the radio counts; these empirical maps fix
the counts, and the flux cut removes the bright sources a survey would mask. Catalogue sources are
put onto CAR maps by :func:`bin_sources`.
"""

import numpy as np
from pixell import enmap
from scipy import ndimage

from mmdl.geometry import is_fullsky

CIB_GAIN = 1.1
CIB_KNEE_MJY = 1.0
CIB_POWER = 0.63
RADIO_BOXCOX_LAMBDA = 1.25
FLUX_CUT_MJY = 7.0


def cib_flux_correction(flux_mjy, gain=CIB_GAIN, knee_mjy=CIB_KNEE_MJY, power=CIB_POWER):
    """CIB: S -> gain * S, then S -> S**power where S > knee_mjy [mJy]. Returns a new float array."""
    s = np.asarray(flux_mjy, dtype=np.float64) * gain
    bright = s > knee_mjy
    s[bright] = s[bright] ** power
    return s


def radio_flux_correction(flux_mjy, lam=RADIO_BOXCOX_LAMBDA):
    """Radio: Box-Cox of (S + 1), S -> ((S + 1)**lam - 1) / lam [mJy]; maps 0 to 0."""
    s = np.asarray(flux_mjy, dtype=np.float64)
    return ((s + 1.0) ** lam - 1.0) / lam


def apply_flux_cut(flux_mjy, cut_mjy=FLUX_CUT_MJY):
    """Zero every pixel brighter than ``cut_mjy`` [mJy] (the survey's bright-source mask). New array."""
    s = np.array(flux_mjy, dtype=np.float64, copy=True)
    s[s > cut_mjy] = 0.0
    return s


def map_fluxes(flux: np.ndarray, table_in: np.ndarray, table_out: np.ndarray) -> np.ndarray:
    """Apply a model's source quantile table (made by ``mmdl.train.calibrate``) to fluxes [mJy]:
    interpolated inside, proportional below the first and above the last entry; zero stays zero."""
    flux = np.asarray(flux, np.float64)
    out = np.interp(flux, table_in, table_out)
    low, high = flux < table_in[0], flux > table_in[-1]
    out[low] = flux[low] * (table_out[0] / table_in[0])
    out[high] = flux[high] * (table_out[-1] / table_in[-1])
    out[flux <= 0] = 0.0
    return out


def collapse_peaks(flux: np.ndarray, wrap_x: bool = True) -> np.ndarray:
    """Network source map (ny, nx) [any flux unit per pixel] -> point sources: each local maximum
    of its 3x3 neighbourhood (ties kept) gets the sum of the positive flux in that neighbourhood,
    every other pixel is zero. The networks draw a source as a blob of a few pixels; the
    training sky's sources are single pixels. ``wrap_x``: the columns close on themselves (full-sky
    CAR); rows are edge-padded."""
    flux = np.asarray(flux, np.float64)
    mode = ("nearest", "wrap" if wrap_x else "nearest")
    peak = (flux >= ndimage.maximum_filter(flux, size=3, mode=mode)) & (flux > 0)
    total = ndimage.uniform_filter(np.maximum(flux, 0.0), size=3, mode=mode) * 9.0
    return np.where(peak, total, 0.0)


def pixel_index(ra_deg, dec_deg, shape, wcs) -> np.ndarray:
    """Flat index of the nearest CAR pixel of each position (RA wrapped on full-sky maps); -1 off the map."""


    pix = enmap.sky2pix(shape, wcs, np.radians([np.asarray(dec_deg), np.asarray(ra_deg)]))
    iy = np.rint(pix[0]).astype(np.int64)
    ix = np.rint(pix[1]).astype(np.int64)
    ny, nx = shape[-2:]
    if is_fullsky(shape, wcs):
        ix = np.mod(ix, nx)
        iy = np.clip(iy, 0, ny - 1)
    keep = (iy >= 0) & (iy < ny) & (ix >= 0) & (ix < nx)
    return np.where(keep, iy * nx + ix, -1)


def bin_sources(ra_deg, dec_deg, flux, shape, wcs) -> np.ndarray:
    """Sum of ``flux`` per CAR pixel (nearest pixel centre), float64 (ny, nx)."""
    pix = pixel_index(ra_deg, dec_deg, shape, wcs)
    keep = pix >= 0
    ny, nx = shape[-2:]
    return np.bincount(pix[keep], weights=np.asarray(flux, float)[keep], minlength=ny * nx).reshape(ny, nx)
