"""The products stage: the corrected 148 GHz maps and the lensed CMB -> the 29 stored products.

What each product is comes from the spec (``mmdl/data/products.toml``), dispatched on its
``scaling``:

- ``none``: the map itself (kappa, ksz: corrected network channels; cmb: the lensed T, Q, U);
- ``tsz``: the 148 GHz tSZ times f(nu)/f(148);
- ``spectral_index``: each non-zero 148 GHz source pixel scaled with its own spectral indices, drawn
  per product shard from ``SeedSequence([seed, code, shard])`` (``mmdl.pipeline.seeds``) from the
  preset's ``spectral_index_tables`` by its ``spectral_index_mode``; with the preset's
  ``flux_cut_all_frequencies`` the flux cut is applied again at each frequency;
- ``sum``: the sum of the components in its ``sum_of`` at that frequency (cmb contributes T).

The optional products the preset asks for (``optional_products``: ``cmb_unlensed``, ``phi``,
``cmb_e``, ``cmb_b``) are the ``cmb`` stage's work arrays of their names, written as they are
(``none``) into the same group and listed in the catalogue; products not asked for are absent.

Written shard by shard (one shard of every product at a time), staged, verified, committed, then
recorded in the catalogue. The group's attributes record the preset, the model, and every input
file by a portable name and its sha256 (``inputs``, ``mmdl.pipeline.provenance``).
"""

from __future__ import annotations

import functools
import operator
from pathlib import Path

import numpy as np

from mmdl import products as spec
from mmdl.catalog import commit
from mmdl.geometry import row_pixel_area
from mmdl.pipeline.provenance import (
    inputs_record,
    portable_kappa_input,
    portable_model_record,
    portable_preset_record,
)
from mmdl.pipeline.seeds import layout_record, shard_rng
from mmdl.sky import apply_flux_cut, draw_spectral_indices, mjy_to_uk, tsz_ratio, uk_to_mjy
from mmdl.sky.spectral_index import scale_source_temperature, spectral_index_table
from mmdl.store import GroupWriter, MapGeometry, component_axis


def tsz_at(tsz_148: np.ndarray, nu_ghz: int) -> np.ndarray:
    """The 148 GHz tSZ map [uK_CMB] at ``nu_ghz`` (non-relativistic f(x))."""
    return (tsz_148 * np.float32(tsz_ratio(nu_ghz))).astype(np.float32)


def shard_indices(seed: int, component: str, shard: int, n_sources: int, tables: str = "mmdl",
                  mode: str = "full") -> np.ndarray:
    """Index vectors (n, 5) float32 of the sources of one product shard (row block), from the
    ``tables`` ("mmdl" or "reference") by ``mode`` ("full" or "reference")."""
    mean, cov = spectral_index_table(component, tables)
    return draw_spectral_indices(n_sources, component, shard_rng(seed, f"{component}_index", shard),
                                 mean, cov, dtype=np.float32, mode=mode)


def sources_at(src_148: np.ndarray, nu_ghz: int, alphas: np.ndarray, pixel_area_sr=None,
               flux_cut_mjy: float | None = None) -> np.ndarray:
    """A 148 GHz source map block [uK_CMB] at ``nu_ghz``; ``alphas`` (n_sources, 5) for its non-zero
    pixels in C order. With ``flux_cut_mjy`` the cut is re-applied at ``nu_ghz``."""
    out = np.zeros_like(src_148, dtype=np.float32)
    mask = src_148 != 0
    out[mask] = scale_source_temperature(src_148[mask], nu_ghz, alphas)
    if flux_cut_mjy is not None and nu_ghz != spec.REFERENCE_FREQUENCY_GHZ:
        area = np.broadcast_to(pixel_area_sr, out.shape)
        mjy = uk_to_mjy(out, nu_ghz, area)
        out = mjy_to_uk(apply_flux_cut(mjy, flux_cut_mjy), nu_ghz, area).astype(np.float32)
    return out


class ShardMaps:
    """The inputs of one product shard (output rows r0:r1) and the maps derived from them."""

    def __init__(self, real, inputs: dict, shard: int, rows: slice, area: np.ndarray):
        self.real, self.inputs, self.shard, self.rows, self.area = real, inputs, shard, rows, area
        p = real.preset
        self.indices = {c: shard_indices(real.seed, c, shard, int(np.count_nonzero(inputs[c])),
                                         p.spectral_index_tables, p.spectral_index_mode)
                        for c in spec.SOURCE_MAPS}

    def scaled(self, comp: spec.Component, nu: int) -> np.ndarray:
        """Component ``comp`` at ``nu`` by its spec's ``scaling`` (tsz or spectral_index)."""
        if comp.scaling == "tsz":
            return tsz_at(self.inputs[comp.name], nu)
        if comp.scaling == "spectral_index":
            preset = self.real.preset
            cut = preset.flux_cut_mjy if preset.flux_cut_all_frequencies else None
            return sources_at(self.inputs[comp.name], nu, self.indices[comp.name], self.area, cut)
        raise ValueError(f"component {comp.name!r}: unknown scaling {comp.scaling!r} in products.toml")

    def none(self, comp: spec.Component, label) -> np.ndarray:
        m = self.inputs[comp.name]
        return m[comp.stokes.index(label)] if comp.stokes else m


def _label(part: spec.Component, nu: int):
    """The label of component ``part`` inside a sum at frequency ``nu``."""
    if part.frequency_axis:
        return nu
    return part.stokes[0] if part.stokes else None


def stored_components(preset) -> list[str]:
    """The components a realization of ``preset`` stores: the spec's, then its optional products."""
    return [*spec.COMPONENTS, *preset.optional_products]


def output_geometry(real):
    """(first output row, output columns or None, MapGeometry) of the realization's products."""
    if not real.patch:
        return 0, None, MapGeometry.car(real.shape, real.wcs)
    y0, y1, xs, x_start = real.cut
    wcs = real.wcs.deepcopy()
    wcs.wcs.crpix[1] -= y0
    wcs.wcs.crpix[0] -= x_start
    return y0, xs, MapGeometry.car((y1 - y0, len(xs)), wcs)


def shard_count(real) -> int:
    """How many product shards (row blocks) the products stage writes: its progress steps."""
    return len(output_geometry(real)[2].shard_slices())


def write_products(real, opts=None) -> Path:
    """The stage: write the products shard by shard (``opts.progress(1)`` after each), verify,
    commit (``opts.before_commit()`` is called first: the bulk job checks its lease there) and
    record them in the catalogue."""
    force = bool(getattr(opts, "force", False))
    before_commit = getattr(opts, "before_commit", None)
    components = stored_components(real.preset)
    writer = GroupWriter(real.root, real.release, real.seed, output_geometry(real)[2],
                         attrs=product_attrs(real), components=components, overwrite=force)
    try:
        write_shards(real, writer, getattr(opts, "progress", None))
        if before_commit is not None:
            before_commit()
        path = writer.commit()
    except BaseException:
        writer.abort()
        raise
    commit(real.root, real.release, real.seed, "car", components=components,
           provenance={"preset": real.preset.name, "model": real.model.name})
    return path


def product_attrs(real) -> dict:
    """The attributes the products of ``real`` record (beside the store's own)."""
    return {"preset": portable_preset_record(real), "model": portable_model_record(real),
            "inputs": inputs_record(real), "seed_layout": layout_record(), "patch": real.patch,
            "kappa_input": portable_kappa_input(real), "skip_vaegan": real.skip_vaegan}


def write_shards(real, writer, progress=None) -> None:
    """Every product shard of ``real``, from its work arrays, into ``writer`` (a ``GroupWriter``,
    or anything with its ``write``: ``mmdl.simulate`` collects them in memory); ``progress(1)``
    after each shard."""
    corrected = dict(zip(spec.NETWORK_CHANNELS, real.workdir.channels("corrected")))
    cmb = real.workdir.array("cmb")  # holds the output rows only
    y0, xs, geom = output_geometry(real)

    def rows_of(arr, r0, r1, offset=y0):
        out = np.asarray(arr[..., offset + r0:offset + r1, :])
        return out if xs is None else out[..., xs]

    optional = list(real.preset.optional_products)
    work = {name: real.workdir.array(name) for name in optional}  # the output rows, like cmb
    full_area = row_pixel_area(real.shape, real.wcs)[:, None]
    for shard, sl in enumerate(geom.shard_slices()):
        r0, r1 = sl[0].start, sl[0].stop
        inputs = {name: rows_of(arr, r0, r1) for name, arr in corrected.items()}
        inputs["cmb"] = rows_of(cmb, r0, r1, offset=0)
        inputs.update({name: rows_of(arr, r0, r1, offset=0) for name, arr in work.items()})
        maps = ShardMaps(real, inputs, shard, sl[0], full_area[y0 + r0:y0 + r1])
        write_shard(writer, maps, [spec.OPTIONAL[name] for name in optional])
        if progress is not None:
            progress(1)


def write_shard(writer: GroupWriter, maps: ShardMaps, optional=()) -> None:
    """Every product's rows of one shard: the components without a frequency axis and the
    ``optional`` ones (specs), then, one frequency at a time, the scaled components and the sums
    (only one frequency held at once)."""
    comps = list(spec.COMPONENTS.values())
    for comp in comps + list(optional):
        if not comp.frequency_axis:
            _, labels = component_axis(comp.name)
            for i, label in enumerate(labels or [None]):
                writer.write(comp.name, maps.none(comp, label), index=i if labels else None, rows=maps.rows)
    fixed = {c.name: maps.none(c, _label(c, 0)) for c in comps if not c.frequency_axis}
    for i, nu in enumerate(spec.FREQUENCIES_GHZ):
        at_nu = dict(fixed)
        for comp in comps:
            if comp.frequency_axis and comp.scaling != "sum":
                at_nu[comp.name] = maps.scaled(comp, nu)
                writer.write(comp.name, at_nu[comp.name], index=i, rows=maps.rows)
        for comp in comps:
            if comp.scaling == "sum":
                total = functools.reduce(operator.add, (at_nu[p] for p in comp.sum_of))
                writer.write(comp.name, total, index=i, rows=maps.rows)
