"""``open_product``: one product of one or several seeds, opened by the reader its catalogue rows call
for (a Zarr group, FITS files by reference, or a lazy conversion)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import xarray as xr

from mmdl.catalog import open_catalog
from mmdl.readers import converted
from mmdl.readers.stored import check_request, reader_for, seed_rows
from mmdl.store import DEFAULT_RELEASE


def open_product(seed, component: str, frequency=None, pixelization: str = "car", stokes=None,
                 root=None, release: str | None = None) -> xr.DataArray:
    """Lazy (dask-backed) ``xarray.DataArray`` of one product; ``seed`` may be a list, which
    stacks the realizations along a new ``seed`` dimension without reading them.

    A pixelization that is not stored is converted lazily (see :mod:`mmdl.convert`).
    """
    check_request(component, frequency, stokes, pixelization)
    release = release or DEFAULT_RELEASE
    many = isinstance(seed, list | tuple | range | np.ndarray)
    seeds = list(seed) if many else [seed]
    view = open_catalog(root)
    arrays = []
    for s in seeds:
        rows = seed_rows(view, release, s, component)
        reader = reader_for(rows, pixelization) or converted
        arrays.append(reader.open_array(view.root, rows, component, frequency, stokes, pixelization))
    if len(arrays) == 1 and not many:
        return arrays[0]
    return xr.concat(arrays, dim=pd.Index([int(s) for s in seeds], name="seed"))
