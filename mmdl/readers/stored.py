"""Products as stored (a Zarr group or FITS files by reference), found through the catalogue rows;
no conversion. :mod:`mmdl.convert` reads its sources here.

A group holding only the base fields (``mmdl generate`` without ``--materialize``) serves the maps it
does not hold computed on read (:class:`GroupReader`; :mod:`mmdl.readers.on_read`, the math in
:mod:`mmdl.readers.derived`): lazily, one dask task per store chunk, and a cutout computes only the
index blocks it covers. Which maps
are stored is read from the group itself, not the catalogue, so a group materialised (or rewritten)
while a reader looks it up is read as it is.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import xarray as xr
import zarr

from mmdl import products
from mmdl.catalog import CatalogView, as_integer, open_catalog
from mmdl.readers import derived, fits, on_read, zarr_group
from mmdl.store import DEFAULT_RELEASE, MapGeometry, check_pixelization, component_axis, root_dir


class GroupReader:
    """The reader of a Zarr group (:mod:`mmdl.readers.zarr_group`) that computes on read the maps a
    base-only group does not store (the ``derived.ON_READ`` components but the base fields' own
    148 GHz maps)."""

    can_open = staticmethod(zarr_group.can_open)

    @staticmethod
    def open_array(root: Path, rows: pd.DataFrame, component: str, frequency, stokes,
                   pixelization: str) -> xr.DataArray:
        path = Path(root) / rows[rows.pixelization == pixelization].iloc[0]["store"]
        if component not in derived.ON_READ or (path / component / "zarr.json").is_file():
            da = zarr_group.open_array(root, rows, component, frequency, stokes, pixelization)
            if derived.from_base(path, component):  # materialised: the digest of the map on read
                da.attrs["content_digest"] = derived.on_read_digest(path, products.product(component,
                                                                                          frequency).key)
            return da
        return _on_read(root, rows, path, component, int(frequency), pixelization)


READERS = (GroupReader, fits)


def _on_read(root: Path, rows: pd.DataFrame, path: Path, component: str, nu: int,
             pixelization: str) -> xr.DataArray:
    """Map ``component`` at ``nu`` [GHz] of the base-only group at ``path``, computed on read
    (:mod:`mmdl.readers.on_read`: a cutout computes only the index blocks it covers)."""
    spec = products.component(component)
    key = products.product(component, nu).key
    # the stored array whose coordinates and attributes the map takes: its base field (a total: its
    # last part's, as when a total was the sum of its opened parts)
    base = component if spec.scaling != "sum" else [p for p in spec.sum_of if p in derived.BASE_OF][-1]
    like = zarr_group.open_array(root, rows, derived.BASE_OF[base], None, None, pixelization)
    geometry = MapGeometry.from_attrs(like.attrs["geometry"])
    digest = derived.on_read_digest(path, key)
    coords = {d: like.coords[d] for d in like.dims} | {"freq": np.int32(nu)}
    attrs = {k: v for k, v in like.attrs.items() if k not in ("derived_from", "source_digest")}
    attrs.update(units=spec.units, long_name=spec.description, component=component, content_digest=digest)
    if spec.scaling != "sum" and nu == products.REFERENCE_FREQUENCY_GHZ:
        data = like.data  # a base field's own (stored) 148 GHz map
    else:
        record = derived.group_attrs(path).get(derived.DERIVATION_ATTR)
        region = on_read.map_at(on_read.GroupArrays(path), component, nu, geometry, record)
        data = on_read.as_dask(region, geometry.chunks(), f"mmdl-on-read-{key}-{digest}")
        attrs["computed_on_read"] = ([_part_key(p, nu) for p in spec.sum_of] if spec.scaling == "sum"
                                     else [products.product(component, products.REFERENCE_FREQUENCY_GHZ).key])
    return xr.DataArray(data, dims=like.dims, coords=coords, attrs=attrs, name=component)


def _part_key(component: str, nu: int) -> str:
    """The product key of a total's part at ``nu`` [GHz] (the cmb's T)."""
    spec = products.component(component)
    return products.product(component, nu if spec.frequency_axis else None, "T" if spec.stokes else None).key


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
