"""Lazy HEALPix <-> CAR conversion of stored products.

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
"""

from __future__ import annotations

import math
import os
import shutil
import uuid
from pathlib import Path

import dask
import dask.array as dsa
import numpy as np

from mmdl import products
from mmdl.geometry import col_ra, row_dec, row_pixel_area
from mmdl.geometry.harmonics import (
    car_map2alm_bands,
    healpix_map2alm,
    healpix_rings,
    synthesize_car_rows,
    synthesize_healpix_block,
    synthesize_healpix_ranges,
)
from mmdl.store import DEFAULT_RELEASE, GroupWriter, MapGeometry, component_axis, group_path, root_dir

REFERENCE_RES_ARCMIN = 0.5
REFERENCE_NSIDE = 8192


def nside_for_res(res_arcmin: float) -> int:
    nside = REFERENCE_NSIDE * REFERENCE_RES_ARCMIN / res_arcmin
    n = 2 ** round(math.log2(nside))
    if abs(n - nside) > 1e-6 * nside:
        raise ValueError(f"no HEALPix nside matches CAR resolution {res_arcmin}' (8192 * 0.5 / res = {nside:g})")
    return n


def res_for_nside(nside: int) -> float:
    return REFERENCE_RES_ARCMIN * REFERENCE_NSIDE / nside


def lmax_for(component: str, geometry: MapGeometry) -> int:
    """The spec's band limit at reference resolution (0.5') scaled to ``geometry``'s resolution."""
    res = geometry.resolution_arcmin() if geometry.pixelization == "car" else res_for_nside(geometry.nside)
    return round(products.component(component).lmax_reference * REFERENCE_RES_ARCMIN / res)


def target_geometry(source: MapGeometry, target: str) -> MapGeometry:
    if target == "healpix":
        return MapGeometry.healpix(nside_for_res(source.resolution_arcmin()))
    from mmdl.geometry import fullsky_geometry

    shape, wcs = fullsky_geometry(res_for_nside(source.nside))
    return MapGeometry.car(shape, wcs)


# ----------------------------------------------------------------------------- harmonic route

# ----------------------------------------------------------------------------- pixel route

def car_to_healpix_pixels(read_rows, source: MapGeometry, nside: int, p0: int, p1: int) -> np.ndarray:
    """Flux-conserving assignment of CAR pixels into HEALPix RING pixels [p0, p1).

    read_rows(y0, y1) -> the CAR rows (y1 - y0, nx). Each CAR pixel's flux goes to the HEALPix pixel
    containing its centre; returns value = flux / HEALPix pixel area, float64 (p1 - p0,).
    """
    import healpy as hp
    from pixell import enmap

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
    ipix = hp.ang2pix(nside, (np.pi / 2 - dec)[:, None] * np.ones((1, nx)), np.mod(ra, 2 * np.pi)[None, :] * np.ones((len(rows), 1)))
    flux = vals * row_pixel_area(source.shape, source.wcs, rows)[:, None]
    keep = (ipix >= p0) & (ipix < p1)
    out = np.bincount(ipix[keep] - p0, flux[keep], minlength=p1 - p0)
    return out / hp.nside2pixarea(nside)


def healpix_to_car_pixels(read_pixels, nside: int, target: MapGeometry, y0: int, y1: int) -> np.ndarray:
    """Flux-conserving assignment of HEALPix RING pixels into CAR rows [y0, y1): (y1 - y0, nx).

    read_pixels(p0, p1) -> the HEALPix values of pixels [p0, p1).
    """
    import healpy as hp
    from pixell import enmap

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


# ----------------------------------------------------------------------------- lazy products

def _alm_cache(root: Path, release: str, seed: int, source: str, key: str) -> Path:
    return group_path(root, release, seed, source).parent / "alm" / f"{source}-{key}.zarr"


def cached_alm(root, release: str, seed: int, component: str, source: str, stokes=None, frequency=None) -> tuple[np.ndarray, int, int]:
    """(alm, lmax, spin) of a stored product, computed on first use and cached in the store."""
    import zarr

    from mmdl.catalog import open_product

    root = root_dir(root)
    spin = 2 if component == "cmb" and stokes in ("Q", "U") else 0
    key = products.product(component, frequency, stokes).key if spin == 0 else "cmb_QU"
    path = _alm_cache(root, release, seed, source, key)
    if (path / "zarr.json").is_file():
        arr = zarr.open_array(str(path), mode="r")
        return np.asarray(arr[:]), int(arr.attrs["lmax"]), spin
    if spin:
        maps = [open_product(seed, "cmb", stokes=s, pixelization=source, root=root, release=release) for s in "QU"]
    else:
        maps = [open_product(seed, component, frequency, pixelization=source, stokes=stokes, root=root, release=release)]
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


def _lazy(shape, chunk_axis0: int, block, *shared, dtype=np.float32):
    """A dask array of ``shape`` split along axis 0 every ``chunk_axis0``; block(a, b, *shared)
    computes rows [a:b]. ``shared`` delayed values are computed once per graph."""
    n = shape[0]
    parts = []
    for a in range(0, n, chunk_axis0):
        b = min(a + chunk_axis0, n)
        node = dask.delayed(block, pure=True)(a, b, *shared)
        parts.append(dsa.from_delayed(node, shape=(b - a,) + tuple(shape[1:]), dtype=dtype))
    return dsa.concatenate(parts, axis=0)


def converted_product(root, release: str, seed: int, component: str, frequency=None, stokes=None,
                      source: str = "car", target: str = "healpix", method: str | None = None,
                      block: int | None = None):
    """Lazy ``xarray.DataArray`` of a stored product converted from ``source`` to ``target``.

    ``block``: pixels (HEALPix) or rows (CAR) computed per task; default the target's chunk size
    (the cutout read unit). Persisting uses whole shards, which repeats fewer boundary rings.
    """
    import xarray as xr

    from mmdl.catalog import open_product

    if source == target:
        raise ValueError(f"product is already stored as {target}")
    block_size = block
    spec = products.component(component)
    method = method or spec.conversion
    if method not in ("harmonic", "pixel", "sum"):
        raise ValueError(f"unknown conversion method {method!r}; valid: harmonic, pixel")
    if method == "sum":
        parts = []
        for comp in spec.sum_of:
            axis, _ = component_axis(comp)
            parts.append(converted_product(root, release, seed, comp, frequency if axis == "freq" else None,
                                           "T" if axis == "stokes" else None, source, target, block=block))
        total = parts[0].drop_vars([c for c in parts[0].coords if c in ("stokes", "freq")])
        for p in parts[1:]:
            total = total + p.drop_vars([c for c in p.coords if c in ("stokes", "freq")])
        total.attrs = dict(parts[0].attrs, units=spec.units, long_name=spec.description, component=component)
        return total.rename(component)
    src = open_product(seed, component, frequency, pixelization=source, stokes=stokes, root=root, release=release)
    sgeom = MapGeometry.from_attrs(src.attrs["geometry"])
    tgeom = target_geometry(sgeom, target)
    shared = ()
    if method == "harmonic":
        shared = (dask.delayed(cached_alm, pure=True)(str(root_dir(root)), release, int(seed), component, source,
                                                       stokes, frequency),)
        comp_index = {"Q": 0, "U": 1}.get(stokes, 0) if component == "cmb" else 0
        if target == "healpix":
            def compute_block(a, b, alm_info):
                alm, lmax, spin = alm_info
                return synthesize_healpix_block(alm, lmax, tgeom.nside, a, b, spin)[comp_index].astype(np.float32)
        else:
            def compute_block(a, b, alm_info):
                alm, lmax, spin = alm_info
                return synthesize_car_rows(alm, lmax, tgeom.shape, tgeom.wcs, a, b, spin)[comp_index].astype(np.float32)
    else:
        if target == "healpix":
            def compute_block(a, b):
                return car_to_healpix_pixels(lambda y0, y1: src[y0:y1].values, sgeom, tgeom.nside, a, b).astype(np.float32)
        else:
            def compute_block(a, b):
                return healpix_to_car_pixels(lambda p0, p1: src[p0:p1].values, sgeom.nside, tgeom, a, b).astype(np.float32)
    data = _lazy(tgeom.shape, block_size or tgeom.chunks()[0], compute_block, *shared)
    if target == "car":
        data = data.rechunk(tgeom.chunks())
    coords = {k: v for k, v in src.coords.items() if k in ("freq", "stokes")} | tgeom.coords()
    attrs = dict(src.attrs, geometry=tgeom.attrs(), converted_from=source, conversion=method)
    return xr.DataArray(data, dims=tgeom.dims, coords=coords, attrs=attrs, name=component)


def persist(root, release: str, seed: int, target: str, source: str | None = None, force: bool = False) -> Path:
    """Convert every product of a seed into ``target`` and commit it to the store and catalogue."""
    from mmdl.catalog import commit, open_catalog

    release = release or DEFAULT_RELEASE
    view = open_catalog(root)
    rows = view.df[(view.df.release == release) & (view.df.seed == int(seed))]
    have = sorted(set(rows.pixelization))
    if not have:
        raise ValueError(f"seed {seed} of release {release!r} is not in the catalogue")
    source = source or next(p for p in have if p != target)
    comps = list(dict.fromkeys(rows[rows.pixelization == source].component))
    first = converted_product(root, release, seed, comps[0], *_first_labels(comps[0]), source=source, target=target)
    geom = MapGeometry.from_attrs(first.attrs["geometry"])
    writer = GroupWriter(root, release, seed, geom, attrs={"converted_from": source}, components=comps, overwrite=force)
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
                da = converted_product(root, release, seed, comp, freq, stokes, source=source, target=target,
                                       block=geom.shards()[0])
                with dask.config.set(scheduler="synchronous"):  # ducc0 threads use the cores
                    for sl in geom.shard_slices():
                        writer.write(comp, np.asarray(da[sl[0]].values), index=index, rows=sl[0])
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
