"""The products stage: the corrected 148 GHz maps and the lensed CMB -> the stored products.

What each product is comes from the spec (``mmdl/data/products.toml``), dispatched on its
``scaling``:

- ``none``: the map itself (kappa, ksz: corrected network channels; cmb: the lensed T, Q, U);
- ``tsz``: the 148 GHz tSZ times f(nu)/f(148);
- ``spectral_index``: each non-zero 148 GHz source pixel scaled with its own spectral indices, drawn
  per index block (a 135 x 135 tile of a 1080 x 1080 store chunk) from
  ``SeedSequence([seed, code, *block])`` (``mmdl.sky.spectral_index.block_rng``)
  from the preset's ``spectral_index_tables`` by its ``spectral_index_mode``; with the preset's
  ``flux_cut_all_frequencies`` the flux cut is applied again at each frequency; at 148 GHz the map
  is the corrected map itself;
- ``sum``: the sum of the components in its ``sum_of`` at that frequency (cmb contributes T).

By default the stage stores the base fields only: kappa, ksz, the lensed T/Q/U and the 148 GHz
tsz, cib and radio maps (arrays ``tsz_148``, ``cib_148``, ``radio_148``: ``[base.*]`` in the spec),
8 of the 29 maps, and the ``derivation`` attribute (seed, index tables and mode, flux cut, index
block); the other 21 are computed on read (:mod:`mmdl.readers.derived`, through ``mmdl.readers.stored``).
``materialize`` (``mmdl generate --materialize``, ``mmdl materialize``) stores them too, as the
full (freq, ...) arrays of ``tsz``, ``cib``, ``radio`` and ``total``, computed by the same functions
on the same index blocks, so a materialised map equals the one computed on read bit for bit.

The optional products the preset asks for (``optional_products``: ``cmb_unlensed``, ``phi``,
``cmb_e``, ``cmb_b``) are the ``cmb`` stage's work arrays of their names, written as they are
(``none``) into the same group and listed in the catalogue; products not asked for are absent.

Written shard by shard (one shard of every array at a time), staged, verified, committed, then
recorded in the catalogue. The group's attributes record the preset, the model, and every input
file by a portable name and its sha256 (``inputs``, ``mmdl.pipeline.provenance``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mmdl import products as spec
from mmdl.catalog import commit, records
from mmdl.pipeline.lease import held
from mmdl.pipeline.provenance import (
    inputs_record,
    portable_kappa_input,
    portable_model_record,
    portable_preset_record,
)
from mmdl.pipeline.seeds import layout_record
from mmdl.readers.derived import (
    BASE_OF,
    DERIVATION_ATTR,
    ON_READ,
    derivation_record,
    index_block,
    sources_region,
    total_of,
    tsz_at,
)
from mmdl.store import GroupWriter, MapGeometry, component_axis, group_path, open_group, verify_group

FULL = [c.name for c in spec.COMPONENTS.values() if c.name in ON_READ]
"""The components a materialised group stores as full (freq, ...) arrays beside the base fields."""


def frequency_maps(base: dict, fixed: dict, nu: int, geometry: MapGeometry, first_row: int,
                   derivation: dict, drawn: dict | None = None) -> dict:
    """Every frequency-axis component at ``nu`` [GHz] on one chunk-aligned row block (whole rows from
    map row ``first_row``): the scaled ones from their 148 GHz ``base`` blocks (component -> float32
    block), then the totals from them and the ``fixed`` blocks (cmb T as ``cmb``, ksz). ``drawn``:
    the block's spectral indices, kept across its frequencies (``sources_region``)."""
    out = {}
    for comp in spec.COMPONENTS.values():
        if comp.name not in BASE_OF:
            continue
        src = base[comp.name]
        if nu == spec.REFERENCE_FREQUENCY_GHZ:
            out[comp.name] = src
        elif comp.scaling == "tsz":
            out[comp.name] = tsz_at(src, nu)
        elif comp.scaling == "spectral_index":
            out[comp.name] = sources_region(comp.name, src, nu, geometry, (first_row, 0), derivation, drawn)
        else:
            raise ValueError(f"component {comp.name!r}: unknown scaling {comp.scaling!r} in products.toml")
    at_nu = {**fixed, **out}
    for comp in spec.COMPONENTS.values():
        if comp.scaling == "sum":
            out[comp.name] = total_of([at_nu[p] for p in comp.sum_of])
    return out


def write_frequency_maps(writer, base: dict, fixed: dict, geometry: MapGeometry, rows: slice,
                         derivation: dict) -> None:
    """The ``FULL`` arrays' rows ``rows`` (one shard), one frequency at a time (the shard's
    spectral indices drawn once)."""
    drawn = {}
    for i, nu in enumerate(spec.FREQUENCIES_GHZ):
        for name, block in frequency_maps(base, fixed, nu, geometry, rows.start, derivation, drawn).items():
            writer.write(name, block, index=i, rows=rows)


def stored_components(preset) -> list[str]:
    """The components a realization of ``preset`` serves (the catalogue lists their maps, stored or
    computed on read): the spec's, then its optional products."""
    return [*spec.COMPONENTS, *preset.optional_products]


def arrays_to_store(preset, materialize: bool = False) -> list[str]:
    """The arrays a group of ``preset`` stores: the components without a frequency axis, the base
    fields, the optional products; materialised, the ``FULL`` arrays too."""
    fixed = [c.name for c in spec.COMPONENTS.values() if c.name not in ON_READ]
    return [*fixed, *spec.BASE, *preset.optional_products, *(FULL if materialize else [])]


def derivation_of(real) -> dict:
    """The ``derivation`` record of ``real``'s products (its preset's index tables, mode, flux cut;
    the index blocks of its output geometry)."""
    p = real.preset
    return derivation_record(real.seed, p.spectral_index_tables, p.spectral_index_mode,
                             p.flux_cut_mjy if p.flux_cut_all_frequencies else None,
                             index_block(output_geometry(real)[2]))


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
    record them in the catalogue. The base fields only, unless ``opts.materialize``."""
    force = bool(getattr(opts, "force", False))
    materialize = bool(getattr(opts, "materialize", False))
    before_commit = getattr(opts, "before_commit", None)
    writer = GroupWriter(real.root, real.release, real.seed, output_geometry(real)[2],
                         attrs=product_attrs(real), components=arrays_to_store(real.preset, materialize),
                         overwrite=force)
    try:
        write_shards(real, writer, getattr(opts, "progress", None), materialize=materialize)
        if before_commit is not None:
            before_commit()
        path = writer.commit()
    except BaseException:
        writer.abort()
        raise
    commit(real.root, real.release, real.seed, "car", components=stored_components(real.preset),
           provenance={"preset": real.preset.name, "model": real.model.name})
    return path


def product_attrs(real) -> dict:
    """The attributes the products of ``real`` record (beside the store's own)."""
    return {"preset": portable_preset_record(real), "model": portable_model_record(real),
            "inputs": inputs_record(real), "seed_layout": layout_record(), "patch": real.patch,
            "kappa_input": portable_kappa_input(real), "skip_vaegan": real.skip_vaegan,
            DERIVATION_ATTR: derivation_of(real)}


def write_shards(real, writer, progress=None, materialize: bool = True) -> None:
    """Every shard of ``real``'s arrays, from its work arrays, into ``writer`` (a ``GroupWriter``,
    or anything with its ``write``: ``mmdl.simulate`` collects them in memory, keeping what it asks
    for); the base fields, and with ``materialize`` the ``FULL`` arrays; ``progress(1)`` after each
    shard."""
    corrected = dict(zip(spec.NETWORK_CHANNELS, real.workdir.channels("corrected")))
    cmb = real.workdir.array("cmb")  # holds the output rows only
    y0, xs, geom = output_geometry(real)

    def rows_of(arr, r0, r1, offset=y0):
        out = np.asarray(arr[..., offset + r0:offset + r1, :], dtype=np.float32)  # as stored
        return out if xs is None else out[..., xs]

    optional = list(real.preset.optional_products)
    work = {name: real.workdir.array(name) for name in optional}  # the output rows, like cmb
    derivation = derivation_of(real)
    for sl in geom.shard_slices():
        r0, r1 = sl[0].start, sl[0].stop
        inputs = {name: rows_of(arr, r0, r1) for name, arr in corrected.items()}
        inputs["cmb"] = rows_of(cmb, r0, r1, offset=0)
        inputs.update({name: rows_of(arr, r0, r1, offset=0) for name, arr in work.items()})
        write_base(writer, inputs, sl[0], optional)
        if materialize:
            base = {comp: inputs[comp] for comp in BASE_OF}
            write_frequency_maps(writer, base, fixed_parts(inputs), geom, sl[0], derivation)
        if progress is not None:
            progress(1)


def fixed_parts(maps: dict) -> dict:
    """The parts of a total without a frequency axis, from one block of each component's map (the
    cmb's T)."""
    out = {}
    for comp in spec.COMPONENTS.values():
        if not comp.frequency_axis:
            out[comp.name] = maps[comp.name][0] if comp.stokes else maps[comp.name]
    return out


def write_base(writer, inputs: dict, rows: slice, optional=()) -> None:
    """The stored arrays' rows ``rows`` of one shard but the ``FULL`` ones: the components without a
    frequency axis, the base fields (148 GHz maps) and the ``optional`` products (names), from
    ``inputs`` (component -> its block)."""
    for comp in [c for c in spec.COMPONENTS.values() if c.name not in ON_READ] + [spec.OPTIONAL[n]
                                                                                 for n in optional]:
        _, labels = component_axis(comp.name)
        block = inputs[comp.name]
        for i in range(len(labels)) if labels else [None]:
            writer.write(comp.name, block if i is None else block[i], index=i, rows=rows)
    for comp, base in BASE_OF.items():
        writer.write(base, inputs[comp], rows=rows)


# ----------------------------------------------------------------------------- materialise

def materialize(root, release: str, seed: int, force: bool = False, progress=None) -> Path:
    """:func:`materialize_group` under the seed's lease (a ``generate`` of the seed cannot run
    meanwhile; held: :class:`~mmdl.pipeline.lease.SeedHeld` naming the holder)."""
    with held(root, release, seed, f"materialize --seed {seed}"):
        return materialize_group(root, release, seed, force, progress)


def materialize_group(root, release: str, seed: int, force: bool = False, progress=None) -> Path:
    """Store the maps a base-only CAR group computes on read (the ``FULL`` arrays), for plain zarr
    clients: a new group with the base arrays copied and the full ones computed shard by shard with
    the functions the reader uses (bit-identical), staged, verified, committed (the group is
    swapped whole for the old one: readers see the old one or the new one) and recorded in the catalogue.
    Idempotent: a group that already stores them is left as it is unless ``force``. ``progress(1)``
    after each shard. ``ValueError`` when the seed is not committed or is not a generated group."""
    path = group_path(root, release, seed, "car")
    rec = next((r for r in records(root) if r["release"] == release and int(r["seed"]) == int(seed)
                and r["pixelization"] == "car"), None)
    if rec is None or not (path / "zarr.json").is_file():
        raise ValueError(f"seed {seed} of release {release!r} has no committed CAR group under {root}")
    group = open_group(path)
    attrs = dict(group.attrs)
    arrays = [name for name in group.array_keys() if name in (*spec.COMPONENTS, *spec.OPTIONAL, *spec.BASE)]
    missing = [name for name in BASE_OF.values() if name not in arrays]
    if missing or DERIVATION_ATTR not in attrs:
        raise ValueError(f"{path}: not a group of base fields (lacks {missing or [DERIVATION_ATTR]}); "
                         "only groups written by `mmdl generate` are materialised")
    if all(name in arrays for name in FULL) and not force:
        return path
    geom = MapGeometry.from_attrs(attrs["geometry"])
    keep = [name for name in arrays if name not in FULL]
    verify_group(path, keep)  # what the new group is computed from is sound
    store_own = ("mmdl_version", "release", "seed", "geometry", "frame")  # GroupWriter writes these
    own = {k: v for k, v in attrs.items() if k not in store_own}
    writer = GroupWriter(root, release, seed, geom, attrs=own, components=keep + FULL, overwrite=True)
    try:
        for sl in geom.shard_slices():
            lead = {name: (slice(None),) * (group[name].ndim - len(geom.shape)) for name in keep}
            blocks = {name: np.asarray(group[name][lead[name] + sl]) for name in keep}
            for name, block in blocks.items():
                labels = component_axis(name)[1]
                for i in range(len(labels)) if labels else [None]:
                    writer.write(name, block if i is None else block[i], index=i, rows=sl[0])
            base = {comp: blocks[name] for comp, name in BASE_OF.items()}
            write_frequency_maps(writer, base, fixed_parts(blocks), geom, sl[0], attrs[DERIVATION_ATTR])
            if progress is not None:
                progress(1)
        final = writer.commit()
    except BaseException:
        writer.abort()
        raise
    commit(root, release, seed, "car", components=rec["components"], provenance=rec.get("provenance"))
    return final
