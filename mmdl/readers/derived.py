"""Products computed on read from a stored one (``[derived.*]`` in ``data/products.toml``), lazily:
the derived map is a dask expression of its source, in whatever pixelization the source is opened.

``y``, the Compton-y parameter, from the 148 GHz tSZ map T [uK_CMB]: Delta T / T_CMB = f(x) y, so
y = T / (T_CMB f(x_148)) with f(x) = x coth(x/2) - 4 (-0.956 at 148 GHz: the tSZ is a decrement
there). A positive tSZ pixel (ringing of the harmonic corrections or conversion, network noise) has
no physical y: it is set to 0, so y >= 0 in every pixel.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from mmdl import products
from mmdl.sky.tsz import tsz_spectral_function
from mmdl.sky.units import T_CMB_K

Y_PER_UK_148 = 1.0 / (T_CMB_K * 1e6 * float(tsz_spectral_function(products.by_key("tsz_148").frequency)))
"""Compton-y per uK_CMB of the tSZ map at 148 GHz: 1 / (T_CMB [uK] f(x_148)) (negative)."""


def compton_y(tsz_148_uk):
    """Compton-y (dimensionless, >= 0) of a 148 GHz tSZ map [uK_CMB] (numpy, dask or xarray)."""
    y = tsz_148_uk * np.float32(Y_PER_UK_148)
    return y.clip(min=0) if isinstance(y, xr.DataArray) else np.maximum(y, 0)


DERIVATIONS = {"y": compton_y}


def derive(component: str, source: xr.DataArray) -> xr.DataArray:
    """The derived ``component`` of its opened ``source`` product (lazy when the source is): the
    source's dims, coordinates (its frequency dropped) and attributes, with the derived
    component's units, long name and ``derived_from`` (the source key)."""
    spec = products.component(component)
    out = DERIVATIONS[component](source).astype(np.float32)
    out = out.drop_vars([c for c in ("freq", "stokes") if c in out.coords])
    attrs = {k: v for k, v in source.attrs.items() if k != "content_digest"}
    attrs.update(units=spec.units, long_name=spec.description, component=component,
                 derived_from=spec.derived_from)
    if "content_digest" in source.attrs:
        attrs["source_digest"] = source.attrs["content_digest"]
    out.attrs = attrs
    return out.rename(component)
