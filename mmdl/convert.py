"""HEALPix <-> CAR conversion of stored products: the geometry rules, the two routes, the alm cache,
``Conversion`` (a product's target computed block by block) and ``persist``. The lazy converted
array is :mod:`mmdl.readers.converted`.

Two routes, chosen per component by the product spec (``conversion``):

- harmonic (kappa, ksz, tsz, cmb): the source map's alm, computed once per product and cached
  (:func:`alm_cache_dirs`: in the store's ``store/<release>/<seed>/alm/``, or a user cache when the
  store is read-only or ``$MMDL_CACHE`` is set), keyed by the source's content digest, the band
  limit and the frame, then synthesised block by block on the target rings (HEALPix RING pixel
  blocks or CAR row bands) with ducc0, so the target map is never held in memory whole. The band
  limit is the lower of the source's and the target's own (:func:`band_limit`: CAR 180 deg / res,
  HEALPix 3 nside - 1), unless ``lmax`` is given; it is recorded (``conversion_lmax``).
- pixel (cib, radio): flux-conserving assignment: every source pixel's flux (value x solid angle)
  goes to the target pixel holding its centre; values are flux / target pixel area. No ringing,
  total flux kept to float precision. ``method="harmonic"`` (the paper's lmax = 25000 route at
  0.5') remains available.
- total: the sum of its converted parts.

Geometry rules: CAR at res r arcmin <-> HEALPix nside = 8192 * 0.5 / r (a power of two; ``nside``
chooses another); a HEALPix map whose r does not divide 180 deg (nside <= 128) goes to the CAR grid
with the next whole number of rows. ``ordering`` NEST and ``coord`` galactic (alm rotated with
``healpy.Rotator``; source pixel centres rotated for the pixel route) are options
(:class:`ConversionOptions`). Sources are read as stored (:mod:`mmdl.readers.stored`), never
through a conversion.
"""

from __future__ import annotations

import math
import os
import shutil
import threading
from dataclasses import dataclass
from pathlib import Path

import dask
import healpy as hp
import numpy as np
import platformdirs
import zarr
from pixell import curvedsky, enmap
from zarr.codecs import Crc32cCodec

from mmdl import products
from mmdl.catalog import commit, open_catalog
from mmdl.geometry import col_ra, fullsky_geometry, row_dec, row_pixel_area
from mmdl.geometry.harmonics import (
    car_legendre,
    car_map2alm_bands,
    healpix_legendre,
    healpix_map2alm,
    healpix_rings,
    legendre_pixels,
    legendre_rows,
    synthesize_car_rows,
    synthesize_healpix_block,
)
from mmdl.readers.stored import open_stored
from mmdl.store import (
    COORDSYS,
    DEFAULT_RELEASE,
    ORDERINGS,
    GroupWriter,
    MapGeometry,
    component_axis,
    group_path,
    root_dir,
    strict_store,
)

REFERENCE_RES_ARCMIN = 0.5
REFERENCE_NSIDE = 8192
# CAR maps up to this many pixels (0.5 GB of float32; 1.5' full sky) are analysed whole by pixell's
# map2alm (exact for band-limited maps up to the CAR band limit); larger ones band by band, never
# whole in memory (exact below half the band limit, ~1e-4 relative error near it)
EXACT_ANALYSIS_PIXELS = 2**27


@dataclass(frozen=True)
class ConversionOptions:
    """What a conversion makes: ``nside`` of a HEALPix target (default: matched to the source's
    resolution), harmonic band limit ``lmax`` (default: :func:`conversion_lmax`), HEALPix
    ``ordering`` RING or NEST, target frame ``coord`` equatorial or galactic."""

    nside: int | None = None
    lmax: int | None = None
    ordering: str = "RING"
    coord: str = "equatorial"

    def checked(self, target: str) -> ConversionOptions:
        """These options, normalised, for a ``target`` pixelization; ``ValueError`` naming a bad one."""
        ordering = {"NESTED": "NEST"}.get(str(self.ordering).upper(), str(self.ordering).upper())
        if ordering not in ORDERINGS:
            raise ValueError(f"unknown ordering {self.ordering!r}; valid: {', '.join(ORDERINGS)}")
        if self.coord not in COORDSYS:
            raise ValueError(f"unknown coord {self.coord!r}; valid: {', '.join(COORDSYS)}")
        if target == "car" and (self.nside is not None or ordering != "RING"):
            raise ValueError("nside and ordering choose a HEALPix target; the target here is car")
        if self.nside is not None:
            MapGeometry.healpix(self.nside)  # a power of two
        if self.lmax is not None and not (isinstance(self.lmax, int | np.integer) and self.lmax > 0):
            raise ValueError(f"lmax must be a positive integer; got {self.lmax!r}")
        return ConversionOptions(None if self.nside is None else int(self.nside),
                                 None if self.lmax is None else int(self.lmax), ordering, self.coord)

    def record(self) -> dict:
        return {"nside": self.nside, "lmax": self.lmax, "ordering": self.ordering, "coord": self.coord}


def nside_for_res(res_arcmin: float) -> int:
    nside = REFERENCE_NSIDE * REFERENCE_RES_ARCMIN / res_arcmin
    n = 2 ** round(math.log2(nside))
    if abs(n - nside) > 1e-6 * nside:
        raise ValueError(f"no HEALPix nside matches CAR resolution {res_arcmin}' "
                         f"(8192 * 0.5 / res = {nside:g}); choose one with nside=")
    return n


def res_for_nside(nside: int) -> float:
    return REFERENCE_RES_ARCMIN * REFERENCE_NSIDE / nside


def band_limit(geometry: MapGeometry) -> int:
    """The highest multipole a map of ``geometry`` carries: CAR 180 deg / res (pixell's Nyquist
    ``res2lmax``, = the number of rows of a full sky); HEALPix 3 nside - 1."""
    if geometry.pixelization == "car":
        return round(180 * 60 / geometry.resolution_arcmin())
    return 3 * geometry.nside - 1


def conversion_lmax(source: MapGeometry, target: MapGeometry) -> int:
    """The default harmonic band limit: the lower of the source's and the target's own."""
    return min(band_limit(source), band_limit(target))


def target_geometry(source: MapGeometry, target: str,
                    options: ConversionOptions | None = None) -> MapGeometry:
    """The geometry ``source`` converts to: HEALPix of the matching (or chosen) nside, or the
    full-sky CAR of the matching resolution, in the frame ``options.coord``."""
    options = (options or ConversionOptions()).checked(target)
    coordsys = COORDSYS[options.coord]
    if target == "healpix":
        nside = options.nside or nside_for_res(source.resolution_arcmin())
        return MapGeometry.healpix(nside, options.ordering, coordsys)
    rows = math.ceil(180 * 60 / res_for_nside(source.nside) - 1e-9)  # whole rows, no coarser pixels
    shape, wcs = fullsky_geometry(180 * 60 / rows)
    return MapGeometry.car(shape, wcs, coordsys)


def rotator(source: MapGeometry, target: MapGeometry) -> hp.Rotator | None:
    """healpy's rotation from the source frame to the target's (None: the same frame)."""
    if source.coordsys == target.coordsys:
        return None
    return hp.Rotator(coord=[source.coordsys, target.coordsys])


# ----------------------------------------------------------------------------- pixel route

def car_to_healpix_pixels(read_rows, source: MapGeometry, nside: int, p0: int, p1: int,
                          rot: hp.Rotator | None = None) -> np.ndarray:
    """Flux-conserving assignment of CAR pixels into HEALPix RING pixels [p0, p1).

    read_rows(y0, y1) -> the CAR rows (y1 - y0, nx). Each CAR pixel's flux goes to the HEALPix pixel
    containing its centre (rotated by ``rot`` into the target frame: then every row is read);
    returns value = flux / HEALPix pixel area, float64 (p1 - p0,).
    """
    ny, nx = source.shape
    if rot is None:
        theta, _, _, start = healpix_rings(nside)
        r0 = int(np.searchsorted(start, p0, side="right") - 1)
        r1 = int(np.searchsorted(start, p1 - 1, side="right"))
        dec_hi = np.pi / 2 - theta[r0] + 2 * np.pi / (4 * nside)
        dec_lo = np.pi / 2 - theta[r1 - 1] - 2 * np.pi / (4 * nside)
        ys = enmap.sky2pix(source.shape, source.wcs, [np.array([dec_lo, dec_hi]), np.zeros(2)])[0]
        y0, y1 = max(int(np.floor(ys.min())) - 1, 0), min(int(np.ceil(ys.max())) + 2, ny)
    else:
        y0, y1 = 0, ny
    rows = np.arange(y0, y1)
    vals = np.asarray(read_rows(y0, y1), dtype=np.float64)
    dec, ra = row_dec(source.shape, source.wcs, rows), col_ra(source.shape, source.wcs)
    th = (np.pi / 2 - dec)[:, None] * np.ones((1, nx))
    ph = np.mod(ra, 2 * np.pi)[None, :] * np.ones((len(rows), 1))
    if rot is not None:
        th, ph = rot(th.ravel(), ph.ravel())
        th, ph = th.reshape(len(rows), nx), ph.reshape(len(rows), nx)
    ipix = hp.ang2pix(nside, th, np.mod(ph, 2 * np.pi))
    flux = vals * row_pixel_area(source.shape, source.wcs, rows)[:, None]
    keep = (ipix >= p0) & (ipix < p1)
    out = np.bincount(ipix[keep] - p0, flux[keep], minlength=p1 - p0)
    return out / hp.nside2pixarea(nside)


def healpix_to_car_pixels(read_pixels, nside: int, target: MapGeometry, y0: int, y1: int,
                          rot: hp.Rotator | None = None) -> np.ndarray:
    """Flux-conserving assignment of HEALPix RING pixels into CAR rows [y0, y1): (y1 - y0, nx).

    read_pixels(p0, p1) -> the HEALPix values of pixels [p0, p1); ``rot`` rotates the pixel
    centres into the target frame (then every pixel is read).
    """
    _ny, nx = target.shape
    if rot is None:
        dec_edges = enmap.pix2sky(target.shape, target.wcs, [np.array([y0 - 0.5, y1 - 0.5]), np.zeros(2)])[0]
        th_lo = np.pi / 2 - dec_edges.max() - 2 * np.pi / (4 * nside)
        th_hi = np.pi / 2 - dec_edges.min() + 2 * np.pi / (4 * nside)
        theta, _, _, start = healpix_rings(nside)
        r0 = max(int(np.searchsorted(theta, th_lo)) - 1, 0)
        r1 = min(int(np.searchsorted(theta, th_hi)) + 1, len(theta))
        p0 = int(start[r0])
        p1 = int(start[r1]) if r1 < len(start) else 12 * nside * nside
    else:
        p0, p1 = 0, 12 * nside * nside
    vals = np.asarray(read_pixels(p0, p1), dtype=np.float64)
    th, ph = hp.pix2ang(nside, np.arange(p0, p1))
    if rot is not None:
        th, ph = rot(th, ph)
    y, x = enmap.sky2pix(target.shape, target.wcs, [np.pi / 2 - th, ph])
    yi = np.rint(y).astype(np.int64)
    xi = np.mod(np.rint(x).astype(np.int64), nx)
    keep = (yi >= y0) & (yi < y1)
    flux = vals[keep] * hp.nside2pixarea(nside)
    out = np.bincount((yi[keep] - y0) * nx + xi[keep], flux, minlength=(y1 - y0) * nx).reshape(y1 - y0, nx)
    return out / row_pixel_area(target.shape, target.wcs, np.arange(y0, y1))[:, None]


# ----------------------------------------------------------------------------- alm cache

def alm_cache_dirs(root, release: str, seed: int) -> list[Path]:
    """Where cached alm are looked for, in order; they are written into the first writable one:
    ``$MMDL_CACHE/alm`` alone when set; else the store's ``store/<release>/<seed>/alm/``, then the
    user cache (``platformdirs.user_cache_dir("mmdl")/alm``) for stores that are read-only."""
    if os.environ.get("MMDL_CACHE"):
        return [Path(os.environ["MMDL_CACHE"]) / "alm"]
    return [group_path(root, release, seed, "car").parent / "alm",
            Path(platformdirs.user_cache_dir("mmdl")) / "alm"]


def _writable(directory: Path) -> bool:
    probe = directory
    while not probe.exists():
        probe = probe.parent
    return os.access(probe, os.W_OK)


def cached_alm(root, release: str, seed: int, component: str, source: str, stokes=None,
               frequency=None, lmax: int | None = None, coordsys: str = "C") -> tuple[np.ndarray, int, int]:
    """(alm, lmax, spin) of a stored product at band limit ``lmax`` (default: the source's own,
    :func:`band_limit`), in the frame ``coordsys`` (C, G), computed on first use and cached.

    alm: complex64, healpy triangular layout; (1, nalm) for spin 0, (2, nalm) E/B of the Q, U of a
    polarized component (cmb, cmb_unlensed). The cache entry is named by the source's content
    digest (its shard checksums, or a FITS file's size and time), so a source rewritten with other
    data (``ingest``/``generate``/``convert --force``) never meets a stale entry; entries of older
    contents are removed when a new one is written.
    """
    root = root_dir(root)
    spin = 2 if products.component(component).polarized and stokes in ("Q", "U") else 0
    key = products.product(component, frequency, stokes).key if spin == 0 else f"{component}_QU"
    if spin:
        maps = [open_stored(root, release, seed, component, None, s, source) for s in "QU"]
    else:
        maps = [open_stored(root, release, seed, component, frequency, stokes, source)]
    geometry = MapGeometry.from_attrs(maps[0].attrs["geometry"])
    lmax = int(lmax or band_limit(geometry))
    digest = "".join(m.attrs["content_digest"] for m in maps)
    stem = f"{source}-{key}-"
    name = f"{stem}{digest}-l{lmax}-{geometry.coordsys}{coordsys}.zarr"
    dirs = alm_cache_dirs(root, release, seed)
    for d in dirs:
        if (d / name / "zarr.json").is_file():
            arr = zarr.open_array(strict_store(d / name), mode="r")
            return np.asarray(arr[:]), int(arr.attrs["lmax"]), spin
    if geometry.pixelization == "car" and int(np.prod(geometry.shape)) <= EXACT_ANALYSIS_PIXELS:
        whole = enmap.ndmap(np.stack([np.asarray(m.values) for m in maps]), geometry.wcs)
        alm = np.atleast_2d(curvedsky.map2alm(whole if spin else whole[0], lmax=lmax, spin=spin))
    elif geometry.pixelization == "car":
        alm = car_map2alm_bands(lambda y0, y1: np.stack([m[y0:y1].values for m in maps]), geometry.shape,
                                geometry.wcs, lmax, spin)
    else:
        m = np.stack([np.asarray(x.values) for x in maps])
        if geometry.ordering == "NEST":
            m = np.stack([hp.reorder(x, n2r=True) for x in m])
        alm = healpix_map2alm(m if spin else m[0], lmax, spin)
    if geometry.coordsys != coordsys:
        rot = hp.Rotator(coord=[geometry.coordsys, coordsys])
        full = np.asarray(alm, np.complex128)
        alm = (rot.rotate_alm([np.zeros_like(full[0]), *full], lmax=lmax)[1:] if spin
               else rot.rotate_alm(full[0], lmax=lmax)[None])
    alm = np.asarray(alm).astype(np.complex64)
    attrs = {"lmax": lmax, "spin": spin, "component": component, "source": source, "coordsys": coordsys,
             "source_digest": digest, "layout": "healpy triangular (m-major), complex64"}
    for d in dirs:
        if _writable(d) and _write_cache(d, name, stem, alm, attrs):
            break
    return alm, lmax, spin


def _write_cache(directory: Path, name: str, stem: str, alm: np.ndarray, attrs: dict) -> bool:
    """Write one cache entry atomically (temporary ``.<name>.<pid>.tmp`` + rename) and remove the
    entries of older source contents; False if the directory cannot be written."""
    tmp = directory / f".{name}.{os.getpid()}.tmp"
    try:
        directory.mkdir(parents=True, exist_ok=True)
        arr = zarr.create_array(str(tmp), shape=alm.shape, dtype="complex64", chunks=alm.shape,
                                compressors=(Crc32cCodec(),), overwrite=True)
        arr[:] = alm
        arr.attrs.update(attrs)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
        return False
    try:
        os.replace(tmp, directory / name)
    except OSError:  # another process cached it first
        shutil.rmtree(tmp, ignore_errors=True)
    for old in directory.glob(f"{stem}*.zarr"):
        if old.name != name and old.name.split("-l")[-1] == name.split("-l")[-1]:
            shutil.rmtree(old, ignore_errors=True)
    return True


# ----------------------------------------------------------------------------- conversion

class Conversion:
    """One stored product converted from the ``source`` to the ``target`` pixelization, block by block.

    ``method``: harmonic, pixel or sum (default: the product spec's ``conversion``); ``options``:
    :class:`ConversionOptions`. ``geometry``: the target's; ``lmax``: the harmonic band limit;
    ``source_array``: the lazy stored source (None for a sum, whose ``parts`` are the Conversions
    of its components). ``rows(a, b)``: target rows (CAR) or pixels in the target's ordering
    (HEALPix) [a, b).
    """

    def __init__(self, root, release: str, seed: int, component: str, frequency=None, stokes=None,
                 source: str = "car", target: str = "healpix", method: str | None = None,
                 options: ConversionOptions | None = None):
        if source == target:
            raise ValueError(f"product is already stored as {target}")
        spec = products.component(component)
        method = method or spec.conversion
        if method not in ("harmonic", "pixel", "sum"):
            raise ValueError(f"unknown conversion method {method!r}; valid: harmonic, pixel")
        self.options = (options or ConversionOptions()).checked(target)
        self.root, self.release, self.seed = root, release, seed
        self.component, self.frequency, self.stokes = component, frequency, stokes
        self.source, self.target, self.method = source, target, method
        self.parts: list[Conversion] = []
        self.source_array = None
        self._lock, self._kept = threading.Lock(), {}
        if method == "sum":
            for comp in spec.sum_of:
                axis, _ = component_axis(comp)
                self.parts.append(Conversion(root, release, seed, comp, frequency if axis == "freq" else None,
                                             "T" if axis == "stokes" else None, source, target,
                                             options=self.options))
            self.geometry, self.lmax = self.parts[0].geometry, self.parts[0].lmax
            self.source_digest = "+".join(p.source_digest for p in self.parts)
        else:
            self.source_array = open_stored(root, release, seed, component, frequency, stokes, source)
            self.source_geometry = MapGeometry.from_attrs(self.source_array.attrs["geometry"])
            self.geometry = target_geometry(self.source_geometry, target, self.options)
            self.lmax = self.options.lmax or conversion_lmax(self.source_geometry, self.geometry)
            self.rot = rotator(self.source_geometry, self.geometry)
            self.source_digest = self.source_array.attrs["content_digest"]

    def __dask_tokenize__(self):
        return ("mmdl.convert.Conversion", str(root_dir(self.root)), self.release, int(self.seed),
                self.component, self.frequency, self.stokes, self.source, self.target, self.method,
                tuple(self.options.record().items()), self.source_digest)

    def alm(self) -> tuple[np.ndarray, int, int]:
        """(alm, lmax, spin) of the source (harmonic route) in the target frame, from the cache."""
        return cached_alm(self.root, self.release, self.seed, self.component, self.source, self.stokes,
                          self.frequency, self.lmax, self.geometry.coordsys)

    def rows(self, a: int, b: int, alm_info=None) -> np.ndarray:
        """Target rows [a, b) (CAR, (b - a, nx)) or pixels [a, b) in the target ordering (HEALPix),
        float32; ``alm_info`` is ``alm()`` (one dask task shared by a lazy map's blocks,
        ``mmdl.readers.converted``), computed here if not given. A NEST block is computed on the
        RING range its pixels span."""
        if self.target == "healpix" and self.geometry.ordering == "NEST":
            ring = hp.nest2ring(self.geometry.nside, np.arange(a, b))
            p0, p1 = int(ring.min()), int(ring.max()) + 1
            return self.ring_rows(p0, p1, alm_info)[ring - p0]
        return self.ring_rows(a, b, alm_info)

    def ring_rows(self, a: int, b: int, alm_info=None) -> np.ndarray:
        """Like ``rows``, but HEALPix pixels [a, b) in RING order whatever the target's ordering."""
        tgeom = self.geometry
        if self.method == "sum":
            total = self.parts[0].ring_rows(a, b)
            for part in self.parts[1:]:
                total = total + part.ring_rows(a, b)
            return total
        if self.method == "harmonic":
            alm, lmax, spin = alm_info if alm_info is not None else self.alm()
            index = {"Q": 0, "U": 1}.get(self.stokes, 0) if spin else 0
            if self.target == "healpix":
                maps = synthesize_healpix_block(alm, lmax, tgeom.nside, a, b, spin)
            else:
                maps = synthesize_car_rows(alm, lmax, tgeom.shape, tgeom.wcs, a, b, spin)
            return maps[index].astype(np.float32)
        if self.rot is not None:  # a rotated pixel assignment reads the whole source: done once
            return self._once("_whole", lambda: self._pixel_rows(0, tgeom.shape[0]))[a:b]
        return self._pixel_rows(a, b)

    def _pixel_rows(self, a: int, b: int) -> np.ndarray:
        tgeom, sgeom = self.geometry, self.source_geometry
        if self.target == "healpix":
            out = car_to_healpix_pixels(self._source_rows, sgeom, tgeom.nside, a, b, self.rot)
        else:
            out = healpix_to_car_pixels(self._source_rows, sgeom.nside, tgeom, a, b, self.rot)
        return out.astype(np.float32)

    def _source_rows(self, a: int, b: int) -> np.ndarray:
        """Source CAR rows, or source HEALPix pixels in RING order, [a, b)."""
        if self.source_geometry.ordering == "NEST":
            return self._once("_ring_source",
                              lambda: hp.reorder(np.asarray(self.source_array.values), n2r=True))[a:b]
        return self.source_array[a:b].values

    def _once(self, name: str, compute):
        """``compute()``, kept on this instance under ``name`` (one computation across threads)."""
        with self._lock:
            if name not in self._kept:
                self._kept[name] = compute()
            return self._kept[name]

    def __getstate__(self):
        return {k: v for k, v in self.__dict__.items() if k not in ("_lock", "_kept")}

    def __setstate__(self, state):
        self.__dict__.update(state, _lock=threading.Lock(), _kept={})


def persist(root, release: str, seed: int, target: str, source: str | None = None,
            force: bool = False, options: ConversionOptions | None = None, progress=None) -> Path:
    """Convert every product of a seed into ``target`` and commit it to the store and catalogue;
    ``progress(key, total)`` is called after each map (its product key, the number of maps).

    The group's ``conversion`` attribute (and the manifest's provenance) records the options, the
    band limit and the content digest of every source map. A NEST target is synthesised in RING
    order and reordered, so one map is held in memory whole."""
    release = release or DEFAULT_RELEASE
    options = (options or ConversionOptions()).checked(target)
    view = open_catalog(root)
    rows = view.df[(view.df.release == release) & (view.df.seed == int(seed))]
    have = sorted(set(rows.pixelization))
    if not have:
        raise ValueError(f"seed {seed} of release {release!r} is not in the catalogue")
    source = source or next(p for p in have if p != target)
    comps = list(dict.fromkeys(rows[(rows.pixelization == source) & rows.derived_from.isna()].component))
    first = Conversion(root, release, seed, comps[0], *_first_labels(comps[0]), source=source, target=target,
                       options=options)
    geom = first.geometry
    record = {**options.record(), "lmax": first.lmax, "source_digests": {}}
    writer = GroupWriter(root, release, seed, geom, attrs={"converted_from": source}, components=comps,
                         overwrite=force)
    total = sum(len(component_axis(comp)[1]) or 1 for comp in comps)
    try:
        for comp in comps:
            axis, labels = component_axis(comp)
            for i, label in enumerate(labels or [None]):
                freq = label if axis == "freq" else None
                stokes = label if axis == "stokes" else None
                index = i if axis else None
                conv = Conversion(root, release, seed, comp, freq, stokes, source=source, target=target,
                                  options=options)
                if conv.method != "sum":  # a total is as fresh as its parts, recorded under their keys
                    record["source_digests"][products.product(comp, freq, stokes).key] = conv.source_digest
                ring = _ring_shards(conv, geom)
                if geom.pixelization == "healpix" and geom.ordering == "NEST":
                    whole = np.empty(geom.shape, np.float32)
                    for sl, values in ring:
                        whole[sl] = values
                    ring = [(sl, whole[hp.nest2ring(geom.nside, np.arange(sl.start, sl.stop))])
                            for sl in (s[0] for s in geom.shard_slices())]
                for sl, values in ring:
                    writer.write(comp, values, index=index, rows=sl)
                if progress is not None:
                    progress(products.product(comp, freq, stokes).key, total)
        writer.group.attrs["conversion"] = record
        path = writer.commit()
    except BaseException:
        writer.abort()
        raise
    commit(root, release, seed, target, components=comps,
           provenance={"converted_from": source, "conversion": {k: v for k, v in record.items()
                                                                if k != "source_digests"}})
    return path


def _ring_shards(conv: Conversion, geom: MapGeometry):
    """(slice, values) of every shard of ``conv`` in RING (or CAR row) order; a harmonic map is
    synthesised from the Legendre coefficients of all its rings, computed once
    (:func:`mmdl.geometry.harmonics.healpix_legendre`, :func:`~mmdl.geometry.harmonics.car_legendre`)."""
    slices = [sl[0] for sl in geom.shard_slices()]
    if conv.method == "harmonic":
        alm, lmax, spin = conv.alm()
        row = {"Q": 0, "U": 1}.get(conv.stokes, 0) if spin else 0
        if geom.pixelization == "healpix":
            leg = healpix_legendre(alm, lmax, geom.nside, spin)
            for sl in slices:
                yield sl, legendre_pixels(leg, geom.nside, sl.start, sl.stop)[row].astype(np.float32)
        else:
            leg = car_legendre(alm, lmax, geom.shape, geom.wcs, spin)
            for sl in slices:
                yield sl, legendre_rows(leg, geom.shape, geom.wcs, sl.start, sl.stop)[row].astype(np.float32)
        return
    # source reads in this thread; ducc0 threads use the cores
    with dask.config.set(scheduler="synchronous"):
        for sl in slices:
            yield sl, conv.ring_rows(sl.start, sl.stop)


def _first_labels(component):
    axis, labels = component_axis(component)
    return (labels[0] if axis == "freq" else None, labels[0] if axis == "stokes" else None)
