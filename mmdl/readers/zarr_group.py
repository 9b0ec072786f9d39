"""Reader of a product stored as a Zarr group of the store (``store/<release>/<seed>/<pix>.zarr``)."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import xarray as xr

from mmdl.store import component_axis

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
    ds = xr.open_zarr(Path(root) / store, chunks={}, consolidated=True)
    da = ds[component]
    axis, labels = component_axis(component)
    if axis == "freq":
        da = da.sel(freq=int(frequency))
    elif axis == "stokes":
        da = da.isel(stokes=labels.index(stokes)).assign_coords(stokes=stokes)
    da.attrs.pop("shard_crc32", None)
    da.attrs.pop("stokes", None)
    da.attrs.update({key: ds.attrs[key] for key in ("geometry", "seed", "release")})
    for key in GROUP_ATTRS:
        if key in ds.attrs:
            da.attrs[key] = ds.attrs[key]
    return da
