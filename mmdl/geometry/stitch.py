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

from mmdl.geometry.tiles import Tiling, row_targets

STITCH_METHODS = ("linear", "nearest", "cubic")


def row_taps(u: np.ndarray, method: str, tile: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Interpolation taps [(k, w), ...] of tile samples for target positions u [tile pixels].

    'nearest': the nearest sample; 'linear': the two neighbours; 'cubic': Keys cubic convolution
    (a = -1/2) on four neighbours, clamped at the tile edge.
    """
    if method == "nearest":
        return [(np.clip(np.rint(u).astype(np.int64), 0, tile - 1), np.ones_like(u))]
    if method == "linear":
        k0 = np.clip(np.floor(u).astype(np.int64), 0, tile - 2)
        f = u - k0
        return [(k0, 1 - f), (k0 + 1, f)]
    k0 = np.floor(u).astype(np.int64)
    f = u - k0
    w = (((-0.5 * f + 1.0) * f - 0.5) * f, (1.5 * f - 2.5) * f * f + 1.0,
         ((-1.5 * f + 2.0) * f + 0.5) * f, (0.5 * f - 0.5) * f * f)
    return [(np.clip(k0 + d, 0, tile - 1), wd) for d, wd in zip((-1, 0, 1, 2), w)]


def stitch_band(tiles, tiling: Tiling, band: int, methods) -> tuple[np.ndarray, np.ndarray]:
    """Weighted contributions of one band's tiles to its CAR rows.

    tiles: (cols, C, tile, tile); methods: one of ``STITCH_METHODS`` per channel (or one for all).
    Returns (numerator, weight), each (C, tile, nx) float32, for CAR rows ``tiling.band_rows(band)``;
    the stitched map is numerator / weight once every band touching a row has been added.
    """
    tiles = np.asarray(tiles)
    cols, t = tiling.cols, tiling.tile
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
    s_rows = tiling.band_stretch(band)
    num = np.zeros((nch, t, nx), np.float32)
    den = np.zeros((nch, t, nx), np.float32)
    offsets = tiling.stride * np.arange(cols)
    for j in range(t):
        targets, u = row_targets(s_rows[j], t)
        idx = (targets[None, :] + offsets[:, None]).ravel()
        idx = np.mod(idx, nx) if tiling.periodic else idx
        keep = slice(None) if tiling.periodic else (idx >= 0) & (idx < nx)
        idx = idx[keep]
        for mt in set(methods):
            taps = [(k, w * taper[k] * taper[j]) for k, w in row_taps(u, mt, t)]
            wsum = sum(w for _, w in taps)
            wrow = np.bincount(idx, np.broadcast_to(wsum, (cols, len(u))).ravel()[keep], minlength=nx)
            for c in (c for c in range(nch) if methods[c] == mt):
                v = tiles[:, c, j, :]
                contrib = sum(v[:, k] * w for k, w in taps).ravel()[keep]
                num[c, j] = np.bincount(idx, contrib, minlength=nx)
                den[c, j] = wrow
    return num, den


def _finish(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    out = np.zeros_like(num)
    np.divide(num, den, out=out, where=den > 0)
    return out


def stitch_bands(bands: Iterable, tiling: Tiling, methods) -> Iterator[tuple[int, np.ndarray]]:
    """Stream-stitch consecutive bands: consume (band, tiles) pairs in order from 0, yield
    (first_row, rows (C, n, nx)) as soon as no later band can touch those rows. Memory: two bands."""
    t, stride, ny = tiling.tile, tiling.stride, tiling.shape[0]
    pending = None
    for expected, (band, tiles) in enumerate(bands):
        if band != expected:
            raise ValueError(f"bands must arrive in order; expected band {expected}, got {band}")
        num, den = stitch_band(tiles, tiling, band, methods)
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


def stitch_map(bands: Iterable, tiling: Tiling, methods) -> np.ndarray:
    """Stitch all bands into a (C, ny, nx) float32 map (see :func:`stitch_bands`)."""
    out = None
    for r0, rows in stitch_bands(bands, tiling, methods):
        if out is None:
            out = np.zeros((rows.shape[0],) + tiling.shape, np.float32)
        n = min(rows.shape[1], tiling.shape[0] - r0)
        out[:, r0:r0 + n] = rows[:, :n]
    return out
