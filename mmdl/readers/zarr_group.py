"""Reader of a product stored as a Zarr group of the store (``store/<release>/<seed>/<pix>.zarr``).

Reads go through :func:`mmdl.store.strict_store`: zarr checks every chunk's CRC-32C as it decodes
it, and a missing chunk or shard raises :class:`mmdl.store.MissingChunkError`. A group written
before the checksummed codecs reads as before, with an :class:`UncheckedStoreWarning`.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import pandas as pd
import xarray as xr
from zarr.codecs import Crc32cCodec

from mmdl import products
from mmdl.readers.derived import from_base, on_read_digest
from mmdl.readers.fits import file_digest
from mmdl.store import component_axis, content_digest, digest_of_checksums, recorded_checksums, strict_store


class UncheckedStoreWarning(UserWarning):
    """A group written without per-chunk CRC-32C: corruption inside it is not caught on read."""


class StaleProductWarning(UserWarning):
    """A persisted conversion whose source map has changed since it was converted."""


GROUP_ATTRS = ("model", "seed_layout", "preset", "inputs", "mmdl_version", "frame")


def can_open(rows: pd.DataFrame, pixelization: str) -> bool:
    """Whether ``rows`` hold ``pixelization`` in a Zarr group."""
    stored = rows[rows.pixelization == pixelization]
    return bool(len(stored)) and isinstance(stored.iloc[0]["store"], str)


def open_array(root: Path, rows: pd.DataFrame, component: str, frequency, stokes,
               pixelization: str) -> xr.DataArray:
    """Lazy (dask) map of one product from its group: dims (dec, ra) or (pix,), a ``freq`` [GHz] or
    ``stokes`` scalar coordinate where the component has that axis; attrs carry the group's
    ``geometry``, ``seed``, ``release`` and provenance."""
    store = rows[rows.pixelization == pixelization].iloc[0]["store"]
    path = Path(root) / store
    ds = xr.open_zarr(strict_store(path), chunks={}, consolidated=True)
    da = ds[component]
    if not any(isinstance(c, Crc32cCodec) for c in da.encoding.get("compressors") or ()):
        warnings.warn(f"{path}: {component} was written without per-chunk checksums (before mmdl "
                      "checked reads); corruption is not caught on read: run `mmdl verify`, or "
                      "rewrite it with --force", UncheckedStoreWarning, stacklevel=3)
    axis, labels = component_axis(component)
    index = None
    if axis == "freq":
        index = labels.index(int(frequency))
        da = da.sel(freq=int(frequency))
    elif axis == "stokes":
        index = labels.index(stokes)
        da = da.isel(stokes=index).assign_coords(stokes=stokes)
    da.attrs["content_digest"] = digest_of_checksums(recorded_checksums(da.attrs), index)
    key = products.product(component, frequency, stokes).key
    recorded = (ds.attrs.get("conversion") or {}).get("source_digests", {}).get(key)
    if recorded is not None and recorded != source_digest(root, rows, ds.attrs["converted_from"], component,
                                                          index):
        warnings.warn(f"{path}: {key} was converted from a {ds.attrs['converted_from']} map that has "
                      "changed since; rerun `mmdl convert --force`", StaleProductWarning, stacklevel=3)
    da.attrs.pop("shard_crc32", None)
    da.attrs.pop("shard_crc32c", None)
    da.attrs.pop("stokes", None)
    da.attrs.update({key: ds.attrs[key] for key in ("geometry", "seed", "release")})
    for key in GROUP_ATTRS:
        if key in ds.attrs:
            da.attrs[key] = ds.attrs[key]
    return da


def source_digest(root: Path, rows: pd.DataFrame, pixelization: str, component: str, index) -> str | None:
    """The current content digest of the map of ``rows`` stored in ``pixelization`` (None if gone)."""
    stored = rows[rows.pixelization == pixelization]
    if not len(stored):
        return None
    row = stored.iloc[0] if index is None else stored[stored["index"] == index].iloc[0]
    if isinstance(row.get("file"), str):
        return file_digest(row["file"])
    path = Path(root) / row["store"]
    if from_base(path, component):  # computed on read, or materialised, from the base fields
        axis, labels = component_axis(component)
        key = products.product(component, labels[index] if axis == "freq" else None).key
        return on_read_digest(path, key)
    return content_digest(path, component, index)
