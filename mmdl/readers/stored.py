"""Products as stored (a Zarr group or FITS files by reference), found through the catalogue rows;
no conversion. :mod:`mmdl.convert` reads its sources here."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import xarray as xr

from mmdl import products
from mmdl.catalog import CatalogView, open_catalog, seed_ranges
from mmdl.readers import fits, zarr_group
from mmdl.store import DEFAULT_RELEASE, check_pixelization

READERS = (zarr_group, fits)


def check_request(component: str, frequency, stokes, pixelization: str) -> None:
    """Raise ``ValueError`` naming the valid values for an unknown product or pixelization."""
    products.product(component, frequency, stokes)
    check_pixelization(pixelization)


def seed_rows(view: CatalogView, release: str, seed: int, component: str) -> pd.DataFrame:
    """The catalogue rows of one (release, seed, component), every pixelization; ``ValueError`` listing
    the committed seeds if there are none."""
    df = view.df
    rows = df[(df.release == release) & (df.seed == int(seed)) & (df.component == component)]
    if not len(rows):
        known = sorted(df[df.release == release].seed.unique().tolist())
        raise ValueError(f"seed {seed} of release {release!r} is not in the catalogue; "
                         f"committed seeds: {seed_ranges(known)}")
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
