"""``open_product``: one product of one or several seeds, opened by the reader its catalogue rows call
for (a Zarr group, FITS files by reference, or a lazy conversion); a derived product (``y``) is
computed on read from its source (:mod:`mmdl.readers.derived`)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import xarray as xr

from mmdl import products
from mmdl.catalog import open_catalog
from mmdl.convert import ConversionOptions
from mmdl.readers import converted, derived
from mmdl.readers.stored import check_request, reader_for, seed_rows
from mmdl.store import DEFAULT_RELEASE


def open_product(seed, component: str, frequency=None, pixelization: str = "car", stokes=None,
                 root=None, release: str | None = None, *, nside: int | None = None, lmax: int | None = None,
                 ordering: str = "RING", coord: str = "equatorial") -> xr.DataArray:
    """Lazy (dask-backed) ``xarray.DataArray`` of one product; ``seed`` may be a list, which
    stacks the realizations along a new ``seed`` dimension without reading them.

    A pixelization that is not stored is converted lazily (see :mod:`mmdl.convert`): ``nside``
    (HEALPix target; default matched to the source's resolution), ``lmax`` (harmonic band limit;
    default the lower of the source's and the target's own, recorded as ``conversion_lmax``),
    ``ordering`` RING or NEST, ``coord`` equatorial or galactic. Asking a stored pixelization for
    other options converts nothing: it raises.
    """
    check_request(component, frequency, stokes, pixelization)
    source_key = products.component(component).derived_from
    if source_key is not None:
        src = products.by_key(source_key)
        return derived.derive(component, open_product(
            seed, src.component, src.frequency, pixelization, src.stokes, root, release, nside=nside,
            lmax=lmax, ordering=ordering, coord=coord))
    options = ConversionOptions(nside, lmax, ordering, coord).checked(pixelization)
    release = release or DEFAULT_RELEASE
    many = isinstance(seed, list | tuple | range | np.ndarray)
    seeds = list(seed) if many else [seed]
    view = open_catalog(root)
    arrays = []
    for s in seeds:
        rows = seed_rows(view, release, s, component)
        reader = reader_for(rows, pixelization)
        if reader is None:
            arrays.append(converted.open_array(view.root, rows, component, frequency, stokes, pixelization,
                                               options))
            continue
        da = reader.open_array(view.root, rows, component, frequency, stokes, pixelization)
        _check_stored_matches(da, options, s)
        arrays.append(da)
    if len(arrays) == 1 and not many:
        return arrays[0]
    return xr.concat(arrays, dim=pd.Index([int(s) for s in seeds], name="seed"))


def _check_stored_matches(da: xr.DataArray, options: ConversionOptions, seed) -> None:
    """``ValueError`` when options other than the defaults ask for something other than the stored map."""
    geom = da.attrs["geometry"]
    want = {"nside": options.nside, "ordering": None if options.ordering == "RING" else options.ordering,
            "coordsys": None if options.coord == "equatorial" else "G"}
    have = {"nside": geom.get("nside"), "ordering": None if geom.get("ordering", "RING") == "RING"
            else geom["ordering"], "coordsys": None if geom.get("coordsys", "C") == "C" else geom["coordsys"]}
    bad = [k for k, v in want.items() if v is not None and v != have[k]] + (["lmax"] if options.lmax else [])
    if bad:
        raise ValueError(f"seed {seed} is stored as {geom['pixelization']} with {have}; the options "
                         f"{', '.join(bad)} ask for another map, and stored maps are not converted again "
                         "(persist that one with `mmdl convert --force` and those options)")
