"""Products as stored (a Zarr group or FITS files by reference), found through the catalogue rows;
no conversion. :mod:`mmdl.convert` reads its sources here."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import xarray as xr
import zarr

from mmdl import products
from mmdl.catalog import CatalogView, as_integer, open_catalog
from mmdl.readers import fits, zarr_group
from mmdl.store import DEFAULT_RELEASE, check_pixelization, component_axis, root_dir

READERS = (zarr_group, fits)


def check_request(component: str, frequency, stokes, pixelization: str) -> None:
    """Raise ``ValueError`` naming the valid values for an unknown product or pixelization (a
    frequency that is not a whole number of GHz, e.g. 90.4, included)."""
    if frequency is not None:
        frequency = as_integer("frequency [GHz]", frequency)
    products.product(component, frequency, stokes)
    check_pixelization(pixelization)


def seed_rows(view: CatalogView, release: str, seed: int, component: str) -> pd.DataFrame:
    """The catalogue rows of one (release, seed, component), every pixelization; ``ValueError`` saying
    what the catalogue holds if there are none (an empty root, the releases, the committed seeds)."""
    df = view.df
    rows = df[(df.release == release) & (df.seed == int(seed)) & (df.component == component)]
    if not len(rows):
        raise ValueError(view.why_missing(release, seed, component))
    return rows


def reader_for(rows: pd.DataFrame, pixelization: str):
    """The reader module holding ``pixelization`` of ``rows``, or None if it is not stored."""
    return next((r for r in READERS if r.can_open(rows, pixelization)), None)


def open_stored(root, release: str | None, seed: int, component: str, frequency=None, stokes=None,
                pixelization: str = "car") -> xr.DataArray:
    """Lazy ``xarray.DataArray`` of one product as stored in ``pixelization``; ``ValueError`` if it
    is unknown, not in the catalogue, or stored only in another pixelization."""
    check_request(component, frequency, stokes, pixelization)
    release = release or DEFAULT_RELEASE
    view = open_catalog(root)
    rows = seed_rows(view, release, seed, component)
    reader = reader_for(rows, pixelization)
    if reader is None:
        have = ", ".join(sorted(set(rows.pixelization)))
        raise ValueError(f"seed {seed} of release {release!r} is not stored as {pixelization} "
                         f"(stored: {have})")
    return reader.open_array(Path(view.root), rows, component, frequency, stokes, pixelization)


def stale_products(root, release: str, seed: int, pixelization: str) -> list[str]:
    """The maps of a persisted conversion whose source has changed since they were converted."""
    path = Path(root_dir(root)) / "store" / release / f"{int(seed):05d}" / f"{pixelization}.zarr"
    attrs = dict(zarr.open_group(str(path), mode="r").attrs)
    recorded = (attrs.get("conversion") or {}).get("source_digests", {})
    if not recorded:
        return []
    rows = open_catalog(root).df
    out = []
    for p in products.PRODUCTS:
        if p.key not in recorded:
            continue
        comp_rows = rows[(rows.release == release) & (rows.seed == int(seed))
                         & (rows.component == p.component)]
        axis, labels = component_axis(p.component)
        index = labels.index(p.frequency if axis == "freq" else p.stokes) if axis else None
        now = zarr_group.source_digest(root_dir(root), comp_rows, attrs["converted_from"], p.component, index)
        if now != recorded[p.key]:
            out.append(f"{p.key} is stale: its {attrs['converted_from']} source changed since the conversion")
    return out
