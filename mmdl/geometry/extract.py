"""Tile extraction: sample each CAR row of a band at the stretched tile positions ('exact' and
'sky', or the reference code's: :data:`mmdl.geometry.tiles.TILE_EXTRACTIONS`)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from mmdl.geometry.car import check_map
from mmdl.geometry.kernels import SPLINE_ORDERS, bspline_weights
from mmdl.geometry.tiles import Tiling, band_positions, check_extraction, row_targets

EXTRACT_METHODS = ("cubic", "quintic", "nearest", "area")


def _wrap(idx: np.ndarray, n: int, periodic: bool) -> np.ndarray:
    if periodic:
        return np.mod(idx, n)
    period = 2 * (n - 1)
    idx = np.mod(idx, period)
    return np.where(idx > n - 1, period - idx, idx)


def band_map_rows(m: np.ndarray, tiling: Tiling, band: int) -> np.ndarray:
    """(..., tile, nx) CAR rows of ``band``; rows past the last map row are mirrored back
    (on the full sky across the pole, i.e. mirrored and rotated by half a ring)."""
    ny, nx = tiling.shape
    rows = tiling.band_rows(band)
    beyond = rows >= ny
    out = m[..., np.where(beyond, 2 * ny - 1 - rows, rows), :]
    if beyond.any() and tiling.periodic:
        out[..., beyond, :] = np.roll(out[..., beyond, :], nx // 2, axis=-1)
    return out


def sample_positions(tiling: Tiling, band: int, extraction: str = "exact") -> np.ndarray:
    """(tile, cols, tile) fractional x [pixels] sampled by row j, tile column c, tile pixel k of ``band``
    (``extraction``: 'exact', 'sky' or 'reference', see :func:`mmdl.geometry.tiles.band_positions`)."""
    base, shift = band_positions(tiling, band, extraction)
    return base + shift


def _sample_band(rows: np.ndarray, tiling: Tiling, band: int, method: str, extraction: str = "exact"
                 ) -> np.ndarray:
    """Sample band rows (C, T, nx) at the tile positions -> (C, T, cols * T).

    With 'exact' or 'sky' positions tile columns are shifted by whole pixels, so the sub-pixel phase (and
    the spline weights) depend only on (row, tile pixel) and are computed once per band. On a
    periodic map the 'reference' positions are wrapped mod nx in float32, as the reference does.
    """
    t, cols, nx = tiling.tile, tiling.columns(band), tiling.shape[1]
    base, shift = band_positions(tiling, band, extraction)
    if extraction == "reference" and tiling.periodic:
        base = np.mod(base.astype(np.float32), np.float32(nx)).astype(np.float64)
    flat = np.arange(t)[:, None, None] * nx
    if method == "nearest":
        idx = flat + _wrap(np.rint(base).astype(np.int64) + shift, nx, tiling.periodic)
        return rows.reshape(rows.shape[0], -1)[:, idx.reshape(t, cols * t)]
    mode = "grid-wrap" if tiling.periodic else "mirror"
    order = SPLINE_ORDERS[method]
    coef = ndimage.spline_filter1d(rows.astype(np.float64), order=order, axis=-1, mode=mode)
    i0 = np.floor(base).astype(np.int64)
    taps = bspline_weights(base - i0, order)
    # the taps of a sample are order + 1 consecutive coefficients from its first one: pad the rows
    # with `pad` wrapped (or mirrored) columns on each side, then take tap k of every sample from the
    # flat padded rows shifted by k (a 1-D take: ~10x faster than a 2-D fancy index here)
    pad = order + 1
    first = i0 + shift + taps[0][0]
    if tiling.periodic:
        first = np.mod(first, nx)
    elif first.min() < -pad or first.max() > nx + pad - len(taps):
        return _sample_band_by_tap(coef, flat, i0 + shift, taps, nx, tiling.periodic)
    padded = coef[..., _wrap(np.arange(-pad, nx + pad), nx, tiling.periodic)].reshape(coef.shape[0], -1)
    idx = np.arange(t)[:, None, None] * (nx + 2 * pad) + (first + pad)
    out = np.empty((coef.shape[0],) + idx.shape, np.float64)
    for c, src in enumerate(padded):
        acc = taps[0][1] * np.take(src, idx)
        for k, (_, w) in enumerate(taps[1:], start=1):  # summed in tap order, as before
            acc += w * np.take(src[k:], idx)
        out[c] = acc
    return out.reshape(coef.shape[0], t, cols * t)


def _sample_band_by_tap(coef, flat, start, taps, nx: int, periodic: bool) -> np.ndarray:
    """The spline sum one gather per tap (positions beyond the padded rows of a non-periodic map)."""
    c, t = coef.shape[0], coef.shape[1]
    coef = coef.reshape(c, -1)
    out = np.zeros((c,) + np.broadcast_shapes(flat.shape, start.shape), np.float64)
    for offset, w in taps:
        out += w[None] * coef[:, flat + _wrap(start + offset, nx, periodic)]
    return out.reshape(c, t, -1)


def _area_rows(rows: np.ndarray, tiling: Tiling, band: int) -> np.ndarray:
    """Mean of the pixels each tile sample stands for (those whose nearest sample it is, the same
    cells 'nearest' stitching fills): rows (C, T, nx) -> (C, T, cols * T). Empty cells take the
    nearest pixel."""
    t, cols, nx = tiling.tile, tiling.columns(band), tiling.shape[1]
    offsets = tiling.col_offsets(band)
    out = np.empty(rows.shape[:2] + (cols * t,))
    positions = "sky" if tiling.columns_layout == "sky" else "exact"
    nearest = _sample_band(rows, tiling, band, "nearest", positions)
    for j, s in enumerate(tiling.band_stretch(band)):
        targets, u = row_targets(s, t)
        cell = np.clip(np.rint(u).astype(np.int64), 0, t - 1)
        pix = _wrap(targets[None, :] + offsets[:, None], nx, tiling.periodic)
        bins = (np.arange(cols)[:, None] * t + cell[None, :]).ravel()
        count = np.bincount(bins, minlength=cols * t)
        for c in range(rows.shape[0]):
            sums = np.bincount(bins, rows[c, j, pix].ravel(), minlength=cols * t)
            out[c, j] = np.where(count > 0, sums / np.maximum(count, 1), nearest[c, j])
    return out


def extract_band(m, tiling: Tiling, band: int, method: str = "cubic", polefix: bool | None = None,
                 dtype=np.float32, extraction: str = "exact") -> np.ndarray:
    """Cut the tiles of one band out of a CAR map.

    m: (ny, nx) or (C, ny, nx) map on ``tiling``'s geometry; only this band's rows are read (and
    checked for NaN/inf). Returns (columns, tile, tile) or (columns, C, tile, tile), ``columns`` =
    ``tiling.columns(band)``.
    ``method``: 'cubic' or 'quintic' (interpolating cubic or quintic spline along each row, periodic
    on the full sky, for smooth fields), 'nearest' (value of the nearest pixel) or 'area' (mean of
    the pixels each tile pixel stands for; with 'nearest' stitching it conserves flux: for point
    sources; not on 'reference' positions). ``extraction``: the sample positions, 'exact', 'sky' (on
    a ``columns='sky'`` tiling) or 'reference' (:func:`mmdl.geometry.tiles.band_positions`).
    ``polefix`` (default: on for full-sky tilings) replaces the first and last bands by mirrored
    copies of their neighbours.
    """
    if method not in EXTRACT_METHODS:
        raise ValueError(f"unknown extraction method {method!r}; valid: {', '.join(EXTRACT_METHODS)}")
    if check_extraction(extraction, tiling) == "reference" and method == "area":
        raise ValueError("'area' extraction is defined on the 'exact' and 'sky' positions only")
    m = np.asarray(m)
    if m.ndim not in (2, 3) or tuple(m.shape[-2:]) != tiling.shape:
        raise ValueError(f"map has shape {m.shape}, "
                         f"but its geometry needs (..., {tiling.shape[0]}, {tiling.shape[1]})")
    tiling.check_band(band)
    polefix = tiling.periodic if polefix is None else polefix
    if polefix and tiling.rows >= 3 and band in (0, tiling.rows - 1):
        neighbour = 1 if band == 0 else tiling.rows - 2
        tiles = extract_band(m, tiling, neighbour, method, polefix=False, dtype=dtype, extraction=extraction)
        return tiles[..., ::-1, :].copy()
    squeeze = m.ndim == 2
    t, cols = tiling.tile, tiling.columns(band)
    rows = check_map(band_map_rows(m.reshape((-1,) + tiling.shape), tiling, band), (t, tiling.shape[1]),
                     name=f"map rows of band {band}")
    if method == "area":
        vals = _area_rows(rows, tiling, band)
    else:
        vals = _sample_band(rows, tiling, band, method, extraction)
    tiles = vals.reshape(-1, t, cols, t).transpose(2, 0, 1, 3).astype(dtype)
    return tiles[:, 0] if squeeze else tiles
