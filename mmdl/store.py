"""Zarr v3 stores of realizations: layout, chunking, codecs, attributes, staged writes, verification.

Layout (``root`` holds ``store/`` and ``catalog/``)::

    store/<release>/<seed:05d>/car.zarr       one group per (release, seed, pixelization)
    store/<release>/<seed:05d>/healpix.zarr   arrays: kappa, ksz (map); cmb (stokes, map);
                                              tsz, cib, radio, total (freq, map)
    store/_staging/                           groups being written; never visible in the catalogue

A CAR array is (..., dec, ra) with square chunks (1080 px = 9 deg at 0.5') and shards of one chunk
row across the full RA range; a HEALPix (RING) array is (..., pix) with 4^9-pixel chunks and
64-chunk shards. So a full-sky 0.5' group is ~20 shard files per map. Arrays are float32; the
codec follows the kind of map (:func:`default_codec`): point-source maps (mostly zeros) blosc-lz4
without shuffle, smooth fields uncompressed (lz4 saves them only 5-19 %); then a CRC-32C (zarr's
``crc32c`` codec) on every chunk and on every shard index, so any zarr v3 client checks each
chunk it reads. NaN fill and every chunk written; read through :func:`open_group`, a missing
chunk or shard raises :class:`MissingChunkError` instead of reading as fill.

Writes go shard by shard into a staging group: :class:`GroupWriter` writes each shard file once
(:class:`ShardEncoder`: byte-identical to zarr's sharding codec, chunks in threads, the shard never
whole in memory); a background thread reads it straight back and checks every chunk against the
CRC-32C of the bytes encoded (no decode), and records the shard's digest (``shard_crc32c``,
:func:`_digest`); ``commit`` checks every shard is there, fsyncs them, consolidates the metadata
and renames the group into place. Groups written before (``shard_crc32``: CRC-32 of the
decoded data) read and verify as before.
"""

from __future__ import annotations

import asyncio
import ctypes
import errno
import hashlib
import json
import mmap
import os
import re
import shutil
import socket
import threading
import time
import uuid
import warnings
import zlib
from concurrent.futures import Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

import crc32c
import numpy as np
import zarr
from numcodecs.blosc import Blosc
from zarr.codecs import BloscCodec, BytesCodec, Crc32cCodec, ShardingCodec
from zarr.registry import register_codec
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
# the chunk compressors of each codec choice, before the CRC-32C every chunk gets; the shard index
# gets zarr's default (bytes, crc32c). lz4 without shuffle: a sparse map's zeros compress best
# unshuffled (0.12 of raw against 0.23 with shuffle, 2.8x less CPU); smooth fields stay raw
CODECS = {
    "none": (),
    "lz4": (BloscCodec(cname="lz4", clevel=1, shuffle="noshuffle"),),
    "zstd": (BloscCodec(cname="zstd", clevel=1, shuffle="noshuffle"),),
    "lz4-shuffle": (BloscCodec(cname="lz4", clevel=1, shuffle="shuffle"),),  # the writer's before
}
WRITE_THREADS = min(4, os.cpu_count() or 1)
PENDING_SHARDS = 2  # shard files written but not yet read back and checked


def default_codec(component: str) -> str:
    """The codec of a component's maps: ``lz4`` for point-source maps (``products.SOURCE_MAPS``
    and their base fields, ``products.BASE``), ``none`` (CRC-32C only) for the smooth and summed
    fields."""
    kind = products.BASE[component].base_of if component in products.BASE else component
    return "lz4" if kind in products.SOURCE_MAPS else "none"


def chunk_compressors(codec: str) -> tuple:
    """zarr ``compressors`` of a codec choice (see ``CODECS``): its compressor, then CRC-32C."""
    if codec not in CODECS:
        raise ValueError(f"unknown codec {codec!r}; valid: {', '.join(CODECS)}")
    return (*CODECS[codec], Crc32cCodec())


class FastCrc32cCodec(Crc32cCodec):
    """zarr's ``crc32c`` codec (same metadata, same bytes) computed by the ``crc32c`` package,
    which is 2-3x faster than google-crc32c here and releases the GIL; a large chunk's check runs
    in a worker thread beside the others' reads and decodes. mmdl makes it zarr's ``crc32c``."""

    def _decode_sync(self, chunk_bytes, chunk_spec):
        data = chunk_bytes.as_numpy_array()
        inner = data[:-4]
        stored = bytes(data[-4:])
        computed = crc32c.crc32c(inner).to_bytes(4, "little")
        if computed != stored:
            raise ValueError(f"Stored and computed checksum do not match. Stored: {stored!r}. "
                             f"Computed: {computed!r}.")
        return chunk_spec.prototype.buffer.from_array_like(inner)

    async def _decode_single(self, chunk_bytes, chunk_spec):
        if len(chunk_bytes) < 1 << 20:
            return self._decode_sync(chunk_bytes, chunk_spec)
        return await asyncio.to_thread(self._decode_sync, chunk_bytes, chunk_spec)

    def _encode_sync(self, chunk_bytes, chunk_spec):
        data = chunk_bytes.as_numpy_array()
        crc = np.frombuffer(crc32c.crc32c(data).to_bytes(4, "little"), np.uint8)
        return chunk_spec.prototype.buffer.from_array_like(np.concatenate([data, crc]))


register_codec("crc32c", FastCrc32cCodec)
zarr.config.set({"codecs.crc32c": f"{FastCrc32cCodec.__module__}.{FastCrc32cCodec.__qualname__}"})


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
    """CRC-32 (hex) of a shard's float32 bytes in C order: what groups written before
    ``shard_crc32c`` recorded (``shard_crc32``); :func:`check_group` checks their decoded shards."""
    data = np.ascontiguousarray(block, dtype=np.float32)
    return f"{zlib.crc32(memoryview(data).cast('B')):08x}"


def recorded_checksums(attrs) -> dict[str, str]:
    """An array's recorded shard checksums: ``shard_crc32c`` (CRC-32C of each shard file, this
    writer) or ``shard_crc32`` (CRC-32 of each shard's data, groups written before)."""
    return dict(attrs.get("shard_crc32c") or attrs.get("shard_crc32") or {})


def _shard_key(index: int | None, rows: slice) -> str:
    return f"{'-' if index is None else index}:{rows.start}"


def _shard_file(path: Path, component: str, index: int | None, row0: int, geometry: MapGeometry) -> Path:
    """The file of the shard starting at map row (CAR) or pixel (HEALPix) ``row0``."""
    coords = (() if index is None else (index,)) + (row0 // geometry.shards()[0],)
    coords += (0,) if geometry.pixelization == "car" else ()
    return path / component / "c" / "/".join(map(str, coords))


# ----------------------------------------------------------------------------- writing

_EMPTY = 2**64 - 1  # the sharding index's marker of a chunk not in the shard
_SHUFFLE = {"noshuffle": 0, "shuffle": 1, "bitshuffle": 2}


class ShardEncoder:
    """Writes one shard of a sharded float32 array as zarr's sharding codec would, byte for byte:
    the inner chunks in order, each (NaN-padded at the array's edge) through the array's codecs
    (bytes, optional blosc, crc32c), then the index of (offset, nbytes) uint64 pairs and its CRC-32C.
    Chunks are encoded in the threads of ``pool``; a chunk holding NaN or infinities raises."""

    def __init__(self, arr: zarr.Array):
        shard = arr.metadata.codecs[0] if arr.metadata.codecs else None
        if not isinstance(shard, ShardingCodec) or shard.index_location.value != "end":
            raise ValueError(f"{arr.path}: not an array with shards indexed at the end")
        inner, index = shard.codecs, shard.index_codecs
        if not (isinstance(inner[0], BytesCodec) and isinstance(inner[-1], Crc32cCodec)
                and all(isinstance(c, BloscCodec) for c in inner[1:-1])):
            raise ValueError(f"{arr.path}: chunk codecs are not (bytes, [blosc], crc32c): {inner}")
        if not (len(index) == 2 and isinstance(index[0], BytesCodec) and isinstance(index[1], Crc32cCodec)):
            raise ValueError(f"{arr.path}: shard index codecs are not (bytes, crc32c): {index}")
        if any(getattr(c.endian, "value", "little") != "little" for c in (inner[0], index[0])):
            raise ValueError(f"{arr.path}: not little-endian")
        if arr.dtype != np.float32:
            raise ValueError(f"{arr.path}: dtype {arr.dtype}, not float32")
        self.shape, self.chunks, self.shards = arr.shape, arr.chunks, arr.shards
        self.per_shard = tuple(s // c for s, c in zip(self.shards, self.chunks))
        if sum(k > 1 for k in self.per_shard) > 1:  # then zarr's Morton order is not C order
            raise ValueError(f"{arr.path}: shards more than one chunk wide along two axes")
        blosc = [c for c in shard.codecs if isinstance(c, BloscCodec)]
        self.blosc = None if not blosc else Blosc(
            cname=blosc[0].cname.value, clevel=blosc[0].clevel, shuffle=_SHUFFLE[blosc[0].shuffle.value],
            blocksize=blosc[0].blocksize, typesize=blosc[0].typesize)
        self.chunk_nbytes = int(np.prod(self.chunks)) * 4
        self._local = threading.local()  # each encoding thread's scratch chunk

    def _regions(self, coords):
        """(index position, source slices in the shard's block, destination slices in the chunk)
        of every chunk of shard ``coords`` that lies in the array."""
        out = []
        for pos, local in enumerate(np.ndindex(*self.per_shard)):
            src, dst = [], []
            for axis, (sc, lc) in enumerate(zip(coords, local)):
                start = lc * self.chunks[axis]
                stop = min(start + self.chunks[axis], self.shape[axis] - sc * self.shards[axis])
                if stop <= start:
                    break
                src.append(slice(start, stop))
                dst.append(slice(0, stop - start))
            else:
                out.append((pos, tuple(src), tuple(dst)))
        return out

    def _fill(self, chunk: np.ndarray, block: np.ndarray, src, dst) -> None:
        part = block[src]
        if part.shape != chunk.shape:
            chunk.fill(np.nan)
        chunk[dst] = part
        if not np.isfinite(chunk[dst]).all():
            raise ValueError("data holds NaN or infinite values")

    def write(self, path: Path, coords: tuple[int, ...], block: np.ndarray,
              pool: ThreadPoolExecutor) -> _Written:
        """Write the shard at shard-grid ``coords`` holding ``block`` (the array's values inside
        it) to ``path``: uncompressed chunks each copied into a thread's scratch buffer, checked,
        checksummed and written at their place (``pwrite``), so the shard is never whole in memory;
        compressed ones encoded in threads, then written in order. Checked by :func:`_settle`."""
        regions = self._regions(coords)
        n = len(regions)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            if self.blosc is None:
                size = self.chunk_nbytes + 4

                def put(i):
                    buf = getattr(self._local, "buf", None)
                    if buf is None:
                        buf = self._local.buf = np.empty(size, np.uint8)
                    self._fill(buf[:-4].view("<f4").reshape(self.chunks), block, *regions[i][1:])
                    crc = crc32c.crc32c(buf[:-4])
                    buf[-4:] = np.frombuffer(crc.to_bytes(4, "little"), np.uint8)
                    _pwrite_all(fd, buf, i * size)
                    return crc

                futures = [pool.submit(put, i) for i in range(n)]
                wait(futures)  # every pwrite done before fd closes, even when one chunk fails
                crcs = [f.result() for f in futures]
                sizes = [size] * n
            else:
                def encode_chunk(i):
                    chunk = np.empty(self.chunks, "<f4")
                    self._fill(chunk, block, *regions[i][1:])
                    data = self.blosc.encode(chunk)
                    return data, crc32c.crc32c(data)

                parts = list(pool.map(encode_chunk, range(n)))
                crcs = [crc for _, crc in parts]
                sizes = [len(data) + 4 for data, _ in parts]
                at = 0
                for data, crc in parts:
                    _pwrite_all(fd, data + crc.to_bytes(4, "little"), at)
                    at += len(data) + 4
            offsets = [0, *np.cumsum(sizes)[:-1].tolist()]
            index = np.full((int(np.prod(self.per_shard)), 2), _EMPTY, "<u8")
            for (pos, _, _), off, nbytes in zip(regions, offsets, sizes):
                index[pos] = (off, nbytes)
            tail = index.tobytes()
            tail += crc32c.crc32c(tail).to_bytes(4, "little")
            _pwrite_all(fd, tail, sum(sizes))
        finally:
            os.close(fd)
        return _Written(path, offsets, sizes, crcs, tail)


def _fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_metadata(group: Path) -> None:
    """fsync a group's metadata files and every directory in it (the shard files are done already),
    so that the rename that makes it visible cannot outlive its contents."""
    for entry in [group, *group.rglob("*")]:
        if entry.is_dir() or entry.name == "zarr.json":
            _fsync_path(entry)


_RENAME_EXCHANGE = 2  # linux/fs.h


def _exchange(new: Path, old: Path) -> bool:
    """Swap two directories in one step (Linux ``renameat2(RENAME_EXCHANGE)``), so a reader sees the
    old group or the new one, never none. False where the call is not available."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd = -100
    if renameat2(at_fdcwd, os.fsencode(new), at_fdcwd, os.fsencode(old), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL):  # kernel or file system without it
        return False
    raise OSError(err, f"cannot swap {new} and {old}: {os.strerror(err)}")


def _pwrite_all(fd: int, data, offset: int) -> None:
    view = memoryview(data).cast("B")
    while len(view):
        done = os.pwrite(fd, view, offset)
        view, offset = view[done:], offset + done


@dataclass(frozen=True)
class _Written:
    """A shard file as written: its chunks' offsets, sizes (with their CRC-32C) and CRC-32C, in
    file order, and its index with the index's CRC-32C (``tail``)."""

    path: Path
    offsets: list[int]
    sizes: list[int]
    crcs: list[int]
    tail: bytes

    @property
    def size(self) -> int:
        return sum(self.sizes) + len(self.tail)

    def digest(self) -> str:
        return _digest(b"".join(c.to_bytes(4, "little") for c in self.crcs), self.tail)


def _digest(chunk_crcs: bytes, tail: bytes) -> str:
    """The shard checksum recorded in ``shard_crc32c``: CRC-32C (hex) of the shard's chunk
    CRC-32Cs (as stored after each chunk, in file order) followed by its index and the index's
    CRC-32C. With every chunk's data matching its CRC-32C it covers every byte of the file."""
    return f"{crc32c.crc32c(chunk_crcs + tail):08x}"


def _settle(written: _Written) -> tuple[str, int]:
    """Read a shard file written by :meth:`ShardEncoder.write` straight back (memory mapped: the
    page cache, no copy) and check every chunk against the CRC-32C of the bytes encoded for it;
    returns (digest, size). ``ValueError`` if anything differs. (``commit`` fsyncs the files.)"""
    fd = os.open(written.path, os.O_RDONLY)
    try:
        size = os.fstat(fd).st_size
        if size != written.size:
            raise ValueError(f"{written.path}: {size} bytes on disk, {written.size} written")
        flags = mmap.MAP_SHARED | getattr(mmap, "MAP_POPULATE", 0)
        with mmap.mmap(fd, size, flags=flags, prot=mmap.PROT_READ) as mm:
            view = memoryview(mm)
            try:
                ok = bytes(view[size - len(written.tail):]) == written.tail
                for off, nbytes, crc in zip(written.offsets, written.sizes, written.crcs):
                    ok = ok and crc32c.crc32c(view[off:off + nbytes - 4]) == crc
                    ok = ok and bytes(view[off + nbytes - 4:off + nbytes]) == crc.to_bytes(4, "little")
            finally:
                view.release()
    finally:
        os.close(fd)
    if not ok:
        raise ValueError(f"{written.path}: the shard file read back does not match the bytes encoded")
    return written.digest(), size


def shard_file_digest(file: Path, n_chunks: int) -> str:
    """:func:`_digest` of a shard file of ``n_chunks`` index entries, after checking every chunk
    and the index against their CRC-32C (``ValueError`` naming the first that fails). The file is
    memory mapped, not read into memory (``check_group`` runs several at once)."""
    data = np.memmap(file, np.uint8, mode="r")
    tail = data[len(data) - 16 * n_chunks - 4:]
    if len(tail) != 16 * n_chunks + 4 or crc32c.crc32c(tail[:-4]) != int.from_bytes(tail[-4:], "little"):
        raise ValueError("the shard index does not match its CRC-32C")
    index = tail[:-4].view("<u8").reshape(n_chunks, 2)
    crcs = []
    for off, nbytes in sorted((int(o), int(b)) for o, b in index if o != _EMPTY):
        chunk = data[off:off + nbytes]
        if len(chunk) != nbytes or crc32c.crc32c(chunk[:-4]) != int.from_bytes(chunk[-4:], "little"):
            raise ValueError(f"the chunk at byte {off} does not match its CRC-32C")
        crcs.append(bytes(chunk[-4:]))
    return _digest(b"".join(crcs), bytes(tail))


class GroupWriter:
    """Write one (release, seed, pixelization) group through staging.

    ``write(component, data, index=None, rows=None)`` takes whole shards (``rows`` a slice of the
    first map axis aligned to the shard shape, default the full map) and writes each shard file
    once (:class:`ShardEncoder`, chunks in threads); a background thread reads it back, checks it
    against the CRC-32C of the bytes encoded and records its digest (``shard_crc32c``).
    ``commit()`` waits for them, checks every shard is there with its size, fsyncs them,
    consolidates, renames into place and returns the final path; ``abort()`` drops the staging
    group.

    ``codecs`` maps a component to a codec of ``CODECS`` (default :func:`default_codec`).
    """

    def __init__(self, root, release: str, seed: int, geometry: MapGeometry, attrs: dict | None = None,
                 components=None, overwrite: bool = False, codecs: dict[str, str] | None = None):
        self.root, self.release, self.seed, self.geometry = root_dir(root), release, int(seed), geometry
        self.final = group_path(root, release, seed, geometry.pixelization)
        if self.final.exists() and not overwrite:
            raise FileExistsError(f"{self.final} is already committed; pass overwrite=True (--force) to "
                                  "replace it")
        self.components = list(components or products.COMPONENTS)
        unknown = set(codecs or {}) - set(self.components)
        if unknown:
            raise ValueError(f"codecs given for components not in this group: {', '.join(sorted(unknown))}")
        self.codecs = {c: (codecs or {}).get(c, default_codec(c)) for c in self.components}
        for codec in self.codecs.values():
            chunk_compressors(codec)  # an unknown codec raises before anything is written
        staging = self.root / "store" / STAGING
        staging.mkdir(parents=True, exist_ok=True)
        self.path = (staging
                     / f"{release}-{self.seed:05d}-{geometry.pixelization}-{uuid.uuid4().hex[:12]}.zarr")
        self._writer_record = _write_writer_record(self.path)
        self.checksums: dict[str, dict[str, str]] = {c: {} for c in self.components}
        self.group = zarr.open_group(str(self.path), mode="w", zarr_format=3)
        self.group.attrs.update({
            "mmdl_version": __version__, "release": release, "seed": self.seed,
            "geometry": geometry.attrs(), "frame": FRAME, **(attrs or {}),
        })
        self._coordinates()
        self._encoders = {comp: self._create(comp) for comp in self.components}
        self._pool = ThreadPoolExecutor(WRITE_THREADS, thread_name_prefix="mmdl-encode")
        self._io = ThreadPoolExecutor(1, thread_name_prefix="mmdl-fsync")
        self._pending: list[tuple[str, str, Future]] = []
        self._sizes: dict[str, dict[str, int]] = {c: {} for c in self.components}

    def _coordinates(self) -> None:
        for name, (_, values) in self.geometry.coords().items():
            a = self.group.create_array(name, shape=values.shape, dtype="float64", dimension_names=(name,))
            a[:] = values
            a.attrs["units"] = "deg"
        f = self.group.create_array("freq", shape=(len(products.FREQUENCIES_GHZ),), dtype="int32",
                                    dimension_names=("freq",))
        f[:] = products.FREQUENCIES_GHZ
        f.attrs["units"] = "GHz"

    def _create(self, component: str) -> ShardEncoder:
        g = self.geometry
        axis, labels = component_axis(component)
        lead = (len(labels),) if axis else ()
        spec = products.component(component)
        arr = self.group.create_array(
            component, shape=lead + g.shape, chunks=(1,) * len(lead) + g.chunks(),
            shards=(1,) * len(lead) + g.shards(), dtype="float32", fill_value=np.nan,
            dimension_names=((axis,) if axis else ()) + g.dims, config={"write_empty_chunks": True},
            compressors=chunk_compressors(self.codecs[component]),
        )
        arr.attrs.update({"units": spec.units, "long_name": spec.description, "component": component,
                          "stokes": labels if axis == "stokes" else None})
        return ShardEncoder(arr)

    def write(self, component: str, data, index: int | None = None, rows: slice | None = None) -> None:
        """Write whole shards of one map (``index`` along its freq/stokes axis); their files and
        checksums follow in the background (``data`` may be reused once this returns)."""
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
        axis, labels = component_axis(component)
        if (axis is None) != (index is None) or (axis and not 0 <= index < len(labels)):
            raise ValueError(f"{component}: index must be "
                             f"{'None' if axis is None else f'0..{len(labels) - 1}'}; got {index}")
        encoder = self._encoders[component]
        for r0 in range(rows.start, rows.stop, sh):
            r1 = min(r0 + sh, g.shape[0])
            block = data[r0 - rows.start:r1 - rows.start]
            file = _shard_file(self.path, component, index, r0, g)
            coords = tuple(int(p) for p in file.relative_to(self.path / component / "c").parts)
            self._wait(PENDING_SHARDS - 1)
            try:
                written = encoder.write(file, coords, block[None] if axis else block, self._pool)
            except ValueError as err:
                raise ValueError(f"{component}: {err}") from None
            key = _shard_key(index, slice(r0, r1))
            self._pending.append((component, key, self._io.submit(_settle, written)))

    def _wait(self, keep: int) -> None:
        """Wait until at most ``keep`` shard files are pending; record the checksums of the rest."""
        while len(self._pending) > keep:
            component, key, future = self._pending.pop(0)
            self.checksums[component][key], self._sizes[component][key] = future.result()

    def flush(self) -> None:
        """Wait until every queued shard file is written (a failed write raises here)."""
        self._wait(0)

    def commit(self) -> Path:
        """Wait for the shard files (each was read back and checked against the CRC-32C of the
        bytes encoded for it as it was written), check that every shard is there with its size,
        record the checksums, consolidate the metadata, move the group into place."""
        self.flush()
        self._shutdown()
        problems = self._unwritten()
        if problems:
            raise ValueError("\n".join(problems))
        self._fsync_shards()
        for comp in self.components:
            self.group[comp].attrs["shard_crc32c"] = self.checksums[comp]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            zarr.consolidate_metadata(str(self.path))
        _fsync_metadata(self.path)
        self.final.parent.mkdir(parents=True, exist_ok=True)
        if self.final.exists():
            if not _exchange(self.path, self.final):  # no atomic swap here: two renames
                trash = self.root / "store" / STAGING / f"trash-{uuid.uuid4().hex[:12]}"
                os.replace(self.final, trash)
                os.replace(self.path, self.final)
                self.path = trash
            shutil.rmtree(self.path, ignore_errors=True)  # the old group, now out of sight
        else:
            os.replace(self.path, self.final)
        _fsync_path(self.final.parent)
        self._writer_record.unlink(missing_ok=True)
        return self.final

    def abort(self) -> None:
        for _comp, _key, future in self._pending:
            future.exception()  # wait; the failure, if any, is moot
        self._pending.clear()
        self._shutdown()
        shutil.rmtree(self.path, ignore_errors=True)
        self._writer_record.unlink(missing_ok=True)

    def _fsync_shards(self) -> None:
        """Make every shard file durable before the group becomes visible: one fsync each, at the
        end (like a single file's one fsync: the first flushes the journal for the rest)."""
        for comp in self.components:
            for file in (self.path / comp / "c").rglob("*"):
                if file.is_file():
                    fd = os.open(file, os.O_RDONLY)
                    try:
                        os.fsync(fd)
                    finally:
                        os.close(fd)

    def _unwritten(self) -> list[str]:
        """Shards never written, or whose file is gone or has another size than written."""
        problems = []
        for comp in self.components:
            axis, labels = component_axis(comp)
            for index in (range(len(labels)) if axis else [None]):
                for sl in self.geometry.shard_slices():
                    key = _shard_key(index, sl[0])
                    where = f"{self.path}: {comp} shard {key}"
                    file = _shard_file(self.path, comp, index, sl[0].start, self.geometry)
                    if key not in self.checksums[comp]:
                        problems.append(f"{where} was never written")
                    elif not file.is_file():
                        problems.append(f"{where} is missing")
                    elif file.stat().st_size != self._sizes[comp][key]:
                        problems.append(f"{where} does not match its checksum (corrupted: size changed)")
        return problems

    def _shutdown(self) -> None:
        self._pool.shutdown()
        self._io.shutdown()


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
    """sha256 (hex, 16 digits) of one map's recorded shard checksums (:func:`recorded_checksums`
    of its array, map ``index`` along freq/stokes): changes whenever the map's data changes; the
    key of caches derived from it."""
    prefix = f"{'-' if index is None else index}:"
    sums = sorted((k, v) for k, v in shard_crc32.items() if k.startswith(prefix))
    if not sums:
        raise ValueError(f"no shard checksums recorded for map {index}")
    return hashlib.sha256(json.dumps(sums).encode()).hexdigest()[:16]


def content_digest(path, component: str, index: int | None = None) -> str:
    """:func:`digest_of_checksums` of one map of the committed group at ``path``."""
    arr = zarr.open_group(str(path), mode="r")[component]
    return digest_of_checksums(recorded_checksums(arr.attrs), index)


def _check_file(where: str, file: Path, want: str, n_chunks: int) -> str | None:
    if not file.is_file():
        return f"{where} is missing"
    try:
        if shard_file_digest(file, n_chunks) == want:
            return None
    except ValueError as err:
        return f"{where} does not match its checksum (corrupted: {err})"
    return f"{where} does not match its checksum (corrupted)"


def check_group(path, components=None) -> list[str]:
    """Every problem of a committed group: shards never written, missing, or not matching the
    checksum recorded when they were written. A group with ``shard_crc32c`` has its shard files
    checked against them (in threads, no decode); an older one (``shard_crc32``) has every shard
    decoded (a CRC-32C or decoding failure: unreadable) and its data checked. Empty: sound."""
    try:
        group = open_group(path)
        geom = MapGeometry.from_attrs(group.attrs["geometry"])
    except Exception as err:  # noqa: BLE001 -- any failure to open is the finding
        return [f"{path}: cannot be opened: {err}"]
    problems, files = [], []
    stored = (*products.COMPONENTS, *products.BASE, *products.OPTIONAL)
    for comp in components or [k for k in group.array_keys() if k in stored]:
        arr = group[comp]
        sums = recorded_checksums(arr.attrs)
        of_files = bool(arr.attrs.get("shard_crc32c"))
        n_chunks = int(np.prod([s // c for s, c in zip(arr.shards or arr.shape, arr.chunks)]))
        axis, labels = component_axis(comp)
        for index in (range(len(labels)) if axis else [None]):
            for sl in geom.shard_slices():
                key = _shard_key(index, sl[0])
                where = f"{path}: {comp} shard {key}"
                if key not in sums:
                    problems.append(f"{where} was never written")
                elif of_files:
                    file = _shard_file(Path(path), comp, index, sl[0].start, geom)
                    files.append((where, file, sums[key], n_chunks))
                else:
                    problems.extend(_check_decoded(arr, where, ((index,) if axis else ()) + sl, sums[key]))
    with ThreadPoolExecutor(WRITE_THREADS) as pool:
        problems.extend(p for p in pool.map(lambda f: _check_file(*f), files) if p)
    return problems


def _check_decoded(arr: zarr.Array, where: str, selection: tuple, want: str) -> list[str]:
    try:
        block = arr[selection]
    except MissingChunkError:
        return [f"{where} is missing"]
    except Exception as err:  # noqa: BLE001 -- a damaged shard fails to decode in many ways
        return [f"{where} cannot be read (corrupted): {err}"]
    if shard_checksum(block) != want:
        return [f"{where} does not match its checksum (corrupted)"]
    return []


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
