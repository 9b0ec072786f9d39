"""The math of products computed on read (never stored unless materialised).

Two kinds, both in ``data/products.toml``:

- ``[derived.*]``, products of their own computed from a stored product (``y``, the Compton-y
  parameter, from the 148 GHz tSZ map T [uK_CMB]: Delta T / T_CMB = f(x) y, so
  y = T / (T_CMB f(x_148)) with f(x) = x coth(x/2) - 4, -0.956 at 148 GHz). A positive tSZ pixel
  (ringing of the harmonic corrections or conversion, network noise) has no physical y: it is set
  to 0, so y >= 0 in every pixel. :func:`derive` computes them.
- The frequency maps of the 29 that follow from the stored base fields (``[base.*]``: the 148 GHz
  tsz, cib and radio maps): tsz at nu is ``tsz_at`` (f(nu)/f(148) times the 148 GHz map, float32);
  cib and radio at nu are ``sources_region``: each non-zero 148 GHz pixel of an *index block* (a
  tile of the map grid, 135 x 135 pixels of a 1080 x 1080 store chunk: :func:`index_block`) scaled
  with its own spectral indices, drawn from ``SeedSequence([seed, code, *block])``
  (:func:`mmdl.sky.spectral_index.block_rng`, the preset's tables and mode and the block shape
  recorded in the group's ``derivation`` attribute), the flux cut re-applied where the preset asks;
  a total is ``total_of`` its parts at nu (``sum_of`` order: cmb T + ksz + tsz + cib + radio,
  float32). The products stage writes materialised maps with these same functions on the same
  blocks, so a map computed on read is bit-identical to the stored one, and a reader computes only
  the blocks a cutout covers (:mod:`mmdl.readers.on_read`). Groups written before index blocks
  (no ``index_block`` in their record) keep their draws keyed by store chunk.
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
from mmdl.sky.spectral_index import block_index_at, block_indices, index_column, scale_source_temperature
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

INDEX_BLOCK_TARGET = 150
"""The largest side [pixels] of an index block (CAR: 135 x 135 in a 1080 x 1080 chunk); HEALPix
blocks hold at most its square (16384 pixels of a 4**9 chunk)."""
INDEX_BLOCK_FLOOR = 32
"""The smallest side [pixels] of a block smaller than its chunk: a chunk side with no divisor in
[32, 150] (a patch 1031 rows high, a prime) keeps whole-chunk blocks, not 1 x 1 ones."""


def index_block(geometry: MapGeometry) -> tuple[int, ...]:
    """The index-block shape of maps of ``geometry``: per axis the chunk side over its smallest
    divisor n with side / n <= ``INDEX_BLOCK_TARGET`` (its square for HEALPix), or the chunk side
    itself where that leaves blocks under ``INDEX_BLOCK_FLOOR``; blocks tile every chunk, and a
    cutout draws the sources of the few blocks it covers."""
    square = geometry.pixelization == "healpix"
    target, floor = (INDEX_BLOCK_TARGET, INDEX_BLOCK_FLOOR) if not square else (
        INDEX_BLOCK_TARGET ** 2, INDEX_BLOCK_FLOOR ** 2)
    out = []
    for c in geometry.chunks():
        side = c // next(n for n in range(1, c + 1) if c % n == 0 and c // n <= target)
        out.append(side if side >= min(floor, c) else c)
    return tuple(out)


def derivation_record(seed: int, tables: str, mode: str, flux_cut_mjy: float | None,
                      block: tuple[int, ...]) -> dict:
    """The ``derivation`` attribute of a group: the realization's seed, the spectral-index tables and
    mode, the flux cut [mJy] re-applied at every frequency (None: not re-applied) and the index-block
    shape [pixels] (:func:`index_block`) by which the index draws are keyed."""
    return {"seed": int(seed), "spectral_index_tables": tables, "spectral_index_mode": mode,
            "flux_cut_mjy": None if flux_cut_mjy is None else float(flux_cut_mjy),
            "index_block": [int(b) for b in block],
            "index_draws": "per index block: mmdl.sky.spectral_index.block_rng"}


def block_shape(derivation: dict, geometry: MapGeometry) -> tuple[int, ...]:
    """The index-block shape of a group's draws: its record's, or the store chunk for groups written
    before index blocks (their draws were keyed by chunk)."""
    return tuple(derivation.get("index_block") or geometry.chunks())


def tsz_at(tsz_148: np.ndarray, nu_ghz: int) -> np.ndarray:
    """The 148 GHz tSZ map [uK_CMB] at ``nu_ghz`` (non-relativistic f(x)), float32."""
    return (np.asarray(tsz_148, np.float32) * np.float32(tsz_ratio(nu_ghz))).astype(np.float32)


def pixel_area(geometry: MapGeometry, rows: slice):
    """Pixel solid angle [sr] of the map rows ``rows``: (n, 1) per CAR row, a scalar for HEALPix."""
    if geometry.pixelization == "car":
        return row_pixel_area(geometry.shape, geometry.wcs, np.arange(rows.start, rows.stop))[:, None]
    return 4 * np.pi / geometry.shape[0]


def aligned_region(region: tuple[slice, ...], block: tuple[int, ...], shape: tuple[int, ...]) -> tuple:
    """The smallest region of whole index blocks (clipped to the map ``shape``) holding ``region``
    (unit-step slices)."""
    return tuple(slice(r.start // b * b, min(-(-r.stop // b) * b, n))
                 for r, b, n in zip(region, block, shape))


def sources_region(component: str, src_148: np.ndarray, nu_ghz: int, geometry: MapGeometry,
                   origin: tuple[int, ...], derivation: dict, drawn: dict | None = None) -> np.ndarray:
    """Source map ``component`` at ``nu_ghz`` [uK_CMB] on a region of whole index blocks (from
    :func:`aligned_region`) starting at map pixel ``origin``, from its 148 GHz pixels ``src_148``:
    each non-zero pixel scaled with the indices of its block's draws (in C order inside the block),
    the flux cut re-applied where ``derivation`` says. ``drawn``: a dict keeping the region's index
    vectors for its other frequencies (all five columns drawn once)."""
    src_148 = np.asarray(src_148, np.float32)
    if nu_ghz == products.REFERENCE_FREQUENCY_GHZ:
        return src_148.copy()
    block = block_shape(derivation, geometry)
    ends = [o + n for o, n in zip(origin, src_148.shape)]
    if any(o % b for o, b in zip(origin, block)) or any(e % b and e != n
                                                        for e, b, n in zip(ends, block, geometry.shape)):
        raise ValueError(f"a region at {origin} of {src_148.shape} is not whole index blocks of {block} "
                         f"(or ending at the map's edge, {geometry.shape})")
    counts = tuple(-(-n // b) for n, b in zip(src_148.shape, block))
    padded = np.zeros([c * b for c, b in zip(counts, block)], np.float32)
    padded[tuple(slice(0, n) for n in src_148.shape)] = src_148
    d = len(block)
    interleaved = [x for c, b in zip(counts, block) for x in (c, b)]
    order = [*range(0, 2 * d, 2), *range(1, 2 * d, 2)]
    by_block = padded.reshape(interleaved).transpose(order).reshape(int(np.prod(counts)), -1)
    mask = by_block != 0
    n_in = mask.sum(axis=1)
    first = tuple(o // b for o, b in zip(origin, block))
    grid = [tuple(f + i for f, i in zip(first, where)) for where in np.ndindex(*counts)]
    key = (component, origin, src_148.shape)
    seed, tables = derivation["seed"], derivation["spectral_index_tables"]
    mode = derivation["spectral_index_mode"]
    # each block has its own generator: an empty block draws nothing, so it is skipped
    if drawn is not None:
        if key not in drawn:
            drawn[key] = np.concatenate([np.empty((0, 5), np.float32)] + [
                block_indices(seed, component, g, n, tables, mode) for g, n in zip(grid, n_in) if n])
        alpha = drawn[key][:, index_column(nu_ghz)]
    else:
        alpha = np.concatenate([np.empty(0, np.float32)] + [
            block_index_at(seed, component, g, n, nu_ghz, tables, mode) for g, n in zip(grid, n_in) if n])
    scaled = np.zeros_like(by_block)
    scaled[mask] = scale_source_temperature(by_block[mask], nu_ghz, alpha)
    back = [i for pair in zip(range(d), range(d, 2 * d)) for i in pair]
    out = scaled.reshape([*counts, *block]).transpose(back).reshape(padded.shape)
    out = np.ascontiguousarray(out[tuple(slice(0, n) for n in src_148.shape)])
    cut = derivation["flux_cut_mjy"]
    if cut is not None:
        rows = slice(origin[0], origin[0] + src_148.shape[0])
        area = np.broadcast_to(pixel_area(geometry, rows), out.shape)
        out = mjy_to_uk(apply_flux_cut(uk_to_mjy(out, nu_ghz, area), cut), nu_ghz, area).astype(np.float32)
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
