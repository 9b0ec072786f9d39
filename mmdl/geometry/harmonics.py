"""Spherical-harmonic transforms of CAR and HEALPix maps, band by band: one home for all of them.

CAR maps are full-sky Fejer1 grids (ny, nx) given by pixell's (shape, wcs); HEALPix maps are
RING-ordered. Analyses read the map through a row-reader so that only two bands are held at once;
syntheses write rows or pixel ranges. Transforms run on ducc0 (analysis: adjoint synthesis with
the Fejer1 weights; HEALPix synthesis) and pixell (CAR synthesis of row bands); alm are in
healpy's triangular layout.
"""

from __future__ import annotations

import os

import ducc0
import healpy as hp
import numpy as np
from pixell import curvedsky, enmap

from mmdl.geometry.car import col_ra, row_dec

BAND_ROWS = 540  # rows per analysis/synthesis band


def sht_threads() -> int:
    """Threads for ducc0 inside one task (``DUCC0_NUM_THREADS``, else all cores)."""
    return int(os.environ.get("DUCC0_NUM_THREADS", "0")) or (os.cpu_count() or 1)


def car_rings(shape, wcs, rows) -> tuple[dict, int]:
    """CAR rows ``rows`` (indices) of a full-sky map as ducc0 rings (theta, nphi, phi0, ringstart:
    the keyword arguments of ``ducc0.sht.synthesis``; ring i holds pixels i*nx...), and the column
    step (-1 where RA decreases with column, as in pixell's full sky) that turns ducc0's pixel order
    (increasing longitude) into the map's: ``ducc_rows[..., ::step]``. ducc0 transforms a ring and
    its mirror (theta, pi - theta) together at half the cost, so ``rows`` may pair them."""
    rows = np.asarray(rows)
    nx, n = shape[-1], len(rows)
    ra = col_ra(shape, wcs)
    step = -1 if ra[-1] < ra[0] else 1
    phi0 = np.mod(ra[-1] if step < 0 else ra[0], 2 * np.pi)
    return {"theta": np.pi / 2 - row_dec(shape, wcs, rows), "nphi": np.full(n, nx, np.uint64),
            "phi0": np.full(n, phi0), "ringstart": (np.arange(n) * nx).astype(np.uint64)}, step


def mirror_order(rows, ny: int) -> np.ndarray:
    """``rows`` (indices of a ``ny``-row map) ordered by their distance from the nearer pole, so
    that consecutive chunks hold a row and its mirror ``ny - 1 - row`` together where both are in."""
    rows = np.asarray(rows)
    return rows[np.argsort(np.minimum(rows, ny - 1 - rows), kind="stable")]


def symmetric_row_bands(ny: int, band: int) -> list[np.ndarray]:
    """Row sets that pair each band of the southern half with its mirror in the northern half, so
    ducc0 transforms every ring pair (theta, pi - theta) together (half the Legendre work)."""
    half = ny // 2
    out = []
    for a in range(0, half, band):
        b = min(a + band, half)
        rows = [np.arange(a, b), np.arange(ny - b, ny - a)]
        if ny % 2 and b == half:
            rows.append(np.array([half]))
        out.append(np.concatenate(rows))
    if not out:
        out.append(np.arange(ny))
    return out


def car_map2alm_bands(read_rows, shape, wcs, lmax: int, spin: int = 0, band: int = BAND_ROWS) -> np.ndarray:
    """alm (ncomp, nalm) complex64 of a full-sky Fejer1 CAR map read band by band (single precision,
    as the float32 products; like pixell's ``map2alm`` of a float32 map).

    read_rows(y0, y1) -> (ncomp, y1 - y0, nx). The alm is the sum over row bands of the adjoint
    synthesis weighted by the Fejer1 quadrature weights (equal to pixell's ``map2alm`` to 1e-14);
    mirrored bands are transformed together. Memory holds two bands and the alm, never the map.
    """
    ny, nx = shape[-2:]
    weights = ducc0.sht.experimental.get_gridweights("F1", ny) / nx
    dec, ra = row_dec(shape, wcs), col_ra(shape, wcs)
    step = -1 if ra[-1] < ra[0] else 1  # pixell's full-sky RA decreases with column
    phi0 = np.mod(ra[-1] if step < 0 else ra[0], 2 * np.pi)
    alm, ncomp = None, 2 if spin else 1
    for rows in symmetric_row_bands(ny, band):
        parts = []
        for run in np.split(rows, np.flatnonzero(np.diff(rows) != 1) + 1):
            parts.append(np.asarray(read_rows(int(run[0]), int(run[-1]) + 1), dtype=np.float32))
        data = np.concatenate(parts, axis=1)[..., ::step] * weights[rows][:, None].astype(np.float32)
        ncomp = data.shape[0]
        if not data.any():  # an empty band (a patch run's maps outside its rows) adds nothing
            continue
        n = len(rows)
        part = ducc0.sht.adjoint_synthesis(
            map=data.reshape(data.shape[0], -1), theta=np.pi / 2 - dec[rows], lmax=lmax, mmax=lmax,
            nphi=np.full(n, nx, dtype=np.uint64), phi0=np.full(n, phi0),
            ringstart=(np.arange(n) * nx).astype(np.uint64), spin=spin, nthreads=sht_threads())
        if alm is None:
            alm = part
        else:
            alm += part
    if alm is None:  # every band empty: the shape the transforms would have given
        alm = np.zeros((ncomp, (lmax + 1) * (lmax + 2) // 2), np.complex64)
    return alm


def car_alm(m, shape, wcs, lmax: int) -> np.ndarray:
    """alm (nalm,) complex64 of a full-sky CAR map (array, memmap or zarr array), read in row bands."""
    return car_map2alm_bands(lambda a, b: np.asarray(m[a:b])[None], shape, wcs, lmax)[0]


def synthesize_car_rows(alm: np.ndarray, lmax: int, shape, wcs, y0: int, y1: int,
                        spin: int = 0) -> np.ndarray:
    """Rows [y0, y1) of the CAR map of ``alm`` (ncomp, nalm): (ncomp, y1 - y0, nx) float64."""
    bshape, bwcs = enmap.slice_geometry(shape, wcs, (slice(y0, y1), slice(None)))
    band = enmap.zeros((alm.shape[0],) + tuple(bshape[-2:]), bwcs, dtype=np.float64)
    curvedsky.alm2map(alm if spin else alm[0], band if spin else band[0], spin=spin, method="cyl")
    return np.asarray(band)


def synthesize_into(alm: np.ndarray, lmax: int, shape, wcs, out=None, base=None, rows=None) -> np.ndarray:
    """The CAR map (ny, nx) of ``alm`` (nalm,), plus ``base`` rows when given, written band by band
    into ``out`` (default: a new float32 array; may be ``base`` itself). ``rows`` (y0, y1): only
    the bands that meet those rows are synthesised (the same bands, so the same values, as for
    the whole map); the other rows of ``out`` are left as they are."""
    out = np.empty(shape, np.float32) if out is None else out
    lo, hi = rows if rows is not None else (0, shape[0])
    for y0 in range(0, shape[0], BAND_ROWS):
        y1 = min(y0 + BAND_ROWS, shape[0])
        if y1 <= lo or y0 >= hi:
            continue
        rows = synthesize_car_rows(alm[None], lmax, shape, wcs, y0, y1)[0]
        out[y0:y1] = rows if base is None else np.asarray(base[y0:y1]) + rows
    return out


def healpix_map2alm(m: np.ndarray, lmax: int, spin: int = 0) -> np.ndarray:
    """alm (ncomp, nalm) of a RING HEALPix map (spin 0: (npix,); spin 2: (2, npix) Q, U),
    by healpy with 3 Jacobi iterations."""
    if spin == 0:
        alm = hp.map2alm(np.asarray(m, np.float64), lmax=lmax, iter=3, use_pixel_weights=False)
        return np.atleast_2d(alm)
    qu = np.asarray(m, np.float64)
    teb = hp.map2alm([np.zeros_like(qu[0]), qu[0], qu[1]], lmax=lmax, iter=3, pol=True)
    return np.asarray(teb[1:])


def healpix_rings(nside: int):
    """(theta, nphi, phi0, ringstart) of the RING HEALPix grid (ducc0's ``sht_info``)."""
    info = ducc0.healpix.Healpix_Base(nside, "RING").sht_info()
    return info["theta"], info["nphi"], info["phi0"], info["ringstart"]


def synthesize_healpix_ranges(alm: np.ndarray, lmax: int, nside: int, ranges,
                              spin: int = 0) -> list[np.ndarray]:
    """RING HEALPix pixels of several ranges [(p0, p1), ...] of the map of ``alm`` in one ducc0
    call over the union of their rings: [(ncomp, p1 - p0) float64, ...]. Passing a range with its
    mirror (npix - p1, npix - p0) lets ducc0 pair the rings."""
    theta, nphi, phi0, start = healpix_rings(nside)
    rings = set()
    for p0, p1 in ranges:
        r0 = int(np.searchsorted(start, p0, side="right") - 1)
        r1 = int(np.searchsorted(start, p1 - 1, side="right"))
        rings.update(range(r0, r1))
    rings = np.array(sorted(rings))
    rs = np.concatenate([[0], np.cumsum(nphi[rings])[:-1]]).astype(np.uint64)
    out = ducc0.sht.synthesis(alm=np.ascontiguousarray(alm), theta=theta[rings], lmax=lmax, mmax=lmax,
                              nphi=nphi[rings], phi0=phi0[rings], ringstart=rs, spin=spin,
                              nthreads=sht_threads())
    pos = {int(r): int(o) for r, o in zip(rings, rs)}
    result = []
    for p0, p1 in ranges:
        r0 = int(np.searchsorted(start, p0, side="right") - 1)
        off = pos[r0] + (p0 - int(start[r0]))
        result.append(out[:, off:off + (p1 - p0)])
    return result


def synthesize_healpix_block(alm: np.ndarray, lmax: int, nside: int, p0: int, p1: int,
                             spin: int = 0) -> np.ndarray:
    """Pixels [p0, p1) of the RING-ordered HEALPix map of ``alm``: (ncomp, p1 - p0) float64."""
    return synthesize_healpix_ranges(alm, lmax, nside, [(p0, p1)], spin)[0]
