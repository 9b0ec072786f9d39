"""Zarr v3 stores of realizations: layout, chunking, attributes, staged writes, verification.

Layout (``root`` holds ``store/`` and ``catalog/``)::

    store/<release>/<seed:05d>/car.zarr       one group per (release, seed, pixelization)
    store/<release>/<seed:05d>/healpix.zarr   arrays: kappa, ksz (map); cmb (stokes, map);
                                              tsz, cib, radio, total (freq, map)
    store/_staging/                           groups being written; never visible in the catalogue

A CAR array is (..., dec, ra) with square chunks (1080 px = 9 deg at 0.5') and shards of one chunk
row across the full RA range; a HEALPix (RING) array is (..., pix) with 4^9-pixel chunks and
64-chunk shards. So a full-sky 0.5' group is ~20 shard files per map. Arrays are float32,
blosc-lz4 with byte shuffle (fast; point-source maps, mostly zeros, shrink many-fold), then a
CRC-32C (zarr's ``crc32c`` codec) on every chunk and on every shard index, so any zarr v3 client
checks each chunk it reads. NaN fill and every chunk written; read through :func:`open_group`, a
missing chunk or shard raises :class:`MissingChunkError` instead of reading as fill.
Writes go shard by shard into a staging group; ``commit`` checks every shard against the checksum
taken when it was written, consolidates the metadata and renames the group into place.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import socket
import time
import uuid
import warnings
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import BloscCodec, Crc32cCodec, ShardingCodec
from zarr.storage import LocalStore, WrapperStore

from mmdl import __version__, products

DEFAULT_RELEASE = "mmdl"
PIXELIZATIONS = ("car", "healpix")
STAGING = "_staging"
CAR_CHUNK = 1080
HEALPIX_CHUNK = 4**9
HEALPIX_SHARD_CHUNKS = 64
FRAME = "equatorial (ICRS); RA, Dec in degrees"
WRITER_SUFFIX = ".writer"  # beside a staging group: {"host", "pid", "started"} of its writer
# every chunk: blosc-lz4 then CRC-32C; the shard index gets zarr's default (bytes, crc32c)
CHUNK_COMPRESSORS = (BloscCodec(cname="lz4", clevel=1, shuffle="shuffle"), Crc32cCodec())


def root_dir(root=None) -> Path:
    """The directory holding ``store/`` and ``catalog/`` (default: the current directory)."""
    return Path(root if root is not None else os.environ.get("MMDL_ROOT", ".")).resolve()


def group_path(root, release: str, seed: int, pixelization: str) -> Path:
    check_pixelization(pixelization)
    return root_dir(root) / "store" / release / f"{int(seed):05d}" / f"{pixelization}.zarr"


def check_pixelization(pixelization: str) -> None:
    if pixelization not in PIXELIZATIONS:
        raise ValueError(f"unknown pixelization {pixelization!r}; valid: {', '.join(PIXELIZATIONS)}")


# ----------------------------------------------------------------------------- geometry records

ORDERINGS = ("RING", "NEST")
COORDSYS = {"equatorial": "C", "galactic": "G"}  # FITS COORDSYS letters of the frames a map may be in


@dataclass(frozen=True)
class MapGeometry:
    """A map geometry as stored: CAR (shape + WCS header) or HEALPix (nside, RING or NEST ordering);
    ``coordsys`` is the FITS letter of its frame (C equatorial, G galactic)."""

    pixelization: str
    shape: tuple[int, ...]
    wcs_header: dict | None = None
    nside: int | None = None
    ordering: str = "RING"
    coordsys: str = "C"

    @classmethod
    def car(cls, shape, wcs, coordsys: str = "C") -> MapGeometry:
        header = {k: (v if not isinstance(v, np.generic) else v.item()) for k, v in wcs.to_header().items()}
        if coordsys == "G":
            header.update(CTYPE1="GLON-CAR", CTYPE2="GLAT-CAR")
        return cls("car", (int(shape[-2]), int(shape[-1])), wcs_header=header, coordsys=coordsys)

    @classmethod
    def healpix(cls, nside: int, ordering: str = "RING", coordsys: str = "C") -> MapGeometry:
        nside = int(nside)
        if nside < 1 or nside & (nside - 1):
            raise ValueError(f"HEALPix nside must be a power of two; got {nside}")
        ordering = {"NESTED": "NEST"}.get(str(ordering).upper(), str(ordering).upper())
        if ordering not in ORDERINGS:
            raise ValueError(f"unknown HEALPix ordering {ordering!r}; valid: {', '.join(ORDERINGS)}")
        return cls("healpix", (12 * nside * nside,), nside=nside, ordering=ordering, coordsys=coordsys)

    @property
    def wcs(self):
        if self.wcs_header is None:
            raise ValueError("a HEALPix geometry has no WCS")
        # lazy (astropy, pixell): the catalogue path (`mmdl ls`, open_catalog) imports this module
        from astropy.wcs import WCS  # noqa: PLC0415

        return WCS(self.wcs_header)

    @property
    def dims(self) -> tuple[str, ...]:
        return ("dec", "ra") if self.pixelization == "car" else ("pix",)

    def coords(self) -> dict:
        """xarray coordinates of the map axes: CAR ``dec``, ``ra`` [deg]; none for HEALPix."""
        if self.pixelization != "car":
            return {}
        from mmdl.geometry import col_ra, row_dec  # noqa: PLC0415 - lazy, as WCS above

        return {"dec": ("dec", np.degrees(row_dec(self.shape, self.wcs))),
                "ra": ("ra", np.degrees(col_ra(self.shape, self.wcs)))}

    def resolution_arcmin(self) -> float:
        if self.pixelization == "car":
            return abs(float(self.wcs_header["CDELT2"])) * 60
        return float(np.degrees(np.sqrt(4 * np.pi / self.shape[0])) * 60)

    def chunks(self) -> tuple[int, ...]:
        if self.pixelization == "car":
            c = min(CAR_CHUNK, self.shape[0])
            return (c, min(c, self.shape[1]))
        return (min(HEALPIX_CHUNK, self.shape[0]),)

    def shards(self) -> tuple[int, ...]:
        """Shard shape: whole chunk rows across RA (CAR), 64 chunks of consecutive pixels (HEALPix)."""
        ch = self.chunks()
        if self.pixelization == "car":
            return (ch[0], -(-self.shape[1] // ch[1]) * ch[1])
        return (min(HEALPIX_SHARD_CHUNKS, -(-self.shape[0] // ch[0])) * ch[0],)

    def shard_slices(self) -> list[tuple[slice, ...]]:
        """The map-axis slices of every shard, in order (the units a writer must fill whole)."""
        sh = self.shards()
        n = self.shape[0]
        return [(slice(i, min(i + sh[0], n)),) + ((slice(None),) if self.pixelization == "car" else ())
                for i in range(0, n, sh[0])]

    def attrs(self) -> dict:
        """The ``geometry`` attribute; ``coordsys`` is written only for a galactic map (absent: C)."""
        frame = {"coordsys": self.coordsys} if self.coordsys != "C" else {}
        if self.pixelization == "car":
            return {"pixelization": "car", "shape": list(self.shape), "wcs": self.wcs_header,
                    "resolution_arcmin": self.resolution_arcmin(), **frame}
        level = int(np.log2(self.nside))
        scheme = "ring" if self.ordering == "RING" else "nested"
        return {
            "pixelization": "healpix", "nside": self.nside, "ordering": self.ordering, "npix": self.shape[0],
            "resolution_arcmin": self.resolution_arcmin(), **frame,
            # zarr dggs convention (full domain: no coordinate), CF grid mapping, FITS keys
            "dggs": {"name": "healpix", "refinement_level": level, "indexing_scheme": scheme,
                     "spatial_dimension": "pix"},
            "grid_mapping": {"grid_mapping_name": "healpix", "refinement_level": level,
                             "indexing_scheme": scheme},
            "fits": {"PIXTYPE": "HEALPIX", "ORDERING": "RING" if self.ordering == "RING" else "NESTED",
                     "NSIDE": self.nside, "INDXSCHM": "IMPLICIT", "OBJECT": "FULLSKY",
                     "COORDSYS": self.coordsys},
        }

    @classmethod
    def from_attrs(cls, attrs: dict) -> MapGeometry:
        coordsys = attrs.get("coordsys", "C")
        if attrs["pixelization"] == "car":
            return cls("car", tuple(attrs["shape"]), wcs_header=dict(attrs["wcs"]), coordsys=coordsys)
        return cls.healpix(attrs["nside"], attrs.get("ordering", "RING"), coordsys)


def component_axis(component: str) -> tuple[str | None, list]:
    """('freq', [GHz...]), ('stokes', ['T','Q','U']) or (None, []) for a component's leading axis."""
    spec = products.component(component)
    if spec.frequency_axis:
        return "freq", list(products.FREQUENCIES_GHZ)
    if spec.stokes:
        return "stokes", list(spec.stokes)
    return None, []


def shard_checksum(block: np.ndarray) -> str:
    """CRC-32 (hex) of a shard's float32 bytes in C order: detects damaged or swapped shard data."""
    data = np.ascontiguousarray(block, dtype=np.float32)
    return f"{zlib.crc32(memoryview(data).cast('B')):08x}"


def _shard_key(index: int | None, rows: slice) -> str:
    return f"{'-' if index is None else index}:{rows.start}"


# ----------------------------------------------------------------------------- writing

class GroupWriter:
    """Write one (release, seed, pixelization) group through staging.

    ``write(component, data, index=None, rows=None)`` takes whole shards (``rows`` a slice of the
    first map axis aligned to the shard shape, default the full map) and records their CRC-32;
    ``commit()`` verifies every shard, consolidates, renames into place and returns the final path.
    """

    def __init__(self, root, release: str, seed: int, geometry: MapGeometry, attrs: dict | None = None,
                 components=None, overwrite: bool = False):
        self.root, self.release, self.seed, self.geometry = root_dir(root), release, int(seed), geometry
        self.final = group_path(root, release, seed, geometry.pixelization)
        if self.final.exists() and not overwrite:
            raise FileExistsError(f"{self.final} is already committed; pass overwrite=True (--force) to "
                                  "replace it")
        staging = self.root / "store" / STAGING
        staging.mkdir(parents=True, exist_ok=True)
        self.path = (staging
                     / f"{release}-{self.seed:05d}-{geometry.pixelization}-{uuid.uuid4().hex[:12]}.zarr")
        self._writer_record = _write_writer_record(self.path)
        self.components = list(components or products.COMPONENTS)
        self.checksums: dict[str, dict[str, str]] = {c: {} for c in self.components}
        self.group = zarr.open_group(str(self.path), mode="w", zarr_format=3)
        self.group.attrs.update({
            "mmdl_version": __version__, "release": release, "seed": self.seed,
            "geometry": geometry.attrs(), "frame": FRAME, **(attrs or {}),
        })
        self._coordinates()
        for comp in self.components:
            self._create(comp)

    def _coordinates(self) -> None:
        for name, (_, values) in self.geometry.coords().items():
            a = self.group.create_array(name, shape=values.shape, dtype="float64", dimension_names=(name,))
            a[:] = values
            a.attrs["units"] = "deg"
        f = self.group.create_array("freq", shape=(len(products.FREQUENCIES_GHZ),), dtype="int32",
                                    dimension_names=("freq",))
        f[:] = products.FREQUENCIES_GHZ
        f.attrs["units"] = "GHz"

    def _create(self, component: str) -> None:
        g = self.geometry
        axis, labels = component_axis(component)
        lead = (len(labels),) if axis else ()
        spec = products.component(component)
        arr = self.group.create_array(
            component, shape=lead + g.shape, chunks=(1,) * len(lead) + g.chunks(),
            shards=(1,) * len(lead) + g.shards(), dtype="float32", fill_value=np.nan,
            dimension_names=((axis,) if axis else ()) + g.dims, config={"write_empty_chunks": True},
            compressors=CHUNK_COMPRESSORS,
        )
        arr.attrs.update({"units": spec.units, "long_name": spec.description, "component": component,
                          "stokes": labels if axis == "stokes" else None})

    def write(self, component: str, data, index: int | None = None, rows: slice | None = None) -> None:
        """Write whole shards of one map (``index`` along its freq/stokes axis) and record their
        checksums."""
        if component not in self.checksums:
            raise ValueError(f"component {component!r} is not part of this group "
                             f"({', '.join(self.components)})")
        g = self.geometry
        rows = rows or slice(0, g.shape[0])
        sh = g.shards()[0]
        if rows.start % sh or not (rows.stop % sh == 0 or rows.stop == g.shape[0]):
            raise ValueError(f"rows {rows.start}:{rows.stop} are not aligned to {sh}-row shards")
        data = np.asarray(data, dtype=np.float32)
        want = (rows.stop - rows.start,) + g.shape[1:]
        if data.shape != want:
            raise ValueError(f"{component}: data of shape {data.shape} for rows {rows.start}:{rows.stop}; "
                             f"need {want}")
        if not np.isfinite(data).all():
            raise ValueError(f"{component}: data holds NaN or infinite values")
        axis, labels = component_axis(component)
        if (axis is None) != (index is None) or (axis and not 0 <= index < len(labels)):
            raise ValueError(f"{component}: index must be "
                             f"{'None' if axis is None else f'0..{len(labels) - 1}'}; got {index}")
        arr = self.group[component]
        sel = ((index,) if axis else ()) + (rows,)
        for r0 in range(rows.start, rows.stop, sh):
            r1 = min(r0 + sh, g.shape[0])
            block = data[r0 - rows.start:r1 - rows.start]
            arr[sel[:-1] + (slice(r0, r1),)] = block
            self.checksums[component][_shard_key(index, slice(r0, r1))] = shard_checksum(block)

    def commit(self) -> Path:
        """Verify every shard, consolidate the metadata, move the group into place."""
        for comp in self.components:
            self.group[comp].attrs["shard_crc32"] = self.checksums[comp]
        verify_group(self.path, self.components)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            zarr.consolidate_metadata(str(self.path))
        self.final.parent.mkdir(parents=True, exist_ok=True)
        if self.final.exists():
            trash = self.root / "store" / STAGING / f"trash-{uuid.uuid4().hex[:12]}"
            os.replace(self.final, trash)
            shutil.rmtree(trash, ignore_errors=True)
        os.replace(self.path, self.final)
        self._writer_record.unlink(missing_ok=True)
        return self.final

    def abort(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)
        self._writer_record.unlink(missing_ok=True)


def _write_writer_record(path: Path) -> Path:
    """Record who writes the staging group ``path`` (host, pid), before it exists, for ``clean``."""
    record = path.with_name(path.name + WRITER_SUFFIX)
    record.write_text(json.dumps({"host": socket.gethostname(), "pid": os.getpid(),
                                  "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}))
    return record


# ----------------------------------------------------------------------------- reading, checking

class MissingChunkError(OSError):
    """A chunk or shard of an array's grid is not in the store (deleted, or a write that never ended)."""


_CHUNK_KEY = re.compile(r"(^|/)c(/\d+)+$")  # zarr v3 default chunk keys: <array>/c/<i>/<j>


class StrictStore(WrapperStore):
    """A read store in which every chunk key must exist: a missing chunk or shard raises
    :class:`MissingChunkError` instead of reading as the fill value (zarr 3.1 has no such switch)."""

    async def get(self, key, prototype, byte_range=None):
        buf = await self._store.get(key, prototype, byte_range)
        if buf is None and _CHUNK_KEY.search(key):
            raise MissingChunkError(f"{self._store}: chunk or shard {key} is missing")
        return buf

    async def get_partial_values(self, prototype, key_ranges):
        key_ranges = list(key_ranges)
        bufs = await self._store.get_partial_values(prototype, key_ranges)
        for (key, _), buf in zip(key_ranges, bufs):
            if buf is None and _CHUNK_KEY.search(key):
                raise MissingChunkError(f"{self._store}: chunk or shard {key} is missing")
        return bufs


def strict_store(path) -> StrictStore:
    """The read-only store of a group or array at ``path`` in which missing chunks raise."""
    return StrictStore(LocalStore(str(path), read_only=True))


def open_group(path) -> zarr.Group:
    """A committed group, read-only, through :func:`strict_store`."""
    return zarr.open_group(strict_store(path), mode="r")


def has_checksums(arr: zarr.Array) -> bool:
    """Whether ``arr`` carries CRC-32C on its chunks and shard indices (groups written by mmdl
    before the checksummed codecs have neither; they read as before, unchecked)."""
    codec = arr.metadata.codecs[0] if arr.metadata.codecs else None
    if not isinstance(codec, ShardingCodec):
        return any(isinstance(c, Crc32cCodec) for c in arr.metadata.codecs)
    return (any(isinstance(c, Crc32cCodec) for c in codec.codecs)
            and any(isinstance(c, Crc32cCodec) for c in codec.index_codecs))


def digest_of_checksums(shard_crc32: dict, index: int | None = None) -> str:
    """sha256 (hex, 16 digits) of one map's recorded shard checksums (``shard_crc32`` of its array,
    map ``index`` along freq/stokes): changes whenever the map's data changes; the key of caches
    derived from it."""
    prefix = f"{'-' if index is None else index}:"
    sums = sorted((k, v) for k, v in shard_crc32.items() if k.startswith(prefix))
    if not sums:
        raise ValueError(f"no shard checksums recorded for map {index}")
    return hashlib.sha256(json.dumps(sums).encode()).hexdigest()[:16]


def content_digest(path, component: str, index: int | None = None) -> str:
    """:func:`digest_of_checksums` of one map of the committed group at ``path``."""
    arr = zarr.open_group(str(path), mode="r")[component]
    return digest_of_checksums(arr.attrs.get("shard_crc32", {}), index)


def check_group(path, components=None) -> list[str]:
    """Every problem of a committed group: shards never written, missing, unreadable (a CRC-32C or
    decoding failure) or not matching the checksum recorded when they were written. Empty: sound."""
    try:
        group = open_group(path)
        geom = MapGeometry.from_attrs(group.attrs["geometry"])
    except Exception as err:  # noqa: BLE001 -- any failure to open is the finding
        return [f"{path}: cannot be opened: {err}"]
    problems = []
    stored = (*products.COMPONENTS, *products.OPTIONAL)
    for comp in components or [k for k in group.array_keys() if k in stored]:
        arr = group[comp]
        sums = arr.attrs.get("shard_crc32", {})
        axis, labels = component_axis(comp)
        for index in (range(len(labels)) if axis else [None]):
            for sl in geom.shard_slices():
                key = _shard_key(index, sl[0])
                where = f"{path}: {comp} shard {key}"
                if key not in sums:
                    problems.append(f"{where} was never written")
                    continue
                try:
                    block = arr[((index,) if axis else ()) + sl]
                except MissingChunkError:
                    problems.append(f"{where} is missing")
                    continue
                except Exception as err:  # noqa: BLE001 -- a damaged shard fails to decode in many ways
                    problems.append(f"{where} cannot be read (corrupted): {err}")
                    continue
                if shard_checksum(block) != sums[key]:
                    problems.append(f"{where} does not match its checksum (corrupted)")
    return problems


def verify_group(path, components=None) -> None:
    """Check that every shard of every array is present and matches its recorded checksum.

    Raises ``ValueError`` listing every missing or corrupted shard.
    """
    problems = check_group(path, components)
    if problems:
        raise ValueError("\n".join(problems))


def clean_staging(root=None) -> list[Path]:
    """Remove groups left in ``store/_staging`` by writers that died; returns what was removed.

    Only call when no writer is active on this root (the job runner holds per-seed leases for that).
    """
    staging = root_dir(root) / "store" / STAGING
    removed = []
    if staging.is_dir():
        for p in staging.iterdir():
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def clean_seed_staging(root, release: str, seed: int, pixelization: str = "car") -> list[Path]:
    """Remove the staging groups of one (release, seed, pixelization) left by writers that died,
    and interrupted replacements (``trash-*``). Safe beside other writers of *other* seeds; call it
    while holding the seed's lease (``mmdl.pipeline.lease``)."""
    staging = root_dir(root) / "store" / STAGING
    removed = []
    if staging.is_dir():
        prefix = f"{release}-{int(seed):05d}-{pixelization}-"
        for p in staging.iterdir():
            if ((p.name.startswith(prefix) and p.name.endswith((".zarr", ".zarr" + WRITER_SUFFIX)))
                    or p.name.startswith("trash-")):
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
                removed.append(p)
    return removed


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def writer_alive(record: Path) -> bool | None:
    """True/False: the writer named in a ``.writer`` record runs / has died on this host; None: it
    ran on another host (cannot be checked from here)."""
    try:
        who = json.loads(record.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    if who.get("host") != socket.gethostname():
        return None
    return _process_alive(int(who["pid"]))


def clean(root=None, everything: bool = False) -> tuple[list[Path], list[str]]:
    """Remove what killed writers left in ``store/_staging``: staging groups whose writer (its
    ``.writer`` record) no longer runs on this host, groups without a record (staged by mmdl before
    records existed), interrupted replacements (``trash-*``), and temporary alm caches
    (``alm/.*.tmp``) of dead processes. ``everything``: also what writers on other hosts staged
    (only when none runs). Returns (removed paths, what was kept and why)."""
    root = root_dir(root)
    staging = root / "store" / STAGING
    removed, kept = [], []

    def remove(p: Path) -> None:
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
        removed.append(p)

    for p in sorted(staging.iterdir()) if staging.is_dir() else []:
        if p.name.startswith("trash-"):
            remove(p)
            continue
        group = p if p.name.endswith(".zarr") else p.with_name(p.name.removesuffix(WRITER_SUFFIX))
        record = group.with_name(group.name + WRITER_SUFFIX)
        if p == record and group.exists():
            continue  # judged with its group
        alive = writer_alive(record) if record.exists() else False
        if alive and not everything:
            kept.append(f"{group}: its writer is running")
        elif alive is None and not everything:
            kept.append(f"{group}: written from another host ({json.loads(record.read_text())['host']}); "
                        "pass everything=True (--all) once no writer runs")
        else:
            for q in (group, record):
                if q.exists():
                    remove(q)
    for tmp in sorted((root / "store").glob("*/*/alm/.*.tmp")):
        pid = tmp.name.rsplit(".", 2)[-2]
        if everything or not (pid.isdigit() and _process_alive(int(pid))):
            remove(tmp)
    return removed, kept
