"""Products computed on read, lazily (dask), never stored unless materialised.

Two kinds, both in ``data/products.toml``:

- ``[derived.*]``, products of their own computed from a stored product (``y``, the Compton-y
  parameter, from the 148 GHz tSZ map T [uK_CMB]: Delta T / T_CMB = f(x) y, so
  y = T / (T_CMB f(x_148)) with f(x) = x coth(x/2) - 4, -0.956 at 148 GHz). A positive tSZ pixel
  (ringing of the harmonic corrections or conversion, network noise) has no physical y: it is set
  to 0, so y >= 0 in every pixel. :func:`derive` computes them.
- The frequency maps of the 29 that follow from the stored base fields (``[base.*]``: the 148 GHz
  tsz, cib and radio maps): tsz at nu is ``tsz_at`` (f(nu)/f(148) times the 148 GHz map, float32);
  cib and radio at nu are ``sources_chunk``: each non-zero 148 GHz pixel of a store chunk scaled
  with its own spectral indices, drawn from ``SeedSequence([seed, code, *chunk])``
  (:func:`mmdl.sky.spectral_index.chunk_rng`, the preset's tables and mode, recorded in the
  group's ``derivation`` attribute), the flux cut re-applied where the preset asks; a total is
  ``total_of`` its parts at nu (``sum_of`` order: cmb T + ksz + tsz + cib + radio, float32). The
  products stage writes materialised maps with these same functions on the same chunks, so a map
  computed on read is bit-identical to the stored one.
"""

from __future__ import annotations

import functools
import hashlib
import json
import operator
from pathlib import Path

import numpy as np
import xarray as xr

from mmdl import products
from mmdl.geometry import row_pixel_area
from mmdl.sky import apply_flux_cut, mjy_to_uk, tsz_ratio, uk_to_mjy
from mmdl.sky.spectral_index import chunk_index_at, chunk_indices, index_column, scale_source_temperature
from mmdl.sky.tsz import tsz_spectral_function
from mmdl.sky.units import T_CMB_K
from mmdl.store import MapGeometry, content_digest, digest_of_checksums, recorded_checksums

Y_PER_UK_148 = 1.0 / (T_CMB_K * 1e6 * float(tsz_spectral_function(products.by_key("tsz_148").frequency)))
"""Compton-y per uK_CMB of the tSZ map at 148 GHz: 1 / (T_CMB [uK] f(x_148)) (negative)."""

DERIVATION_ATTR = "derivation"
"""The group attribute holding what the maps computed on read need beyond the base arrays."""

BASE_OF = products.BASE_OF

ON_READ = (*BASE_OF, *(c.name for c in products.COMPONENTS.values() if c.scaling == "sum"))
"""The components whose maps (all but the base field's 148 GHz map) are computed on read from a
base-only group: the frequency-scaled ones and the totals."""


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


# ----------------------------------------------------------------------------- the block math

def derivation_record(seed: int, tables: str, mode: str, flux_cut_mjy: float | None) -> dict:
    """The ``derivation`` attribute of a group: the realization's seed, the spectral-index tables and
    mode, and the flux cut [mJy] re-applied at every frequency (None: not re-applied)."""
    return {"seed": int(seed), "spectral_index_tables": tables, "spectral_index_mode": mode,
            "flux_cut_mjy": None if flux_cut_mjy is None else float(flux_cut_mjy),
            "index_draws": "per store chunk: mmdl.sky.spectral_index.chunk_rng"}


def tsz_at(tsz_148: np.ndarray, nu_ghz: int) -> np.ndarray:
    """The 148 GHz tSZ map [uK_CMB] at ``nu_ghz`` (non-relativistic f(x)), float32."""
    return (np.asarray(tsz_148, np.float32) * np.float32(tsz_ratio(nu_ghz))).astype(np.float32)


def sources_at(src_148: np.ndarray, nu_ghz: int, alphas: np.ndarray, pixel_area_sr=None,
               flux_cut_mjy: float | None = None) -> np.ndarray:
    """A 148 GHz source map block [uK_CMB] at ``nu_ghz``; ``alphas`` (n_sources, 5) index vectors,
    or (n_sources,) their indices at ``nu_ghz``, of its non-zero pixels in C order. With
    ``flux_cut_mjy`` the cut is re-applied at ``nu_ghz`` (pixels of ``pixel_area_sr`` [sr],
    broadcast to the block)."""
    out = np.zeros_like(src_148, dtype=np.float32)
    mask = src_148 != 0
    out[mask] = scale_source_temperature(src_148[mask], nu_ghz, alphas)
    if flux_cut_mjy is not None and nu_ghz != products.REFERENCE_FREQUENCY_GHZ:
        area = np.broadcast_to(pixel_area_sr, out.shape)
        mjy = uk_to_mjy(out, nu_ghz, area)
        out = mjy_to_uk(apply_flux_cut(mjy, flux_cut_mjy), nu_ghz, area).astype(np.float32)
    return out


def chunk_pixel_area(geometry: MapGeometry, rows: slice):
    """Pixel solid angle [sr] of the map rows ``rows``: (n, 1) per CAR row, a scalar for HEALPix."""
    if geometry.pixelization == "car":
        return row_pixel_area(geometry.shape, geometry.wcs, np.arange(rows.start, rows.stop))[:, None]
    return 4 * np.pi / geometry.shape[0]


def sources_chunk(component: str, src_148: np.ndarray, nu_ghz: int, chunk, area, derivation: dict,
                  alphas: np.ndarray | None = None):
    """One store chunk (grid indices ``chunk``) of source map ``component`` at ``nu_ghz`` [uK_CMB]
    from its 148 GHz chunk, with the indices of that chunk's sources (``derivation``: the
    ``derivation`` record; ``area``: its pixels' solid angle [sr], :func:`chunk_pixel_area`).
    ``alphas``: the chunk's (n, 5) :func:`~mmdl.sky.spectral_index.chunk_indices` when already
    drawn (the same numbers; by default only the column at ``nu_ghz`` is drawn)."""
    src_148 = np.asarray(src_148, np.float32)
    if nu_ghz == products.REFERENCE_FREQUENCY_GHZ:
        return src_148.copy()
    if alphas is None:
        alpha = chunk_index_at(derivation["seed"], component, chunk, int(np.count_nonzero(src_148)), nu_ghz,
                               derivation["spectral_index_tables"], derivation["spectral_index_mode"])
    else:
        alpha = alphas[:, index_column(nu_ghz)]
    return sources_at(src_148, nu_ghz, alpha, area, derivation["flux_cut_mjy"])


def sources_block(component: str, src_148: np.ndarray, nu_ghz: int, geometry: MapGeometry, first_row: int,
                  derivation: dict, drawn: dict | None = None) -> np.ndarray:
    """A row block of source map ``component`` at ``nu_ghz`` that starts at chunk-aligned map row
    ``first_row`` (whole rows): :func:`sources_chunk` on each store chunk inside it. ``drawn``: a
    dict keeping each chunk's index vectors for the block's other frequencies (drawn once)."""
    size = geometry.chunks()
    out = np.empty(src_148.shape, np.float32)
    d = derivation
    for where in np.ndindex(*(-(-n // c) for n, c in zip(src_148.shape, size))):
        local = tuple(slice(i * c, (i + 1) * c) for i, c in zip(where, size))
        rows = slice(first_row + local[0].start, first_row + min(local[0].stop, src_148.shape[0]))
        index = (rows.start // size[0], *where[1:])
        block = src_148[local]
        alphas = None
        if drawn is not None and nu_ghz != products.REFERENCE_FREQUENCY_GHZ:
            key = (component, index)
            if key not in drawn:
                n = int(np.count_nonzero(block))
                drawn[key] = chunk_indices(d["seed"], component, index, n, d["spectral_index_tables"],
                                           d["spectral_index_mode"])
            alphas = drawn[key]
        area = chunk_pixel_area(geometry, rows)
        out[local] = sources_chunk(component, block, nu_ghz, index, area, d, alphas)
    return out


def total_of(parts):
    """The sum of a total's parts (numpy or dask, float32), in their ``sum_of`` order."""
    return functools.reduce(operator.add, parts)


def from_base(group_path, component: str) -> bool:
    """Whether the maps of ``component`` in the group at ``group_path`` follow from its base fields
    (computed on read, or materialised from them): their digest is then :func:`on_read_digest`,
    the same whether they are stored or not."""
    stored = (Path(group_path) / name / "zarr.json" for name in products.BASE)
    return component in ON_READ and all(p.is_file() for p in stored)


def on_read_digest(group_path, key: str) -> str:
    """Content digest (sha256, 16 hex digits) of the map ``key`` computed on read from the group at
    ``group_path``: of the digests of its base arrays, the derivation record and the key (a base
    field's own 148 GHz map: the digest of its stored array, as a stored map's); the key
    of caches of it (conversions), changed whenever a base field or the derivation changes, and
    the same for the map materialised from them. Read from the group's consolidated metadata."""
    prod = products.by_key(key)
    spec = prod.spec
    doc = _group_document(group_path)
    arrays = (doc.get("consolidated_metadata") or {}).get("metadata", {})

    def digest(name, index=None):
        if name not in arrays:
            return content_digest(group_path, name, index)
        return digest_of_checksums(recorded_checksums(arrays[name].get("attributes", {})), index)

    if prod.component in BASE_OF and prod.frequency == products.REFERENCE_FREQUENCY_GHZ:
        return digest(BASE_OF[prod.component])  # the stored base field itself
    parts = list(spec.sum_of) if spec.scaling == "sum" else [prod.component]
    bases = {c: digest(BASE_OF[c]) for c in parts if c in BASE_OF}
    others = {c: digest(c, 0 if products.component(c).stokes else None) for c in parts if c not in BASE_OF}
    record = {"key": key, "bases": bases, "others": others,
              "derivation": doc.get("attributes", {}).get(DERIVATION_ATTR)}
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()[:16]


def _group_document(group_path) -> dict:
    with open(Path(group_path) / "zarr.json") as fh:
        return json.load(fh)


def group_attrs(group_path) -> dict:
    """The attributes of the Zarr group at ``group_path`` (its ``zarr.json``)."""
    return _group_document(group_path).get("attributes", {})
