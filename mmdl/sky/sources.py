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
    if table_in[0] > 0:  # a table starting at 0 has no fluxes below it but zeros and negatives
        out[low] = flux[low] * (table_out[0] / table_in[0])
    out[high] = flux[high] * (table_out[-1] / table_in[-1])
    out[flux <= 0] = 0.0
    return out


def gather_cells(flux: np.ndarray, stretch: np.ndarray) -> np.ndarray:
    """Network source map (ny, nx) [flux per pixel, >= 0, any unit] -> the same flux gathered into
    one pixel per tile pixel: row y is cut into n = max(1, round(nx / stretch[y])) equal cells, the
    footprints of the network's tile pixels on that row (a tile pixel stands for ``stretch`` CAR
    pixels, 1 / cos(dec)); each pixel belongs to the cell holding its centre (as nearest stitching
    gives it the tile pixel nearest its centre), and each cell's flux goes to its brightest pixel.
    Every row keeps its total, a source becomes a point at any declination, and a row with n = nx
    (cells are pixels: within 0.8 deg of the equator at 4') is unchanged. Returns float64 (ny, nx)."""
    flux = np.asarray(flux, np.float64)
    ny, nx = flux.shape
    out = flux.copy()
    centres = np.arange(nx) + 0.5
    for y in range(ny):
        n = max(1, round(nx / float(stretch[y])))
        if n >= nx:
            continue
        cell = np.minimum((centres * n / nx).astype(np.int64), n - 1)  # non-decreasing, each cell >= 1 pixel
        starts = np.flatnonzero(np.diff(cell, prepend=-1))
        total = np.add.reduceat(flux[y], starts)
        # the brightest pixel of each cell (the last of equals): O(nx), no sort
        peak = np.maximum.reduceat(flux[y], starts)
        brightest = np.maximum.reduceat(np.where(flux[y] == peak[cell], np.arange(nx), -1), starts)
        out[y] = 0.0
        out[y, brightest] = total
    return out


def cell_half_widths(stretch) -> np.ndarray:
    """The peak collapse's half-width [pixels] on each row of gathered cells: round(stretch), >= 1."""
    return np.maximum(np.rint(np.asarray(stretch, np.float64)), 1).astype(np.int64)


def collapse_peaks(flux: np.ndarray, wrap_x: bool = True, half_widths=None) -> np.ndarray:
    """Network source map (ny, nx) [any flux unit per pixel] -> point sources: each local maximum
    of its neighbourhood (ties kept) gets the sum of the positive flux in that neighbourhood,
    every other pixel is zero. The neighbourhood of a pixel in row y is 3 rows by 2 h_y + 1
    columns, h = ``half_widths`` (ny,) ints >= 1 (default 1: 3x3; on a map of gathered cells,
    :func:`gather_cells`, round(stretch) keeps it 3 x 3 tile pixels at every declination). The
    networks draw a source as a blob of a few pixels; the training sky's sources are single
    pixels. ``wrap_x``: the columns close on themselves (full-sky CAR); rows are edge-padded."""
    flux = np.asarray(flux, np.float64)
    ny = flux.shape[0]
    h = np.ones(ny, np.int64) if half_widths is None else np.maximum(np.asarray(half_widths, np.int64), 1)
    mode = ("nearest", "wrap" if wrap_x else "nearest")
    out = np.zeros_like(flux)
    positive = np.maximum(flux, 0.0)
    starts = np.flatnonzero(np.diff(h, prepend=-1))  # runs of rows with one width
    for a, b in zip(starts, [*starts[1:], ny], strict=True):
        lo, hi = max(0, a - 1), min(ny, b + 1)
        size = (3, 2 * int(h[a]) + 1)
        block = flux[lo:hi] if (lo, hi) != (0, ny) else flux
        peak = (block >= ndimage.maximum_filter(block, size=size, mode=mode)) & (block > 0)
        total = ndimage.uniform_filter(positive[lo:hi], size=size, mode=mode) * (size[0] * size[1])
        out[a:b] = np.where(peak, total, 0.0)[a - lo:b - lo]
    return out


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
