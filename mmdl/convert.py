"""HEALPix <-> CAR conversion of stored products: the geometry rules, the two routes, the alm cache,
``Conversion`` (a product's target computed block by block) and ``persist``. The lazy converted
array is :mod:`mmdl.readers.converted`.

Two routes, chosen per component by the product spec (``conversion``):

- harmonic (kappa, ksz, tsz, cmb): the source map's alm, computed once per product and cached in
  the store (``store/<release>/<seed>/alm/``), then synthesised block by block on the target
  rings (HEALPix RING pixel blocks or CAR row bands) with ducc0, so the target map is never held in
  memory whole. The band limit is the spec's ``lmax_reference`` scaled to the source resolution.
- pixel (cib, radio): flux-conserving assignment: every source pixel's flux (value x solid angle)
  goes to the target pixel holding its centre; values are flux / target pixel area. No ringing,
  total flux kept to float precision. ``method="harmonic"`` (the paper's lmax = 25000 route at
  0.5') remains available.
- total: the sum of its converted parts.

Geometry rules: CAR at res r arcmin <-> HEALPix nside = 8192 * 0.5 / r (a power of two).
Sources are read as stored (:mod:`mmdl.readers.stored`), never through a conversion.
"""

from __future__ import annotations

import math
import os
import shutil
import uuid
from pathlib import Path

import dask
import healpy as hp
import numpy as np
import zarr
from pixell import enmap

from mmdl import products
from mmdl.catalog import commit, open_catalog
from mmdl.geometry import col_ra, fullsky_geometry, row_dec, row_pixel_area
from mmdl.geometry.harmonics import (
    car_map2alm_bands,
    healpix_map2alm,
    healpix_rings,
    synthesize_car_rows,
    synthesize_healpix_block,
    synthesize_healpix_ranges,
)
from mmdl.readers.stored import open_stored
from mmdl.store import DEFAULT_RELEASE, GroupWriter, MapGeometry, component_axis, group_path, root_dir

REFERENCE_RES_ARCMIN = 0.5
REFERENCE_NSIDE = 8192


def nside_for_res(res_arcmin: float) -> int:
    nside = REFERENCE_NSIDE * REFERENCE_RES_ARCMIN / res_arcmin
    n = 2 ** round(math.log2(nside))
    if abs(n - nside) > 1e-6 * nside:
        raise ValueError(f"no HEALPix nside matches CAR resolution {res_arcmin}' "
                         f"(8192 * 0.5 / res = {nside:g})")
    return n


def res_for_nside(nside: int) -> float:
    return REFERENCE_RES_ARCMIN * REFERENCE_NSIDE / nside


def lmax_for(component: str, geometry: MapGeometry) -> int:
    """The spec's band limit at reference resolution (0.5') scaled to ``geometry``'s resolution."""
    res = geometry.resolution_arcmin() if geometry.pixelization == "car" else res_for_nside(geometry.nside)
    return round(products.component(component).lmax_reference * REFERENCE_RES_ARCMIN / res)


def target_geometry(source: MapGeometry, target: str) -> MapGeometry:
    """The geometry ``source`` converts to: HEALPix of the matching nside, or the full-sky CAR."""
    if target == "healpix":
        return MapGeometry.healpix(nside_for_res(source.resolution_arcmin()))
    shape, wcs = fullsky_geometry(res_for_nside(source.nside))
    return MapGeometry.car(shape, wcs)


# ----------------------------------------------------------------------------- pixel route

def car_to_healpix_pixels(read_rows, source: MapGeometry, nside: int, p0: int, p1: int) -> np.ndarray:
    """Flux-conserving assignment of CAR pixels into HEALPix RING pixels [p0, p1).

    read_rows(y0, y1) -> the CAR rows (y1 - y0, nx). Each CAR pixel's flux goes to the HEALPix pixel
    containing its centre; returns value = flux / HEALPix pixel area, float64 (p1 - p0,).
    """
    theta, _, _, start = healpix_rings(nside)
    r0 = int(np.searchsorted(start, p0, side="right") - 1)
    r1 = int(np.searchsorted(start, p1 - 1, side="right"))
    dec_hi = np.pi / 2 - theta[r0] + 2 * np.pi / (4 * nside)
    dec_lo = np.pi / 2 - theta[r1 - 1] - 2 * np.pi / (4 * nside)
    ny, nx = source.shape
    ys = enmap.sky2pix(source.shape, source.wcs, [np.array([dec_lo, dec_hi]), np.zeros(2)])[0]
    y0, y1 = max(int(np.floor(ys.min())) - 1, 0), min(int(np.ceil(ys.max())) + 2, ny)
    rows = np.arange(y0, y1)
    vals = np.asarray(read_rows(y0, y1), dtype=np.float64)
    dec, ra = row_dec(source.shape, source.wcs, rows), col_ra(source.shape, source.wcs)
    ipix = hp.ang2pix(nside, (np.pi / 2 - dec)[:, None] * np.ones((1, nx)),
                      np.mod(ra, 2 * np.pi)[None, :] * np.ones((len(rows), 1)))
    flux = vals * row_pixel_area(source.shape, source.wcs, rows)[:, None]
    keep = (ipix >= p0) & (ipix < p1)
    out = np.bincount(ipix[keep] - p0, flux[keep], minlength=p1 - p0)
    return out / hp.nside2pixarea(nside)


def healpix_to_car_pixels(read_pixels, nside: int, target: MapGeometry, y0: int, y1: int) -> np.ndarray:
    """Flux-conserving assignment of HEALPix RING pixels into CAR rows [y0, y1): (y1 - y0, nx).

    read_pixels(p0, p1) -> the HEALPix values of pixels [p0, p1).
    """
    _ny, nx = target.shape
    dec_edges = enmap.pix2sky(target.shape, target.wcs, [np.array([y0 - 0.5, y1 - 0.5]), np.zeros(2)])[0]
    th_lo = np.pi / 2 - dec_edges.max() - 2 * np.pi / (4 * nside)
    th_hi = np.pi / 2 - dec_edges.min() + 2 * np.pi / (4 * nside)
    theta, _, _, start = healpix_rings(nside)
    r0 = max(int(np.searchsorted(theta, th_lo)) - 1, 0)
    r1 = min(int(np.searchsorted(theta, th_hi)) + 1, len(theta))
    p0 = int(start[r0])
    p1 = int(start[r1]) if r1 < len(start) else 12 * nside * nside
    vals = np.asarray(read_pixels(p0, p1), dtype=np.float64)
    th, ph = hp.pix2ang(nside, np.arange(p0, p1))
    y, x = enmap.sky2pix(target.shape, target.wcs, [np.pi / 2 - th, ph])
    yi = np.rint(y).astype(np.int64)
    xi = np.mod(np.rint(x).astype(np.int64), nx)
    keep = (yi >= y0) & (yi < y1)
    flux = vals[keep] * hp.nside2pixarea(nside)
    out = np.bincount((yi[keep] - y0) * nx + xi[keep], flux, minlength=(y1 - y0) * nx).reshape(y1 - y0, nx)
    return out / row_pixel_area(target.shape, target.wcs, np.arange(y0, y1))[:, None]


# ----------------------------------------------------------------------------- alm cache

def _alm_cache(root: Path, release: str, seed: int, source: str, key: str) -> Path:
    return group_path(root, release, seed, source).parent / "alm" / f"{source}-{key}.zarr"


def cached_alm(root, release: str, seed: int, component: str, source: str, stokes=None,
               frequency=None) -> tuple[np.ndarray, int, int]:
    """(alm, lmax, spin) of a stored product, computed on first use and cached in the store.

    alm: complex64, healpy triangular layout; (nalm,) for spin 0, (2, nalm) E/B of cmb Q, U.
    """
    root = root_dir(root)
    spin = 2 if component == "cmb" and stokes in ("Q", "U") else 0
    key = products.product(component, frequency, stokes).key if spin == 0 else "cmb_QU"
    path = _alm_cache(root, release, seed, source, key)
    if (path / "zarr.json").is_file():
        arr = zarr.open_array(str(path), mode="r")
        return np.asarray(arr[:]), int(arr.attrs["lmax"]), spin
    if spin:
        maps = [open_stored(root, release, seed, "cmb", None, s, source) for s in "QU"]
    else:
        maps = [open_stored(root, release, seed, component, frequency, stokes, source)]
    geometry = MapGeometry.from_attrs(maps[0].attrs["geometry"])
    lmax = lmax_for(component, geometry)
    if geometry.pixelization == "car":
        alm = car_map2alm_bands(lambda y0, y1: np.stack([m[y0:y1].values for m in maps]), geometry.shape,
                                geometry.wcs, lmax, spin)
    else:
        m = np.stack([np.asarray(x.values) for x in maps])
        alm = healpix_map2alm(m if spin else m[0], lmax, spin)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}")
    tmp.parent.mkdir(parents=True, exist_ok=True)
    alm = alm.astype(np.complex64)
    arr = zarr.create_array(str(tmp), shape=alm.shape, dtype="complex64", chunks=alm.shape)
    arr[:] = alm
    arr.attrs.update({"lmax": lmax, "spin": spin, "component": component, "source": source,
                      "layout": "healpy triangular (m-major), complex64"})
    try:
        os.replace(tmp, path)
    except OSError:  # another process cached it first
        shutil.rmtree(tmp, ignore_errors=True)
    return alm, lmax, spin


# ----------------------------------------------------------------------------- conversion

class Conversion:
    """One stored product converted from the ``source`` to the ``target`` pixelization, block by block.

    ``method``: harmonic, pixel or sum (default: the product spec's ``conversion``). ``geometry``: the
    target's; ``source_array``: the lazy stored source (None for a sum, whose ``parts`` are the
    Conversions of its components). ``rows(a, b)``: target rows (CAR) or RING pixels (HEALPix) [a, b).
    """

    def __init__(self, root, release: str, seed: int, component: str, frequency=None, stokes=None,
                 source: str = "car", target: str = "healpix", method: str | None = None):
        if source == target:
            raise ValueError(f"product is already stored as {target}")
        spec = products.component(component)
        method = method or spec.conversion
        if method not in ("harmonic", "pixel", "sum"):
            raise ValueError(f"unknown conversion method {method!r}; valid: harmonic, pixel")
        self.root, self.release, self.seed = root, release, seed
        self.component, self.frequency, self.stokes = component, frequency, stokes
        self.source, self.target, self.method = source, target, method
        self.parts: list[Conversion] = []
        self.source_array = None
        if method == "sum":
            for comp in spec.sum_of:
                axis, _ = component_axis(comp)
                self.parts.append(Conversion(root, release, seed, comp, frequency if axis == "freq" else None,
                                             "T" if axis == "stokes" else None, source, target))
            self.geometry = self.parts[0].geometry
        else:
            self.source_array = open_stored(root, release, seed, component, frequency, stokes, source)
            self.source_geometry = MapGeometry.from_attrs(self.source_array.attrs["geometry"])
            self.geometry = target_geometry(self.source_geometry, target)

    def __dask_tokenize__(self):
        return ("mmdl.convert.Conversion", str(root_dir(self.root)), self.release, int(self.seed),
                self.component, self.frequency, self.stokes, self.source, self.target, self.method)

    def alm(self) -> tuple[np.ndarray, int, int]:
        """(alm, lmax, spin) of the source (harmonic route), from the store's cache."""
        return cached_alm(self.root, self.release, self.seed, self.component, self.source, self.stokes,
                          self.frequency)

    def rows(self, a: int, b: int, alm_info=None) -> np.ndarray:
        """Target rows [a, b) (CAR, (b - a, nx)) or RING pixels [a, b) (HEALPix), float32; ``alm_info``
        is ``alm()``, computed here if not given."""
        if self.method == "sum":
            total = self.parts[0].rows(a, b)
            for part in self.parts[1:]:
                total = total + part.rows(a, b)
            return total
        tgeom, sgeom, src = self.geometry, self.source_geometry, self.source_array
        if self.method == "harmonic":
            alm, lmax, spin = alm_info if alm_info is not None else self.alm()
            index = {"Q": 0, "U": 1}.get(self.stokes, 0) if self.component == "cmb" else 0
            if self.target == "healpix":
                maps = synthesize_healpix_block(alm, lmax, tgeom.nside, a, b, spin)
            else:
                maps = synthesize_car_rows(alm, lmax, tgeom.shape, tgeom.wcs, a, b, spin)
            return maps[index].astype(np.float32)
        if self.target == "healpix":
            out = car_to_healpix_pixels(lambda y0, y1: src[y0:y1].values, sgeom, tgeom.nside, a, b)
        else:
            out = healpix_to_car_pixels(lambda p0, p1: src[p0:p1].values, sgeom.nside, tgeom, a, b)
        return out.astype(np.float32)


def persist(root, release: str, seed: int, target: str, source: str | None = None,
            force: bool = False) -> Path:
    """Convert every product of a seed into ``target`` and commit it to the store and catalogue."""
    release = release or DEFAULT_RELEASE
    view = open_catalog(root)
    rows = view.df[(view.df.release == release) & (view.df.seed == int(seed))]
    have = sorted(set(rows.pixelization))
    if not have:
        raise ValueError(f"seed {seed} of release {release!r} is not in the catalogue")
    source = source or next(p for p in have if p != target)
    comps = list(dict.fromkeys(rows[rows.pixelization == source].component))
    geom = Conversion(root, release, seed, comps[0], *_first_labels(comps[0]), source=source,
                      target=target).geometry
    writer = GroupWriter(root, release, seed, geom, attrs={"converted_from": source}, components=comps,
                         overwrite=force)
    try:
        for comp in comps:
            axis, labels = component_axis(comp)
            for i, label in enumerate(labels or [None]):
                freq = label if axis == "freq" else None
                stokes = label if axis == "stokes" else None
                index = i if axis else None
                method = products.component(comp).conversion
                if method == "harmonic" and target == "healpix":
                    _write_healpix_harmonic(writer, root, release, seed, comp, freq, stokes, index, source)
                    continue
                conv = Conversion(root, release, seed, comp, freq, stokes, source=source, target=target)
                # source reads in this thread; ducc0 threads use the cores
                with dask.config.set(scheduler="synchronous"):
                    for sl in geom.shard_slices():
                        writer.write(comp, conv.rows(sl[0].start, sl[0].stop), index=index, rows=sl[0])
        path = writer.commit()
    except BaseException:
        writer.abort()
        raise
    commit(root, release, seed, target, components=comps, provenance={"converted_from": source})
    return path


def _write_healpix_harmonic(writer, root, release, seed, comp, freq, stokes, index, source) -> None:
    """Synthesise a harmonic product shard by shard, each shard with its mirror in one call."""
    alm, lmax, spin = cached_alm(root, release, seed, comp, source, stokes, freq)
    row = {"Q": 0, "U": 1}.get(stokes, 0) if comp == "cmb" else 0
    geom = writer.geometry
    slices = [sl[0] for sl in geom.shard_slices()]
    n = len(slices)
    for i in range((n + 1) // 2):
        pair = [slices[i]] if i == n - 1 - i else [slices[i], slices[n - 1 - i]]
        maps = synthesize_healpix_ranges(alm, lmax, geom.nside, [(s.start, s.stop) for s in pair], spin)
        for sl, m in zip(pair, maps):
            writer.write(comp, m[row].astype(np.float32), index=index, rows=sl)


def _first_labels(component):
    axis, labels = component_axis(component)
    return (labels[0] if axis == "freq" else None, labels[0] if axis == "stokes" else None)
