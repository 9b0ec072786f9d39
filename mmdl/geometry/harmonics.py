"""Spherical-harmonic transforms of CAR and HEALPix maps, band by band: one home for all of them.

CAR maps are full-sky Fejer1 grids (ny, nx) given by pixell's (shape, wcs); HEALPix maps are
RING-ordered. Analyses read the map through a row-reader, one band at a time; syntheses write
rows or pixel ranges. Transforms run on ducc0: whole-sky ones go through the Legendre coefficients
of every ring (``map2leg``/``leg2alm``, ``alm2leg``/``leg2map``, with ``theta_interpol``: the
Legendre sums on an equidistant grid of about lmax rings, not on every ring), a few rows by
pixell's CAR synthesis of row bands. alm are in healpy's triangular layout.
"""

from __future__ import annotations

import os

import ducc0
import healpy as hp
import numpy as np
from pixell import curvedsky, enmap

from mmdl.geometry.car import col_ra, is_fullsky, row_dec

BAND_ROWS = 540  # rows per analysis/synthesis band
LEGENDRE_ROWS_PER_L = 0.5  # syntheses of at least this many rows per multipole share one Legendre transform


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


def _phi_rings(rings: dict) -> dict:
    """The ring keywords of :func:`car_rings` but theta (``ducc0`` ``map2leg``/``leg2map``)."""
    return {k: v for k, v in rings.items() if k != "theta"}


def car_map2alm_bands(read_rows, shape, wcs, lmax: int, spin: int = 0, band: int = BAND_ROWS) -> np.ndarray:
    """alm (ncomp, nalm) complex64 of a full-sky Fejer1 CAR map read band by band (single precision,
    as the float32 products; like pixell's ``map2alm`` of a float32 map). Refuses a geometry whose
    rows do not span 360 deg.

    read_rows(y0, y1) -> (ncomp, y1 - y0, nx). The alm is the adjoint synthesis weighted by the
    Fejer1 quadrature weights (pixell's ``map2alm``). Each band's rows are Fourier transformed along
    RA (``ducc0`` ``map2leg``) into the Legendre coefficients of every row, (ncomp, ny, lmax + 1)
    complex64 (1.7 GB per component at 0.5', lmax 10000), which one ``leg2alm`` call sums over an
    equidistant intermediate grid of about lmax rings (``theta_interpol``), not over all ny rows:
    as fast as pixell's whole-map transform, holding one band of the map.
    """
    ny, nx = shape[-2:]
    if not is_fullsky(shape, wcs):
        raise ValueError(f"the banded analysis needs rows that span 360 deg; {nx} pixels of "
                         f"{abs(wcs.wcs.cdelt[0])} deg do not")
    weights = (ducc0.sht.experimental.get_gridweights("F1", ny) / nx).astype(np.float32)
    leg, empty = None, True
    for y0 in range(0, ny, band):
        y1 = min(y0 + band, ny)
        rings, step = car_rings(shape, wcs, np.arange(y0, y1))
        data = np.asarray(read_rows(y0, y1), dtype=np.float32)[..., ::step] * weights[y0:y1, None]
        if leg is None:
            leg = np.zeros((data.shape[0], ny, lmax + 1), np.complex64)
        if data.any():  # an empty band (a patch run's maps outside its rows) stays zero
            empty = False
            ducc0.sht.experimental.map2leg(map=data.reshape(data.shape[0], -1), mmax=lmax, leg=leg[:, y0:y1],
                                           nthreads=sht_threads(), **_phi_rings(rings))
    if empty:  # every band empty: the shape the transform would have given
        return np.zeros((leg.shape[0], (lmax + 1) * (lmax + 2) // 2), np.complex64)
    theta = np.pi / 2 - row_dec(shape, wcs)
    return ducc0.sht.experimental.leg2alm(leg=leg, lmax=lmax, theta=theta, spin=spin, nthreads=sht_threads(),
                                          theta_interpol=True)


def car_legendre(alm: np.ndarray, lmax: int, shape, wcs, spin: int = 0, rows=None,
                 mode: str = "STANDARD") -> np.ndarray:
    """Legendre coefficients (ncomp, y1 - y0, lmax + 1) complex64 of rows ``rows`` (y0, y1; default
    all) of the CAR map of ``alm`` (ncomp, nalm; single precision, as the float32 products) on
    rings that span 360 deg, through an equidistant intermediate grid of about lmax rings (``ducc0``
    ``alm2leg`` with ``theta_interpol``; 1.7 GB per component for a full 0.5' sky at lmax 10000):
    :func:`legendre_rows` makes any band of those rows from them. ``mode`` is ducc0's: "DERIV1"
    with spin 1 gives the gradient of the spin-0 ``alm`` (1, nalm), two components."""
    y0, y1 = rows if rows is not None else (0, shape[-2])
    theta = np.pi / 2 - row_dec(shape, wcs, np.arange(y0, y1))
    return ducc0.sht.experimental.alm2leg(alm=np.ascontiguousarray(alm, np.complex64), lmax=lmax, theta=theta,
                                          spin=spin, mode=mode, nthreads=sht_threads(), theta_interpol=True)


def legendre_rings(leg: np.ndarray, rings: dict) -> np.ndarray:
    """Values (ncomp, npix) float32 on the rings of :func:`car_rings` (in ducc0's pixel order) from
    their Legendre coefficients ``leg`` (ncomp, nrings, mmax + 1), ring by ring in the same order
    (``ducc0`` ``leg2map``: Fourier transforms along the rings)."""
    return ducc0.sht.experimental.leg2map(leg=np.ascontiguousarray(leg), nthreads=sht_threads(),
                                          **_phi_rings(rings))


def legendre_rows(leg: np.ndarray, shape, wcs, y0: int, y1: int, first: int = 0) -> np.ndarray:
    """Rows [y0, y1) (ncomp, y1 - y0, nx) float32 of the CAR map whose Legendre coefficients of the
    rows from ``first`` on are ``leg`` (:func:`car_legendre`), by Fourier transforms along RA
    (``ducc0`` ``leg2map``)."""
    rings, step = car_rings(shape, wcs, np.arange(y0, y1))
    out = legendre_rings(leg[:, y0 - first:y1 - first], rings)
    return out.reshape(leg.shape[0], y1 - y0, shape[-1])[..., ::step]


def car_row_synthesis(alm: np.ndarray, lmax: int, shape, wcs, spin: int = 0, rows=None):
    """A function (y0, y1) -> rows [y0, y1) (ncomp, y1 - y0, nx) float32 of the CAR map of ``alm``
    (ncomp, nalm), for a caller that asks for rows within ``rows`` (y0, y1; default all) band by
    band. On a geometry whose rows span 360 deg, many rows (at least ``LEGENDRE_ROWS_PER_L`` x lmax)
    share one transform of their Legendre coefficients (:func:`car_legendre`; a full 0.5' sky in
    about a quarter of the time of row bands); a few rows, or a map narrower than the sky, are
    synthesised band by band by pixell (:func:`synthesize_car_rows`). The two agree to float32
    rounding."""
    lo, hi = rows if rows is not None else (0, shape[-2])
    if hi - lo < LEGENDRE_ROWS_PER_L * lmax or not is_fullsky(shape, wcs):
        return lambda y0, y1: synthesize_car_rows(alm, lmax, shape, wcs, y0, y1, spin).astype(np.float32)
    leg = car_legendre(alm, lmax, shape, wcs, spin, rows=(lo, hi))
    return lambda y0, y1: legendre_rows(leg, shape, wcs, y0, y1, first=lo)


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


def row_bands(ny: int, rows=None, band: int = BAND_ROWS) -> list[tuple[int, int]]:
    """The (y0, y1) bands of ``band`` rows of a ``ny``-row map that meet rows ``rows`` (y0, y1;
    default all)."""
    lo, hi = rows if rows is not None else (0, ny)
    return [(y0, min(y0 + band, ny)) for y0 in range(0, ny, band) if min(y0 + band, ny) > lo and y0 < hi]


def synthesize_into(alm: np.ndarray, lmax: int, shape, wcs, out=None, base=None, rows=None) -> np.ndarray:
    """The CAR map (ny, nx) of ``alm`` (nalm,), plus ``base`` rows when given, written band by band
    into ``out`` (default: a new float32 array; may be ``base`` itself). ``rows`` (y0, y1): only
    the bands that meet those rows are synthesised (equal to the whole map's rows to float32
    rounding, :func:`car_row_synthesis`); the other rows of ``out`` are left as they are."""
    out = np.empty(shape, np.float32) if out is None else out
    bands = row_bands(shape[0], rows)
    if not bands:
        return out
    synthesize = car_row_synthesis(alm[None], lmax, shape, wcs, rows=(bands[0][0], bands[-1][1]))
    for y0, y1 in bands:
        values = synthesize(y0, y1)[0]
        out[y0:y1] = values if base is None else np.asarray(base[y0:y1]) + values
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


def synthesize_healpix_block(alm: np.ndarray, lmax: int, nside: int, p0: int, p1: int,
                             spin: int = 0) -> np.ndarray:
    """Pixels [p0, p1) of the RING-ordered HEALPix map of ``alm`` (ncomp, nalm) in one ducc0 call over
    their rings: (ncomp, p1 - p0)."""
    theta, nphi, phi0, start = healpix_rings(nside)
    r0, r1, rs, off = _ring_range(start, p0, p1)
    out = ducc0.sht.synthesis(alm=np.ascontiguousarray(alm), theta=theta[r0:r1], lmax=lmax, mmax=lmax,
                              nphi=nphi[r0:r1], phi0=phi0[r0:r1], ringstart=rs, spin=spin,
                              nthreads=sht_threads())
    return out[:, off:off + (p1 - p0)]


def _ring_range(start: np.ndarray, p0: int, p1: int) -> tuple[int, int, np.ndarray, int]:
    """The RING HEALPix rings [r0, r1) that pixels [p0, p1) lie on (``start``: each ring's first
    pixel), their ring starts counted from ring r0's first pixel, and p0's offset from it."""
    r0 = int(np.searchsorted(start, p0, side="right") - 1)
    r1 = int(np.searchsorted(start, p1 - 1, side="right"))
    return r0, r1, (start[r0:r1] - start[r0]).astype(np.uint64), p0 - int(start[r0])


def healpix_legendre(alm: np.ndarray, lmax: int, nside: int, spin: int = 0) -> np.ndarray:
    """Legendre coefficients (ncomp, 4 nside - 1, lmax + 1) complex64 of every ring of the RING HEALPix
    map of ``alm`` (ncomp, nalm; single precision), through an equidistant intermediate grid of about
    lmax rings (``ducc0`` ``alm2leg`` with ``theta_interpol``; 2.6 GB per component at nside 8192,
    lmax 10000)."""
    theta = healpix_rings(nside)[0]
    return ducc0.sht.experimental.alm2leg(alm=np.ascontiguousarray(alm, np.complex64), lmax=lmax, theta=theta,
                                          spin=spin, nthreads=sht_threads(), theta_interpol=True)


def legendre_pixels(leg: np.ndarray, nside: int, p0: int, p1: int) -> np.ndarray:
    """RING HEALPix pixels [p0, p1) (ncomp, p1 - p0) of the map whose ring Legendre coefficients are
    ``leg`` (:func:`healpix_legendre`), by Fourier transforms along the rings (``ducc0`` ``leg2map``)."""
    _, nphi, phi0, start = healpix_rings(nside)
    r0, r1, rs, off = _ring_range(start, p0, p1)
    out = ducc0.sht.experimental.leg2map(leg=np.ascontiguousarray(leg[:, r0:r1]), nphi=nphi[r0:r1],
                                         phi0=phi0[r0:r1], ringstart=rs, nthreads=sht_threads())
    return out[:, off:off + (p1 - p0)]

