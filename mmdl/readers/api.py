"""``open_product``: one product of one or several seeds, opened by the reader its catalogue rows call
for (a Zarr group, FITS files by reference, or a lazy conversion); a derived product (``y``) is
computed on read from its source (:mod:`mmdl.readers.derived`). ``open_ensemble``: one product of
many seeds as one lazy array along a sorted integer ``seed`` dimension, every seed checked first.
Both look a realization up by release, or by the model (variant) that made it (the catalogue's
``model`` facet)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import xarray as xr

from mmdl import products
from mmdl.catalog import as_integer, open_catalog, seed_ranges
from mmdl.convert import ConversionOptions
from mmdl.readers import converted, derived
from mmdl.readers.stored import check_request, reader_for, seed_rows
from mmdl.store import DEFAULT_RELEASE


def open_product(seed, component: str, frequency=None, pixelization: str = "car", stokes=None,
                 root=None, release: str | None = None, *, model: str | None = None, nside: int | None = None,
                 lmax: int | None = None, ordering: str = "RING", coord: str = "equatorial") -> xr.DataArray:
    """Lazy (dask-backed) ``xarray.DataArray`` of one product; ``seed`` may be a list, which
    stacks the realizations along a new ``seed`` dimension without reading them (``open_ensemble``
    checks and sorts them first).

    ``release`` (default ``mmdl``) or ``model``: the realization made by that model (the
    catalogue's ``model`` facet), from the one release holding it (or from ``release``, when both
    are given).

    A pixelization that is not stored is converted lazily (see :mod:`mmdl.convert`): ``nside``
    (HEALPix target; default matched to the source's resolution), ``lmax`` (harmonic band limit;
    default the lower of the source's and the target's own, recorded as ``conversion_lmax``),
    ``ordering`` RING or NEST, ``coord`` equatorial or galactic. Asking a stored pixelization for
    other options converts nothing: it raises.
    """
    check_request(component, frequency, stokes, pixelization)
    options = ConversionOptions(nside, lmax, ordering, coord).checked(pixelization)
    many = isinstance(seed, list | tuple | range | np.ndarray)
    seeds = list(seed) if many else [seed]
    view = open_catalog(root)
    arrays = _members(view, seeds, component, frequency, pixelization, stokes, release, model, options)
    if len(arrays) == 1 and not many:
        return arrays[0]
    return xr.concat(arrays, dim=pd.Index([int(s) for s in seeds], name="seed"))


def _members(view, seeds, component: str, frequency, pixelization: str, stokes, release, model,
             options: ConversionOptions) -> list[xr.DataArray]:
    """The lazy product of each seed (a derived product computed on read from its source)."""
    source_key = products.component(component).derived_from
    if source_key is not None:
        src = products.by_key(source_key)
        return [derived.derive(component, da) for da in _members(
            view, seeds, src.component, src.frequency, pixelization, src.stokes, release, model, options)]
    arrays = []
    for s in seeds:
        rows = seed_rows(view, view.release_of(s, model, release), s, component)
        reader = reader_for(rows, pixelization)
        if reader is None:
            arrays.append(converted.open_array(view.root, rows, component, frequency, stokes, pixelization,
                                               options))
            continue
        da = reader.open_array(view.root, rows, component, frequency, stokes, pixelization)
        _check_stored_matches(da, options, s)
        arrays.append(da)
    return arrays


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


def open_ensemble(seeds, component: str, frequency=None, pixelization: str = "car", stokes=None, root=None,
                  release: str | None = None, *, model: str | None = None, nside: int | None = None,
                  lmax: int | None = None, ordering: str = "RING", coord: str = "equatorial") -> xr.DataArray:
    """One product of many realizations as one lazy (dask-backed) ``xarray.DataArray`` with a
    sorted integer (int64) ``seed`` dimension first; nothing is read but metadata.

    ``seeds``: distinct non-negative integers, in any order; ``release`` / ``model`` as in
    :func:`open_product` (each seed from the release that holds the model's realization of it);
    ``nside``, ``lmax``, ``ordering``, ``coord``: :func:`open_product`'s conversion options. An
    unknown component or frequency, seeds the catalogue does not hold (all of them named, with
    what it holds) and members on different grids raise ``ValueError`` before any array is read.
    The attributes are those all members share."""
    check_request(component, frequency, stokes, pixelization)
    options = ConversionOptions(nside, lmax, ordering, coord).checked(pixelization)
    wanted = [as_integer("seed", s) for s in ([seeds] if np.isscalar(seeds) else list(seeds))]
    if not wanted:
        raise ValueError("no seeds given")
    repeated = sorted({s for s in wanted if wanted.count(s) > 1})
    if repeated:
        raise ValueError(f"seeds {repeated} are given more than once")
    wanted = sorted(wanted)
    view = open_catalog(root)
    df = view.df
    if not len(df):
        raise ValueError(view.why_missing(release or DEFAULT_RELEASE, wanted[0], component))
    held = df[df.component == component]
    if model is not None:
        held = held[held.model == model]
    if model is None or release is not None:
        held = held[held.release == (release or DEFAULT_RELEASE)]
    missing = sorted(set(wanted) - set(held.seed))
    if missing:
        scope = ", ".join(([f"model {model!r}"] if model else [])
                          + ([f"release {release or DEFAULT_RELEASE!r}"] if release or not model else []))
        raise ValueError(f"seeds {seed_ranges(missing)} ({scope}) are not in the catalogue with "
                         f"{component!r}; it holds {view.holdings(df[df.component == component]) or 'none'}")
    members = _members(view, wanted, component, frequency, pixelization, stokes, release, model, options)
    grids = {}
    for s, da in zip(wanted, members):
        grids.setdefault(json.dumps(da.attrs.get("geometry"), sort_keys=True), []).append(s)
    if len(grids) > 1:
        raise ValueError(f"the seeds are on different grids, which do not stack: seeds "
                         f"{list(grids.values())} (open each grid's seeds as one ensemble)")
    return xr.concat(members, dim=pd.Index(np.asarray(wanted, np.int64), name="seed"),
                     combine_attrs="drop_conflicts")
