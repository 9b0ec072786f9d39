"""A product as an instrument sees it: a Gaussian beam and the pixel window, lazily for full skies.

``observe(da, fwhm_arcmin, pixwin=True)`` takes a full-sky product (``mmdl.open_product``, CAR or
HEALPix RING) and returns a lazy (dask) ``xarray.DataArray`` of the same geometry:

- the beam is harmonic: alm of the map (computed once per graph, in one task) times healpy's
  ``gauss_beam`` b_l, synthesised block by block (CAR row bands, HEALPix pixel ranges) with the
  transforms of :mod:`mmdl.geometry.harmonics`; band limit ``lmax`` (default: the map's own, CAR
  180 deg / res, HEALPix 3 nside - 1);
- the pixel window: HEALPix ``healpy.pixwin(nside)`` w_l, multiplied into the alm (healpy reads
  it from ``pixel_window_functions/pixel_window_n<nside>.fits``, downloaded once into astropy's
  cache, or under ``pixwin_datapath``); offline, without the file, the temperature window is
  computed (:func:`healpix_pixel_window`, to ~1e-4 of the table), and Q/U with ``pixwin=True``
  are refused (the polarized window needs the file);
  CAR pixell's separable Fourier window (``enmap.calc_window``, as ``enmap.apply_window``): the RA
  factor row band by row band, the Dec factor on whole columns.

The CMB's Q and U are observed together with spin-2 transforms and the polarized beam and window:
pass a DataArray with a ``stokes`` dimension (e.g. ``xr.concat([q, u], "stokes")``). Other leading
dimensions (a ``seed`` stack) are observed one by one. ``box`` or ``disc`` cut the observed map
(:func:`mmdl.cutouts.cutout`; a patch alone cannot be observed: its beam reaches beyond it).
"""

from __future__ import annotations

import functools
import itertools
import math

import dask
import dask.array as dsa
import healpy as hp
import numpy as np
import xarray as xr
from pixell import curvedsky, enmap

from mmdl.convert import EXACT_ANALYSIS_PIXELS, band_limit
from mmdl.cutouts import cutout, geometry_attrs, parse_box, parse_disc
from mmdl.geometry import fullsky_geometry
from mmdl.geometry.harmonics import (
    car_map2alm_bands,
    healpix_map2alm,
    synthesize_car_rows,
    synthesize_healpix_block,
)
from mmdl.store import MapGeometry

ARCMIN = math.pi / (180 * 60)


def observe(da: xr.DataArray, fwhm_arcmin: float, pixwin: bool = True, lmax: int | None = None,
            box=None, disc=None, pixwin_datapath=None) -> xr.DataArray:
    """``da`` smoothed by a Gaussian beam of ``fwhm_arcmin`` [arcmin] (0: none) and, with ``pixwin``,
    the window of its own pixels; same units, dims and attributes, plus ``beam_fwhm_arcmin``,
    ``pixel_window`` and ``observe_lmax``. Lazy: nothing is computed until the values are asked
    for. ``ValueError`` (before any work) for a bad beam, band limit, patch or map."""
    if not (isinstance(fwhm_arcmin, int | float | np.number) and math.isfinite(fwhm_arcmin)
            and fwhm_arcmin >= 0):
        raise ValueError(f"fwhm_arcmin must be a finite number >= 0 [arcmin]; got {fwhm_arcmin!r}")
    if lmax is not None and not (isinstance(lmax, int | np.integer) and lmax > 0):
        raise ValueError(f"lmax must be a positive integer; got {lmax!r}")
    if box is not None and disc is not None:
        raise ValueError("give box or disc, not both")
    if box is not None:
        parse_box(box)
    if disc is not None:
        parse_disc(disc)
    geom = _fullsky_geometry(da)
    out = _observe(da, geom, float(fwhm_arcmin), bool(pixwin), int(lmax or band_limit(geom)), pixwin_datapath)
    return out if box is None and disc is None else cutout(out, box=box, disc=disc)


def beam_window(fwhm_arcmin: float, lmax: int, nside: int | None = None, spin: int = 0,
                datapath=None) -> np.ndarray:
    """The harmonic factor b_l (times the HEALPix pixel window w_l of ``nside`` when given), l = 0..lmax:
    healpy's ``gauss_beam`` and ``pixwin`` (their polarized columns for ``spin`` 2; ``datapath``:
    where healpy finds its pixel-window files). ``ValueError`` if the window cannot be had."""
    beam = hp.gauss_beam(fwhm_arcmin * ARCMIN, lmax=lmax, pol=bool(spin))
    beam = beam[:, 1] if spin else beam
    if nside is None:
        return beam
    try:
        window = hp.pixwin(nside, pol=True, lmax=lmax, datapath=None if datapath is None else str(datapath))
    except (OSError, ValueError) as err:  # no file and no network (urllib's URLError is an OSError)
        if not spin:
            return beam * healpix_pixel_window(nside, lmax)
        raise ValueError(f"no polarized HEALPix pixel window for nside {nside}: healpy reads it from "
                         f"pixel_window_functions/pixel_window_n{nside:04d}.fits (downloaded once into "
                         f"astropy's cache, or under pixwin_datapath): {err}; only the temperature "
                         "window is computed without it: observe Q/U with pixwin=False or provide the "
                         "file") from None
    return beam * window[1 if spin else 0][: lmax + 1]


def healpix_pixel_window(nside: int, lmax: int) -> np.ndarray:
    """The temperature pixel window w_l of HEALPix ``nside``, l = 0..lmax, computed (no file): the
    pixel average of w_l(p)^2 = <P_l(x_i . x_j)> over pairs of points of pixel p (HEALPix's own
    definition, Gorski et al. 2005), the points the centres of its 4^k sub-pixels (k = 1, 2, 3)
    and the result extrapolated to k -> infinity (Richardson, errors ~ 4^-k and 16^-k); pixels of
    the two kinds of base pixel (polar, equatorial; the twelve are their rotations and mirrors),
    up to ``WINDOW_PIXELS`` of each drawn with a fixed seed. Matches HEALPix's tabulated window to
    1e-7 at l = 1 and 1.3e-4 at l = 4 nside (nside 4); read-only, cached."""
    w2 = [_sampled_window_sq(int(nside), int(lmax), sub) for sub in (2, 4, 8)]
    once = [b + (b - a) / 3 for a, b in itertools.pairwise(w2)]  # the 1/n term (n = 4^k points)
    window = np.sqrt(np.maximum(once[1] + (once[1] - once[0]) / 15, 0.0))  # then the 1/n^2 term
    window.flags.writeable = False
    return window


WINDOW_PIXELS = 4096  # pixels of each base-pixel kind in the computed pixel window
WINDOW_BINS = 4096  # separation bins of the point pairs (cloud-in-cell)


@functools.lru_cache(maxsize=16)
def _sampled_window_sq(nside: int, lmax: int, sub: int) -> np.ndarray:
    """Pixel-averaged mean of P_l(cos gamma) over the pairs of ``sub`` x ``sub`` sub-pixel centres."""
    n, per_face = sub * sub, nside * nside
    iu, ju = np.triu_indices(n, 1)
    total = np.zeros(lmax + 1)
    for face, copies in ((0, 8), (4, 4)):  # north polar (8 with the south's mirrors), equatorial
        pix = np.arange(per_face)
        if per_face > WINDOW_PIXELS:
            pix = np.sort(np.random.default_rng(face).choice(per_face, WINDOW_PIXELS, replace=False))
        gamma = []
        for c in range(0, len(pix), 256):
            nest = (face * per_face + pix[c:c + 256, None]) * n + np.arange(n)
            v = np.stack(hp.pix2vec(nside * sub, nest.ravel(), nest=True), -1).reshape(-1, n, 3)
            cos = np.einsum("pik,pjk->pij", v, v)[:, iu, ju].ravel()
            gamma.append(np.arccos(np.clip(cos, -1.0, 1.0)))
        gamma = np.concatenate(gamma)
        top = gamma.max() * (1 + 1e-9)
        h = (WINDOW_BINS - 1) * gamma / top
        k = np.minimum(h.astype(np.int64), WINDOW_BINS - 2)
        f = h - k
        counts = np.bincount(k, 1 - f, WINDOW_BINS) + np.bincount(k + 1, f, WINDOW_BINS)
        x = np.cos(np.linspace(0.0, top, WINDOW_BINS))
        pair_sum = np.empty(lmax + 1)  # sum over pairs of P_l (Bonnet's recursion)
        p_prev, p = np.ones_like(x), x
        pair_sum[0] = counts.sum()
        for ell in range(1, lmax + 1):
            if ell > 1:
                p_prev, p = p, ((2 * ell - 1) * x * p - (ell - 1) * p_prev) / ell
            pair_sum[ell] = counts @ p
        total += copies * (2 * pair_sum + n * len(pix)) / (n * n * len(pix))  # i != j twice, i = j once
    return total / 12



def _fullsky_geometry(da: xr.DataArray) -> MapGeometry:
    geom = MapGeometry.from_attrs(geometry_attrs(da))
    if "cutout" in da.attrs:
        raise ValueError("observe needs the full sky (the beam reaches beyond a patch): observe the "
                         "product, then cut it out (box= or disc=)")
    if geom.pixelization == "healpix":
        if geom.ordering != "RING":
            raise ValueError("observe needs a RING-ordered HEALPix map: open it with ordering='RING'")
        return geom
    shape, wcs = fullsky_geometry(geom.resolution_arcmin())
    full = MapGeometry.car(shape, wcs, geom.coordsys)
    if full.shape != geom.shape or any(not np.isclose(full.wcs_header[k], geom.wcs_header[k])
                                       for k in ("CRPIX1", "CRPIX2", "CRVAL1", "CRVAL2")):
        raise ValueError(f"observe needs a full-sky CAR map; this one is {geom.shape} pixels at "
                         f"{geom.resolution_arcmin():g}' (full sky: {full.shape})")
    return geom


def _observe(da, geom: MapGeometry, fwhm: float, pixwin: bool, lmax: int, datapath) -> xr.DataArray:
    lead = [d for d in da.dims if d not in geom.dims]
    extra = [d for d in lead if d != "stokes"]
    if extra:
        d = extra[0]
        parts = [_observe(da.isel({d: i}), geom, fwhm, pixwin, lmax, datapath) for i in range(da.sizes[d])]
        return xr.concat(parts, dim=d, combine_attrs="override")
    if "stokes" in lead:
        labels = [str(s) for s in da["stokes"].values]
        if ("Q" in labels) != ("U" in labels):
            raise ValueError("Q and U are observed together (spin 2): the stokes axis needs both")
        parts = {s: da.sel(stokes=s) for s in labels}
        out = {}
        if "T" in labels:
            out["T"] = _observe_maps([parts["T"]], geom, fwhm, pixwin, lmax, 0, datapath)[0]
        if "Q" in labels:
            qu = [parts["Q"], parts["U"]]
            out["Q"], out["U"] = _observe_maps(qu, geom, fwhm, pixwin, lmax, 2, datapath)
        return xr.concat([out[s] for s in labels], dim="stokes", combine_attrs="override")
    stokes = str(da.coords["stokes"].values) if "stokes" in da.coords else None
    if stokes in ("Q", "U"):
        raise ValueError(f"Stokes {stokes} alone cannot be observed: Q and U are observed together "
                         "(spin 2); pass both on a stokes axis, e.g. xr.concat([q, u], 'stokes')")
    return _observe_maps([da], geom, fwhm, pixwin, lmax, 0, datapath)[0]


class _Maps:
    """The input maps, held by reference so dask does not compute them before the analysis task."""

    def __init__(self, arrays):
        self.arrays = arrays

    def __dask_tokenize__(self):
        return ("mmdl.beams._Maps", dask.base.tokenize(*self.arrays))

    def rows(self, a: int, b: int) -> np.ndarray:
        return np.stack([np.asarray(x[a:b], dtype=np.float32) for x in self.arrays])


def _alm(maps: _Maps, geom: MapGeometry, lmax: int, spin: int, factor: np.ndarray) -> np.ndarray:
    """alm (ncomp, nalm) of the maps times ``factor`` (l = 0..lmax)."""
    n = geom.shape[0]
    if geom.pixelization == "healpix":
        m = maps.rows(0, n)
        alm = healpix_map2alm(m if spin else m[0], lmax, spin)
    elif int(np.prod(geom.shape)) <= EXACT_ANALYSIS_PIXELS:
        whole = enmap.ndmap(maps.rows(0, n), geom.wcs)
        alm = np.atleast_2d(curvedsky.map2alm(whole if spin else whole[0], lmax=lmax, spin=spin))
    else:
        alm = car_map2alm_bands(maps.rows, geom.shape, geom.wcs, lmax, spin)
    alm = np.asarray(alm, np.complex128)
    return np.stack([hp.almxfl(a, factor) for a in alm])


def _block(alm: np.ndarray, geom: MapGeometry, lmax: int, spin: int, a: int, b: int, wx) -> np.ndarray:
    """Rows (CAR, with the RA factor ``wx`` of the pixel window when given) or pixels [a, b)."""
    if geom.pixelization == "healpix":
        return synthesize_healpix_block(alm, lmax, geom.nside, a, b, spin).astype(np.float32)
    rows = synthesize_car_rows(alm, lmax, geom.shape, geom.wcs, a, b, spin)
    if wx is not None:
        rows = np.fft.ifft(np.fft.fft(rows, axis=-1) * wx, axis=-1).real
    return rows.astype(np.float32)


def _dec_window(block: np.ndarray, wy: np.ndarray) -> np.ndarray:
    return np.fft.ifft(np.fft.fft(block, axis=-2) * wy[:, None], axis=-2).real.astype(np.float32)


def _observe_maps(das, geom: MapGeometry, fwhm: float, pixwin: bool, lmax: int, spin: int, datapath) -> list:
    nside = geom.nside if pixwin and geom.pixelization == "healpix" else None
    factor = beam_window(fwhm, lmax, nside, spin, datapath)
    maps = _Maps([x.data for x in das])
    alm = dask.delayed(_alm, pure=True)(maps, geom, lmax, spin, factor)
    wy = wx = None
    if pixwin and geom.pixelization == "car":
        wy, wx = enmap.calc_window(geom.shape)
    n, step = geom.shape[0], geom.chunks()[0]
    tail = tuple(geom.shape[1:])
    blocks = []
    for a in range(0, n, step):
        b = min(a + step, n)
        node = dask.delayed(_block, pure=True)(alm, geom, lmax, spin, a, b, wx)
        blocks.append(dsa.from_delayed(node, shape=(len(das), b - a) + tail, dtype=np.float32))
    data = dsa.concatenate(blocks, axis=1)
    if wy is not None:
        data = data.rechunk((1, n, step)).map_blocks(_dec_window, wy, dtype=np.float32)
    outs = []
    for i, src in enumerate(das):
        part = data[i].rechunk(geom.chunks())
        attrs = {k: v for k, v in src.attrs.items() if k != "content_digest"}
        attrs.update(beam_fwhm_arcmin=fwhm, pixel_window=pixwin, observe_lmax=lmax)
        outs.append(xr.DataArray(part, dims=src.dims, coords=src.coords, attrs=attrs, name=src.name))
    return outs
