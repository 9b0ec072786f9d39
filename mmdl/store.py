"""Zarr v3 stores of realizations: layout, chunking, attributes, staged writes, verification.

Layout (``root`` holds ``store/`` and ``catalog/``)::

    store/<release>/<seed:05d>/car.zarr       one group per (release, seed, pixelization)
    store/<release>/<seed:05d>/healpix.zarr   arrays: kappa, ksz (map); cmb (stokes, map);
                                              tsz, cib, radio, total (freq, map)
    store/_staging/                           groups being written; never visible in the catalogue

A CAR array is (..., dec, ra) with square chunks (1080 px = 9 deg at 0.5') and shards of one chunk
row across the full RA range; a HEALPix (RING) array is (..., pix) with 4^9-pixel chunks and
64-chunk shards. So a full-sky 0.5' group is ~20 shard files per map. Arrays are float32,
blosc-lz4 with byte shuffle (fast; point-source maps, mostly zeros, shrink many-fold), with NaN
fill and every chunk written, so a missing chunk reads as NaN and is caught by verification.
Writes go shard by shard into a staging group; ``commit`` checks every shard against the checksum
taken when it was written, consolidates the metadata and renames the group into place.
"""

from __future__ import annotations

import os
import shutil
import uuid
import warnings
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr

from mmdl import __version__, products

DEFAULT_RELEASE = "mmdl"
PIXELIZATIONS = ("car", "healpix")
STAGING = "_staging"
CAR_CHUNK = 1080
HEALPIX_CHUNK = 4**9
HEALPIX_SHARD_CHUNKS = 64
FRAME = "equatorial (ICRS); RA, Dec in degrees"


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

@dataclass(frozen=True)
class MapGeometry:
    """A map geometry as stored: CAR (shape + WCS header) or HEALPix (nside, RING ordering)."""

    pixelization: str
    shape: tuple[int, ...]
    wcs_header: dict | None = None
    nside: int | None = None

    @classmethod
    def car(cls, shape, wcs) -> MapGeometry:
        header = {k: (v if not isinstance(v, np.generic) else v.item()) for k, v in wcs.to_header().items()}
        return cls("car", (int(shape[-2]), int(shape[-1])), wcs_header=header)

    @classmethod
    def healpix(cls, nside: int) -> MapGeometry:
        nside = int(nside)
        if nside < 1 or nside & (nside - 1):
            raise ValueError(f"HEALPix nside must be a power of two; got {nside}")
        return cls("healpix", (12 * nside * nside,), nside=nside)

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
        if self.pixelization == "car":
            return {"pixelization": "car", "shape": list(self.shape), "wcs": self.wcs_header,
                    "resolution_arcmin": self.resolution_arcmin()}
        level = int(np.log2(self.nside))
        return {
            "pixelization": "healpix", "nside": self.nside, "ordering": "RING", "npix": self.shape[0],
            "resolution_arcmin": self.resolution_arcmin(),
            # zarr dggs convention (full domain: no coordinate), CF grid mapping, FITS keys
            "dggs": {"name": "healpix", "refinement_level": level, "indexing_scheme": "ring",
                     "spatial_dimension": "pix"},
            "grid_mapping": {"grid_mapping_name": "healpix", "refinement_level": level,
                             "indexing_scheme": "ring"},
            "fits": {"PIXTYPE": "HEALPIX", "ORDERING": "RING", "NSIDE": self.nside, "INDXSCHM": "IMPLICIT",
                     "OBJECT": "FULLSKY", "COORDSYS": "C"},
        }

    @classmethod
    def from_attrs(cls, attrs: dict) -> MapGeometry:
        if attrs["pixelization"] == "car":
            return cls("car", tuple(attrs["shape"]), wcs_header=dict(attrs["wcs"]))
        return cls.healpix(attrs["nside"])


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
            compressors=zarr.codecs.BloscCodec(cname="lz4", clevel=1, shuffle="shuffle"),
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
        return self.final

    def abort(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)


def verify_group(path, components=None) -> None:
    """Check that every shard of every array is present and matches its recorded checksum.

    Raises ``ValueError`` naming the first missing or corrupted shard.
    """
    group = zarr.open_group(str(path), mode="r")
    geom = MapGeometry.from_attrs(group.attrs["geometry"])
    for comp in components or [k for k in group.array_keys() if k in products.COMPONENTS]:
        arr = group[comp]
        sums = arr.attrs.get("shard_crc32", {})
        axis, labels = component_axis(comp)
        for index in (range(len(labels)) if axis else [None]):
            for sl in geom.shard_slices():
                key = _shard_key(index, sl[0])
                if key not in sums:
                    raise ValueError(f"{path}: {comp} shard {key} was never written")
                try:
                    block = arr[((index,) if axis else ()) + sl]
                except Exception as err:  # noqa: BLE001 -- a damaged shard fails to decode in many ways
                    raise ValueError(f"{path}: {comp} shard {key} cannot be read: {err}") from None
                if shard_checksum(block) != sums[key]:
                    raise ValueError(f"{path}: {comp} shard {key} does not match its checksum (corrupted)")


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
    while holding the seed's lease (``mmdl.bulk.lease``)."""
    staging = root_dir(root) / "store" / STAGING
    removed = []
    if staging.is_dir():
        prefix = f"{release}-{int(seed):05d}-{pixelization}-"
        for p in staging.iterdir():
            if (p.name.startswith(prefix) and p.name.endswith(".zarr")) or p.name.startswith("trash-"):
                shutil.rmtree(p, ignore_errors=True)
                removed.append(p)
    return removed
