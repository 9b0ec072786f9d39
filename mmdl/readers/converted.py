"""Reader of a pixelization that is not stored: the stored product converted lazily (dask), block by
block, through :class:`mmdl.convert.Conversion` (harmonic route with the cached alm, pixel route
for sources, a total as the sum of its converted parts)."""

from __future__ import annotations

from pathlib import Path

import dask
import dask.array as dsa
import numpy as np
import pandas as pd
import xarray as xr

from mmdl import products
from mmdl.convert import Conversion, ConversionOptions


def open_array(root: Path, rows: pd.DataFrame, component: str, frequency, stokes,
               pixelization: str, options: ConversionOptions | None = None) -> xr.DataArray:
    """``component`` in ``pixelization``, converted from the first stored pixelization of ``rows``."""
    first = rows.iloc[0]
    return converted_product(root, first["release"], int(first["seed"]), component, frequency, stokes,
                             source=first["pixelization"], target=pixelization, options=options)


def converted_product(root, release: str, seed: int, component: str, frequency=None, stokes=None,
                      source: str = "car", target: str = "healpix", method: str | None = None,
                      block: int | None = None, options: ConversionOptions | None = None) -> xr.DataArray:
    """Lazy ``xarray.DataArray`` of a stored product converted from ``source`` to ``target``.

    ``block``: pixels (HEALPix) or rows (CAR) computed per task; default the target's chunk size
    (the cutout read unit). Persisting uses whole shards, which repeats fewer boundary rings.
    ``options``: :class:`mmdl.convert.ConversionOptions` (nside, lmax, ordering, coord). The attrs
    record ``conversion_lmax`` (harmonic route), ``conversion_options`` and ``source_digest``.
    """
    conv = Conversion(root, release, seed, component, frequency, stokes, source, target, method, options)
    return _lazy_array(conv, block)


def _lazy_array(conv: Conversion, block: int | None) -> xr.DataArray:
    spec = products.component(conv.component)
    if conv.method == "sum":
        parts = [_lazy_array(part, block) for part in conv.parts]
        total = parts[0].drop_vars([c for c in parts[0].coords if c in ("stokes", "freq")])
        for p in parts[1:]:
            total = total + p.drop_vars([c for c in p.coords if c in ("stokes", "freq")])
        total.attrs = dict(parts[0].attrs, units=spec.units, long_name=spec.description,
                           component=conv.component)
        return total.rename(conv.component)
    tgeom = conv.geometry
    shared = ()
    if conv.method == "harmonic":  # the alm is computed once per graph (token: the source's content)
        shared = (dask.delayed(conv.alm, pure=True)(),)
    data = _lazy(tgeom.shape, block or tgeom.chunks()[0], conv.rows, *shared)
    if conv.target == "car":
        data = data.rechunk(tgeom.chunks())
    src = conv.source_array
    coords = {k: v for k, v in src.coords.items() if k in ("freq", "stokes")} | tgeom.coords()
    attrs = {k: v for k, v in src.attrs.items() if k != "content_digest"}
    attrs.update(geometry=tgeom.attrs(), converted_from=conv.source, conversion=conv.method,
                 conversion_options=conv.options.record(), source_digest=conv.source_digest)
    if conv.method == "harmonic":
        attrs["conversion_lmax"] = conv.lmax
    return xr.DataArray(data, dims=tgeom.dims, coords=coords, attrs=attrs, name=conv.component)


def _lazy(shape, chunk_axis0: int, block, *shared, dtype=np.float32):
    """A dask array of ``shape`` split along axis 0 every ``chunk_axis0``; block(a, b, *shared)
    computes rows [a:b]. ``shared`` delayed values are computed once per graph."""
    n = shape[0]
    parts = []
    for a in range(0, n, chunk_axis0):
        b = min(a + chunk_axis0, n)
        node = dask.delayed(block, pure=True)(a, b, *shared)
        parts.append(dsa.from_delayed(node, shape=(b - a,) + tuple(shape[1:]), dtype=dtype))
    return dsa.concatenate(parts, axis=0)
