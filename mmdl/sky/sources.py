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
SPLIT_K_MAX = 16  # cells of up to 16 pixels are split (at 4': |dec| < 86.4 deg)
SPLIT_POINTS = 512  # quantile levels of the reference's pixel fluxes per cell size
SPLIT_BANK = 8  # candidate pixel tuples drawn per cell
SPLIT_GRID = 8192  # even quantile levels the draws index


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


def row_cells(nx: int, stretch: float) -> np.ndarray | None:
    """Start pixels (n,) of the n = max(1, round(nx / stretch)) equal cells of a ring of ``nx``
    pixels, the footprints of the network's tile pixels on that row (a tile pixel stands for
    ``stretch`` CAR pixels, 1 / cos(dec)); each pixel belongs to the cell holding its centre, so
    cells are floor or ceil(nx / n) pixels. None where n >= nx (cells are pixels)."""
    n = max(1, round(nx / float(stretch)))
    if n >= nx:
        return None
    cell = np.minimum(((np.arange(nx) + 0.5) * n / nx).astype(np.int64), n - 1)  # non-decreasing
    return np.flatnonzero(np.diff(cell, prepend=-1))


def gather_cells(flux: np.ndarray, stretch: np.ndarray) -> np.ndarray:
    """Network source map (ny, nx) [flux per pixel, >= 0, any unit] -> the same flux gathered into
    one pixel per tile pixel: each row's cells (:func:`row_cells`; nearest stitching gives a pixel
    the tile pixel nearest its centre), each cell's flux in its brightest pixel. Every row keeps
    its total, a source becomes a point at any declination, and a row whose cells are pixels
    (within 0.8 deg of the equator at 4') is unchanged. Returns float64 (ny, nx)."""
    flux = np.asarray(flux, np.float64)
    ny, nx = flux.shape
    out = flux.copy()
    for y in range(ny):
        starts = row_cells(nx, stretch[y])
        if starts is None:
            continue
        cell = np.repeat(np.arange(len(starts)), np.diff(starts, append=nx))
        total = np.add.reduceat(flux[y], starts)
        # the brightest pixel of each cell (the last of equals): O(nx), no sort
        peak = np.maximum.reduceat(flux[y], starts)
        brightest = np.maximum.reduceat(np.where(flux[y] == peak[cell], np.arange(nx), -1), starts)
        out[y] = 0.0
        out[y, brightest] = total
    return out


def _cells_of_size(starts: np.ndarray, nx: int, k: int) -> np.ndarray:
    """(m, k) pixel indices of the cells of ``k`` pixels of a row (cell starts ``starts``)."""
    sizes = np.diff(starts, append=nx)
    return starts[sizes == k][:, None] + np.arange(k)


def split_levels(points: int = SPLIT_POINTS) -> np.ndarray:
    """Quantile levels for :func:`fit_cell_splits`: evenly spaced to 0.99, then geometrically
    closer to 1 (the bright tail); increasing, from 0 to 1."""
    tail = points // 4
    return np.unique(np.concatenate([np.linspace(0.0, 0.99, points - tail, endpoint=False),
                                     1 - np.geomspace(0.01, 1e-7, tail - 1), [1.0]]))


def fit_cell_splits(maps, stretch: np.ndarray, k_max: int = SPLIT_K_MAX, points: int = SPLIT_POINTS
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The flux distribution of a reference sky's pixels in cells of k pixels, for
    :func:`split_cells`.

    ``maps``: reference source maps, each (ny, nx) [flux per pixel, >= 0, e.g. mJy], cut into
    each row's cells (:func:`row_cells` with ``stretch`` (ny,)). Returns ``levels``
    (:func:`split_levels`) and ``flux`` (k_max - 1, levels): row k - 2 the quantiles at those
    levels of the pixels (zeros included) of all cells of k pixels, k = 2..``k_max`` (NaN: no
    such cells)."""
    found: dict[int, list] = {k: [] for k in range(2, k_max + 1)}
    for m in maps:
        m = np.asarray(m, np.float64)
        nx = m.shape[1]
        for y in range(m.shape[0]):
            starts = row_cells(nx, stretch[y])
            if starts is None:
                continue
            for k in np.unique(np.diff(starts, append=nx)):
                if 2 <= k <= k_max:
                    found[int(k)].append(m[y, _cells_of_size(starts, nx, int(k))].ravel())
    levels = split_levels(points)
    flux = np.full((k_max - 1, len(levels)), np.nan)
    for k, pixels in found.items():
        if pixels and sum(len(p) for p in pixels):
            flux[k - 2] = np.quantile(np.concatenate(pixels), levels)
    return levels, flux


def split_cells(flux: np.ndarray, stretch: np.ndarray, levels: np.ndarray, quantiles: np.ndarray,
                rng_of_row, rows=None, bank: int = SPLIT_BANK) -> np.ndarray:
    """Share each cell's flux among its pixels as the reference sky's pixels would hold it (the
    inverse of :func:`gather_cells` in distribution).

    ``flux`` (rows, nx) [flux per pixel, >= 0]; ``stretch`` (rows,); ``levels``, ``quantiles``
    (k_max - 1, levels) from :func:`fit_cell_splits`; ``rows``: the map rows they are (default
    0..rows - 1), each drawn from ``rng_of_row(row)``. For the cells of k pixels of a row
    (2 <= k <= k_max), ``bank`` times as many k-tuples of independent pixels are drawn from the
    reference's pixel distribution (at ``SPLIT_GRID`` even quantile levels); a cell with total
    F > 0 takes a tuple of positive sum nearest F (one of the three nearest, at random), scaled
    to F. The draws are made for every cell, lit or not, so that any block of rows, or a patch
    whose cells hold the same fluxes, gives the same pixels. Totals per cell are kept exactly,
    zero stays zero, no pixel turns negative; cells of one pixel or of more than k_max stay as
    they are. Returns float64."""
    flux = np.asarray(flux, np.float64)
    out = flux.copy()
    nrow, nx = flux.shape
    k_max = quantiles.shape[0] + 1
    # each row of quantiles on SPLIT_GRID even levels: a draw is an index (a lookup, not an interp)
    grid = np.array([np.interp(np.linspace(0, 1, SPLIT_GRID), levels, q) for q in quantiles])
    for i, y in enumerate(range(nrow) if rows is None else rows):
        starts = row_cells(nx, stretch[i])
        if starts is None:
            continue
        rng = rng_of_row(int(y))
        for k in np.unique(np.diff(starts, append=nx)):
            k = int(k)
            if not 2 <= k <= k_max or not np.isfinite(quantiles[k - 2, 0]):
                continue
            pix = _cells_of_size(starts, nx, k)
            tuples = grid[k - 2][rng.integers(0, SPLIT_GRID, size=(bank * len(pix), k))]
            jitter = rng.integers(-1, 2, len(pix))
            sums = tuples.sum(1)
            order = np.argsort(sums, kind="stable")
            order = order[sums[order] > 0]
            total = flux[i, pix].sum(1)
            lit = total > 0
            if not order.size or not lit.any():
                continue
            ranked, want = sums[order], total[lit]
            at = np.clip(np.searchsorted(ranked, want), 1, max(order.size - 1, 1))
            above = np.minimum(at, order.size - 1)
            near = np.where(np.abs(ranked[at - 1] - want) <= np.abs(ranked[above] - want), at - 1, above)
            pick = order[np.clip(near + jitter[lit], 0, order.size - 1)]
            out[i, pix[lit]] = want[:, None] * (tuples[pick] / sums[pick, None])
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
