"""Stitching: put tiles back onto their CAR rows by 1-D interpolation, taper-weighted overlap-add.

Within a band, every tile row j maps onto one CAR row; its samples (at the stretched positions of
:mod:`mmdl.geometry.extract`) are interpolated onto the integer pixels they span, linearly (smooth
fields; 'cubic' is a sharper option) or by nearest sample (point sources), after multiplying by the
2-D cosine taper. The map is the sum of these contributions divided by the sum of the interpolated
tapers; weights are computed on the fly, per band.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import numpy as np
from scipy import ndimage

from mmdl.geometry.kernels import bspline_weights
from mmdl.geometry.tiles import Tiling, check_extraction, reference_positions, row_targets

STITCH_METHODS = ("linear", "nearest", "cubic", "quintic")
PIECEWISE_METHODS = {"linear", "nearest"}  # stitched by cumulative sums of pieces where stretched
PIECEWISE_STRETCH = 2.0  # from this stretch on (|dec| > 60 deg), where taps cost more than the pieces


def row_taps(u: np.ndarray, method: str, tile: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Interpolation taps [(k, w), ...] of tile samples for target positions u [tile pixels].

    'nearest': the nearest sample; 'linear': the two neighbours; 'cubic': Keys cubic convolution
    (a = -1/2) on four neighbours, clamped at the tile edge; 'quintic': the quintic B-spline on six
    neighbours, mirrored at the tile edge, to be applied to the spline coefficients of the samples
    (``scipy.ndimage.spline_filter1d``, order 5, mode 'mirror'): the interpolating quintic spline.
    """
    if method == "nearest":
        return [(np.clip(np.rint(u).astype(np.int64), 0, tile - 1), np.ones_like(u))]
    if method == "linear":
        k0 = np.clip(np.floor(u).astype(np.int64), 0, tile - 2)
        f = u - k0
        return [(k0, 1 - f), (k0 + 1, f)]
    k0 = np.floor(u).astype(np.int64)
    f = u - k0
    if method == "quintic":
        return [(_mirror(k0 + d, tile), w) for d, w in bspline_weights(f, 5)]
    w = (((-0.5 * f + 1.0) * f - 0.5) * f, (1.5 * f - 2.5) * f * f + 1.0,
         ((-1.5 * f + 2.0) * f + 0.5) * f, (0.5 * f - 0.5) * f * f)
    return [(np.clip(k0 + d, 0, tile - 1), wd) for d, wd in zip((-1, 0, 1, 2), w)]


def _mirror(k: np.ndarray, n: int) -> np.ndarray:
    period = 2 * (n - 1)
    k = np.mod(k, period)
    return np.where(k > n - 1, period - k, k)


def _row_pixels(tiling: Tiling, band: int, j: int, extraction: str):
    """The CAR pixels (cols, n) that tile row ``j`` of each tile column spans (unwrapped), their
    position u (cols or 1, n) in tile samples, a (cols, n) mask of the valid ones (or None), and
    for 'reference' positions the nearest sample (cols, n) by the reference's rule."""
    t, cols = tiling.tile, tiling.columns(band)
    if extraction != "reference":
        targets, u = row_targets(tiling.band_stretch(band)[j], t)
        return targets[None, :] + tiling.col_offsets(band)[:, None], u[None, :], None, None
    # the reference: scipy interp1d on the row's float32 x, at the integers ceil(x[0]) .. floor(x[-1])
    x = reference_positions(tiling, band, j)[0]  # (cols, t)
    lo, hi = np.ceil(x[:, 0]).astype(np.int64), np.floor(x[:, -1]).astype(np.int64)
    pix = lo[:, None] + np.arange((hi - lo).max() + 1)[None, :]
    keep = pix <= hi[:, None]
    pix = np.minimum(pix, hi[:, None])
    # one sorted array: column c's samples and pixels offset by c * span (exact in float64)
    span = float(np.ceil(x[:, -1].max() - x[:, 0].min()) + 2)
    off = span * np.arange(cols)[:, None]
    k = np.searchsorted((x + off).ravel(), (pix + off).ravel()).reshape(pix.shape)
    k = k - t * np.arange(cols)[:, None]
    k = np.clip(k, 1, t - 1)  # interp1d's bracket (k - 1, k)
    xl, xh = _gather(x, k - 1), _gather(x, k)
    u = (k - 1) + (pix - xl) / (xh - xl)
    mid = _reference_midpoints(x)
    near = np.searchsorted((mid + off).ravel(), (pix + off).ravel()).reshape(pix.shape)
    near = near - (t - 1) * np.arange(cols)[:, None]
    return pix, u, keep, near


def _row_samples(tiling: Tiling, band: int, j: int, extraction: str):
    """Tile row ``j``'s sample positions x (cols, tile) [CAR pixels, unwrapped, increasing] and the
    first and last pixel (cols,) it covers, as :func:`_row_pixels` spans them."""
    t = tiling.tile
    if extraction != "reference":
        s = float(tiling.band_stretch(band)[j])
        targets, _ = row_targets(s, t)
        off = tiling.col_offsets(band)[:, None]
        p0 = (t - 1) / 2 * (1 - s)
        return p0 + s * np.arange(t)[None, :] + off, targets[0] + off[:, 0], targets[-1] + off[:, 0]
    x = reference_positions(tiling, band, j)[0]
    return x, np.ceil(x[:, 0]).astype(np.int64), np.floor(x[:, -1]).astype(np.int64)


def _nearest_switches(tiling: Tiling, band: int, j: int, extraction: str, x: np.ndarray, lo: np.ndarray):
    """(cols, tile - 1): the first pixel whose nearest sample is k (k = 1..tile - 1), by the rule
    :func:`row_taps` ('nearest') or, for 'reference' positions, :func:`_row_pixels`' applies."""
    t = tiling.tile
    if extraction == "reference":  # the nearest sample is the number of midpoints below p
        return np.maximum(np.floor(_reference_midpoints(x)).astype(np.int64) + 1, lo[:, None])
    s = float(tiling.band_stretch(band)[j])
    p0 = (t - 1) / 2 * (1 - s)
    k = np.arange(1, t)
    guess = np.ceil(p0 + (k - 0.5) * s).astype(np.int64)  # within a pixel of the switch

    def nearest(p):
        return np.clip(np.rint(np.clip((p - p0) / s, 0, t - 1)), 0, t - 1)

    first = np.where(nearest(guess - 1) >= k, guess - 1, np.where(nearest(guess) >= k, guess, guess + 1))
    return np.maximum(first[None, :] + tiling.col_offsets(band)[:, None], lo[:, None])


def _piecewise_sum(starts: np.ndarray, a: np.ndarray, b, hi: np.ndarray, origin: int, end: int, nx: int,
                   periodic: bool) -> np.ndarray:
    """Sum over columns of piecewise-linear functions on CAR pixels, folded onto a row (nx,).

    Column c is a + b p on pieces k = 0..n-1, from pixel ``starts[c, k]`` (non-decreasing) to the
    next piece's start (the last to ``hi[c]``); a, b (cols, n), b None for constants; p counted
    from ``origin`` (at most the smallest start) to ``end`` (at least the largest ``hi``). One
    cumulative sum of the pieces' differences: O(pixels + pieces), not O(pixels x columns). The
    coefficients are rounded to integer multiples of 2^-40 of their largest, so the sums are exact
    in float64: a pixel no piece reaches, or reached by zero pieces only, is exactly 0, and columns
    of zeros change no bit. Unwrapped pixels fold modulo nx (``periodic``) or are dropped outside
    the row."""
    length = end + 2 - origin
    where = np.concatenate([(starts - origin).ravel(), hi + 1 - origin])

    def cumulative(c):
        scale = float(np.abs(c).max(initial=0.0))
        if scale == 0.0:
            return np.zeros(length - 1)
        quantum = scale * 2.0 ** -40
        units = np.rint(c / quantum)
        steps = np.concatenate([np.diff(units, axis=1, prepend=0).ravel(), -units[:, -1]])
        return np.cumsum(np.bincount(where, steps, length))[:-1] * quantum

    f = cumulative(a)
    if b is not None:
        f += cumulative(b) * np.arange(length - 1)
    if not periodic:
        lo_cut, hi_cut = max(0, -origin), min(length - 1, nx - origin)
        out = np.zeros(nx)
        if hi_cut > lo_cut:
            out[origin + lo_cut:origin + hi_cut] = f[lo_cut:hi_cut]
        return out
    lead = origin % nx
    full = -(-(lead + f.size) // nx) * nx
    return np.pad(f, (lead, full - lead - f.size)).reshape(-1, nx).sum(0)


def _linear_starts(x: np.ndarray, lo: np.ndarray) -> np.ndarray:
    """First pixels (cols, tile - 1) of the linear pieces at sample positions x (cols, tile) from
    pixel ``lo``: piece k joins samples k and k + 1."""
    starts = np.concatenate([lo[:, None], np.floor(x[:, 1:-1]).astype(np.int64) + 1], axis=1)
    return np.maximum.accumulate(starts, axis=1)


def _linear_coefficients(x: np.ndarray, values: np.ndarray, origin: int):
    """a, b (cols, tile - 1) of the linear interpolant a + b p of ``values`` (cols, tile) at
    positions x on each piece (:func:`_linear_starts`), p counted from ``origin``."""
    slope = np.diff(values, axis=1) / np.diff(x, axis=1)
    return values[:, :-1] - slope * (x[:, :-1] - origin), slope


def stitch_row_pieces(tiles_j, tiling: Tiling, band: int, j: int, methods, extraction: str, taper,
                      active, num_j, den_j) -> None:
    """Tile row j of the channels whose method is 'linear' or 'nearest' (others are left alone)
    into ``num_j``, ``den_j`` (C, nx), by :func:`_piecewise_sum`: the sums of :func:`stitch_band`'s
    pixel-by-pixel taps to float rounding, at a cost that does not grow with the stretch (90 s
    against 2 s for a polar band at 0.5'). ``tiles_j`` (cols, C, tile): the tiles' row j."""
    nx = tiling.shape[1]
    x, lo, hi = _row_samples(tiling, band, j, extraction)
    origin, end = int(lo.min()), int(hi.max())
    weights = taper[None, :] * taper[j]
    a_cols = slice(None) if active is None else np.asarray(active)
    for mt in set(methods) & PIECEWISE_METHODS:
        chans = [c for c in range(len(methods)) if methods[c] == mt]
        if mt == "linear":
            starts = _linear_starts(x, lo)
            a, b = _linear_coefficients(x, np.broadcast_to(weights, x.shape), origin)
            wrow = _piecewise_sum(starts, a, b, hi, origin, end, nx, tiling.periodic)
            for c in chans:
                a, b = _linear_coefficients(x[a_cols], tiles_j[a_cols, c] * weights, origin)
                num_j[c] = _piecewise_sum(starts[a_cols], a, b, hi[a_cols], origin, end, nx, tiling.periodic)
                den_j[c] = wrow
        else:
            sw = np.minimum(_nearest_switches(tiling, band, j, extraction, x, lo), hi[:, None] + 1)
            starts = np.concatenate([lo[:, None], sw], axis=1)
            wrow = _piecewise_sum(starts, np.broadcast_to(weights, x.shape), None, hi, origin, end, nx,
                                  tiling.periodic)
            for c in chans:
                num_j[c] = _piecewise_sum(starts[a_cols], tiles_j[a_cols, c] * weights, None, hi[a_cols],
                                          origin, end, nx, tiling.periodic)
                den_j[c] = wrow


def _reference_midpoints(x: np.ndarray) -> np.ndarray:
    """The midpoints (cols, tile - 1) between the reference's samples x, in float32 as its nearest
    rule takes them."""
    return ((x[:, 1:].astype(np.float32) + x[:, :-1].astype(np.float32)) / np.float32(2)).astype(np.float64)


def _gather(v: np.ndarray, k: np.ndarray) -> np.ndarray:
    """v (cols, tile) at sample indices k, (1, n) shared by all columns or (cols, n) (a 1-D take of
    the flat rows: several times faster than ``take_along_axis``). k must lie in [0, tile): an index
    past a row reads the next row, unchecked (every caller clips)."""
    if k.shape[0] == 1:
        return v[:, k[0]]
    return np.take(np.ascontiguousarray(v).ravel(), k + v.shape[1] * np.arange(v.shape[0])[:, None])


def stitch_band(tiles, tiling: Tiling, band: int, methods, extraction: str = "exact", active=None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Weighted contributions of one band's tiles to its CAR rows.

    tiles: (columns, C, tile, tile) (``tiling.columns(band)``); methods: one of ``STITCH_METHODS``
    per channel (or one for all); ``extraction``: the sample positions the tiles were cut at
    ('exact', 'sky' or 'reference');
    ``active``: the columns whose tiles may be non-zero (None: all); the others must be zeros and are
    skipped, which changes no sum (a patch run).
    Returns (numerator, weight), each (C, tile, nx) float32, for CAR rows ``tiling.band_rows(band)``;
    the stitched map is numerator / weight once every band touching a row has been added.
    """
    tiles = np.asarray(tiles)
    check_extraction(extraction, tiling)
    cols, t = tiling.columns(band), tiling.tile
    if tiles.ndim != 4 or tiles.shape[0] != cols or tiles.shape[2:] != (t, t):
        raise ValueError(f"band tiles must have shape ({cols}, C, {t}, {t}); got {tiles.shape}")
    nch = tiles.shape[1]
    methods = [methods] * nch if isinstance(methods, str) else list(methods)
    if len(methods) != nch or any(mt not in STITCH_METHODS for mt in methods):
        raise ValueError(f"need one method per channel from {STITCH_METHODS}; "
                         f"got {methods} for {nch} channels")
    tiling.check_band(band)
    nx = tiling.shape[1]
    taper = tiling.taper()
    coef_taper = ndimage.spline_filter1d(taper, order=5, mode="mirror")  # for 'quintic'
    num = np.zeros((nch, t, nx), np.float32)
    den = np.zeros((nch, t, nx), np.float32)
    stretch = tiling.band_stretch(band)
    for j in range(t):
        pieces = set(methods) & PIECEWISE_METHODS if stretch[j] >= PIECEWISE_STRETCH else set()
        if pieces:
            stitch_row_pieces(tiles[:, :, j, :], tiling, band, j, methods, extraction, taper, active,
                              num[:, j], den[:, j])
            if pieces == set(methods):
                continue
        pix, u, keep, near = _row_pixels(tiling, band, j, extraction)
        idx = np.mod(pix, nx) if tiling.periodic else pix
        if not tiling.periodic:
            inside = (idx >= 0) & (idx < nx)
            keep = inside if keep is None else keep & inside
        sel = np.ones(pix.shape, bool) if keep is None else keep
        idx = idx[sel]
        for mt in set(methods) - pieces:
            ref_nearest = mt == "nearest" and near is not None
            taps = [(near, np.ones(pix.shape))] if ref_nearest else row_taps(u, mt, t)
            spline = mt == "quintic"  # its taps act on spline coefficients of the tapered samples
            if spline:
                taps = [(k, w * taper[j]) for k, w in taps]
                wsum = np.broadcast_to(sum(coef_taper[k] * w for k, w in taps), pix.shape)
            else:
                taps = [(k, w * taper[k] * taper[j]) for k, w in taps]
                wsum = np.broadcast_to(sum(w for _, w in taps), pix.shape)
            wrow = np.bincount(idx, wsum[sel], minlength=nx)
            if active is None:
                ataps, asel, aidx, a = taps, sel, idx, slice(None)
            else:  # the other tiles are 0: their contributions (exact zeros) change no sum
                a = np.asarray(active)
                ataps = [(k if k.shape[0] == 1 else k[a], w if np.shape(w)[0] == 1 else w[a])
                         for k, w in taps]
                asel = sel[a]
                aidx = (np.mod(pix, nx) if tiling.periodic else pix)[a][asel]
            for c in (c for c in range(nch) if methods[c] == mt):
                v = tiles[a, c, j, :]
                if spline:
                    v = ndimage.spline_filter1d(v * taper[None, :], order=5, axis=-1, mode="mirror")
                contrib = sum(_gather(v, k) * w for k, w in ataps)
                contrib = np.broadcast_to(contrib, asel.shape)
                num[c, j] = np.bincount(aidx, contrib[asel], minlength=nx)
                den[c, j] = wrow
    return num, den


def _finish(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    out = np.zeros_like(num)
    np.divide(num, den, out=out, where=den > 0)
    return out


def stitch_bands(bands: Iterable, tiling: Tiling, methods, extraction: str = "exact"
                 ) -> Iterator[tuple[int, np.ndarray]]:
    """Stream-stitch consecutive bands: consume (band, tiles) pairs in order from 0, yield
    (first_row, rows (C, n, nx)) as soon as no later band can touch those rows. Memory: two bands."""
    t, stride, ny = tiling.tile, tiling.stride, tiling.shape[0]
    pending = None
    for expected, (band, tiles) in enumerate(bands):
        if band != expected:
            raise ValueError(f"bands must arrive in order; expected band {expected}, got {band}")
        num, den = stitch_band(tiles, tiling, band, methods, extraction)
        r0 = stride * band
        if pending is not None:
            p0, pnum, pden = pending
            ov = p0 + t - r0
            num[:, :ov] += pnum[:, t - ov:]
            den[:, :ov] += pden[:, t - ov:]
            yield p0, _finish(pnum[:, : t - ov], pden[:, : t - ov])
        pending = (r0, num, den)
    if pending is None:
        return
    p0, pnum, pden = pending
    n = min(t, ny - p0)
    yield p0, _finish(pnum[:, :n], pden[:, :n])


def stitch_map(bands: Iterable, tiling: Tiling, methods, extraction: str = "exact") -> np.ndarray:
    """Stitch all bands into a (C, ny, nx) float32 map (see :func:`stitch_bands`)."""
    out = None
    for r0, rows in stitch_bands(bands, tiling, methods, extraction):
        if out is None:
            out = np.zeros((rows.shape[0],) + tiling.shape, np.float32)
        n = min(rows.shape[1], tiling.shape[0] - r0)
        out[:, r0:r0 + n] = rows[:, :n]
    return out
