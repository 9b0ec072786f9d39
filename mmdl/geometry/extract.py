"""Tile extraction: sample each CAR row of a band at the stretched tile positions."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from mmdl.geometry.car import check_map
from mmdl.geometry.tiles import Tiling, row_targets

EXTRACT_METHODS = ("cubic", "nearest", "area")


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


def sample_positions(tiling: Tiling, band: int) -> np.ndarray:
    """(tile, cols, tile) fractional x [pixels] sampled by row j, tile column c, tile pixel k of ``band``."""
    k = np.arange(tiling.tile) - (tiling.tile - 1) / 2
    s = tiling.band_stretch(band)
    return tiling.centres()[None, :, None] + k[None, None, :] * s[:, None, None]


def _sample_rows(rows: np.ndarray, x: np.ndarray, tiling: Tiling, method: str) -> np.ndarray:
    """Sample rows (C, T, nx) at x (T, M) -> (C, T, M)."""
    nx = tiling.shape[1]
    if method == "nearest":
        idx = _wrap(np.rint(x).astype(np.int64), nx, tiling.periodic)
        return np.take_along_axis(rows, idx[None], axis=-1)
    mode = "grid-wrap" if tiling.periodic else "mirror"
    coef = ndimage.spline_filter1d(rows.astype(np.float64), order=3, axis=-1, mode=mode)
    i0 = np.floor(x).astype(np.int64)
    t = x - i0
    weights = ((1 - t) ** 3 / 6, (3 * t**3 - 6 * t**2 + 4) / 6, (-3 * t**3 + 3 * t**2 + 3 * t + 1) / 6, t**3 / 6)
    out = np.zeros(rows.shape[:-1] + x.shape[-1:], dtype=np.float64)
    for offset, w in zip((-1, 0, 1, 2), weights):
        idx = _wrap(i0 + offset, nx, tiling.periodic)
        out += w[None] * np.take_along_axis(coef, idx[None], axis=-1)
    return out


def _area_rows(rows: np.ndarray, tiling: Tiling, band: int) -> np.ndarray:
    """Mean of the pixels each tile sample stands for (those whose nearest sample it is, the same
    cells 'nearest' stitching fills): rows (C, T, nx) -> (C, T, cols * T). Empty cells take the nearest pixel."""
    t, cols, nx = tiling.tile, tiling.cols, tiling.shape[1]
    offsets = tiling.stride * np.arange(cols)
    out = np.empty(rows.shape[:2] + (cols * t,))
    nearest = _sample_rows(rows, sample_positions(tiling, band).reshape(t, cols * t), tiling, "nearest")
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
                 dtype=np.float32) -> np.ndarray:
    """Cut the tiles of one band out of a CAR map.

    m: (ny, nx) or (C, ny, nx) map on ``tiling``'s geometry. Returns (cols, tile, tile) or
    (cols, C, tile, tile). ``method``: 'cubic' (periodic cubic spline along each row, for smooth
    fields) 'nearest' (value of the nearest pixel) or 'area' (mean of the pixels each tile pixel stands
    for: with 'nearest' stitching it conserves flux, for point sources). ``polefix`` (default: on
    for full-sky tilings) replaces the first and last bands by mirrored copies of their neighbours.
    """
    if method not in EXTRACT_METHODS:
        raise ValueError(f"unknown extraction method {method!r}; valid: {', '.join(EXTRACT_METHODS)}")
    m = check_map(m, tiling.shape)
    tiling.check_band(band)
    polefix = tiling.periodic if polefix is None else polefix
    if polefix and tiling.rows >= 3 and band in (0, tiling.rows - 1):
        neighbour = 1 if band == 0 else tiling.rows - 2
        return extract_band(m, tiling, neighbour, method, polefix=False, dtype=dtype)[..., ::-1, :].copy()
    squeeze = m.ndim == 2
    rows = band_map_rows(m.reshape((-1,) + tiling.shape), tiling, band)
    x = sample_positions(tiling, band)
    t, cols = tiling.tile, tiling.cols
    if method == "area":
        vals = _area_rows(rows, tiling, band)
    else:
        vals = _sample_rows(rows, x.reshape(t, cols * t), tiling, method)
    tiles = vals.reshape(-1, t, cols, t).transpose(2, 0, 1, 3).astype(dtype)
    return tiles[:, 0] if squeeze else tiles
