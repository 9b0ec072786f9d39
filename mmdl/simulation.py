"""Realizations in memory: ``simulate`` returns one seed's products as an ``xarray.Dataset``, with
no store, catalogue or work directory; ``simulate_many`` yields them for many seeds and patches.

The arrays are those ``mmdl.pipeline.run.generate`` stores for the same seed, preset, model and
patch, bit for bit: the same stage functions (``STAGE_TABLE``) run on an in-memory work
(``mmdl.pipeline.workdir.MemoryWork``) in place of the work directory, and the products stage's
``write_shards`` fills numpy arrays in place of the store's groups. What the in-memory path saves:
the work files and the store, and the corrected kappa's alm analysed once for the mixing and the
lensing. What stays full sky in a patch run, as in ``generate``: the input kappa, the corrected
kappa and its alm (the lensing and the kappa mixing need the whole sky); the networks run on
the patch's tiles only, and the other corrections and the lensing on its rows.

``simulate_many`` checks every seed and patch before any work, loads the model and the networks
once (the tile-inference runner is cached per process, ``mmdl.pipeline.bands.cached_runner``), and
draws each seed's Gaussian kappa once for all its patches.

A Dataset mirrors a stored group: variables named as the components (``kappa``, ``ksz``, ``cmb``
(stokes, dec, ra), ``tsz``, ``cib``, ``radio``, ``total`` (freq, dec, ra), the preset's optional
products, and ``y`` when asked for), coordinates ``dec``, ``ra`` [deg], ``freq`` [GHz], ``stokes``;
the attributes a stored group records (seed, geometry, preset, model, inputs, seed layout, patch).
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator

import numpy as np
import xarray as xr

from mmdl import __version__, products
from mmdl.pipeline.model import Model, load_model
from mmdl.pipeline.presets import Preset, load_preset
from mmdl.pipeline.products import output_geometry, product_attrs, stored_components, write_shards
from mmdl.pipeline.run import STAGE_FUNCTIONS, STAGES, Realization, RunOptions, canonical_patch, free_after
from mmdl.pipeline.workdir import MemoryWork
from mmdl.readers.derived import derive
from mmdl.store import FRAME, component_axis

IN_MEMORY_STAGES = tuple(s for s in STAGES if s != "products")  # then the products, in memory


class ArrayWriter:
    """The products of one realization collected in numpy arrays (the ``write`` of
    ``mmdl.store.GroupWriter``: whole row blocks, one map of a freq/stokes axis at a time); only
    the ``components`` asked for are kept."""

    def __init__(self, geometry, components):
        self.geometry = geometry
        self.arrays = {}
        for comp in components:
            axis, labels = component_axis(comp)
            self.arrays[comp] = np.full(((len(labels),) if axis else ()) + geometry.shape, np.nan, np.float32)

    def write(self, component: str, data, index: int | None = None, rows: slice | None = None) -> None:
        if component not in self.arrays:
            return
        data = np.asarray(data, dtype=np.float32)
        if not np.isfinite(data).all():
            raise ValueError(f"{component}: data holds NaN or infinite values")
        self.arrays[component][((index,) if index is not None else ()) + (rows or slice(None),)] = data

    def dataset(self, attrs: dict) -> xr.Dataset:
        coords = dict(self.geometry.coords())
        data = {}
        for comp, arr in self.arrays.items():
            axis, labels = component_axis(comp)
            spec = products.component(comp)
            if axis:
                coords[axis] = (axis, np.asarray(labels, np.int32 if axis == "freq" else str))
            data[comp] = xr.DataArray(arr, dims=((axis,) if axis else ()) + self.geometry.dims,
                                      attrs={"units": spec.units, "long_name": spec.description,
                                             "component": comp})
        if "freq" in coords:
            coords["freq"] = xr.Variable("freq", coords["freq"][1], attrs={"units": "GHz"})
        for name in ("dec", "ra"):
            if name in coords:
                coords[name] = xr.Variable(name, coords[name][1], attrs={"units": "deg"})
        return xr.Dataset(data, coords=coords, attrs=attrs)


def _components(preset: Preset, components) -> tuple[list[str], list[str]]:
    """(the components to return, the stored ones they need); ``ValueError`` naming the valid ones."""
    stored = stored_components(preset)
    valid = stored + list(products.DERIVED)
    if components is None:
        return stored, stored
    asked = [components] if isinstance(components, str) else list(components)
    if not asked:
        raise ValueError(f"no components asked for; valid: {', '.join(valid)}")
    for name in asked:
        if name in products.OPTIONAL and name not in stored:
            raise ValueError(f"{name!r} is an optional product the preset {preset.name!r} does not make "
                             f"(its optional_products: {list(preset.optional_products)})")
        if name not in valid:
            raise ValueError(f"unknown component {name!r}; valid: {', '.join(valid)}")
    need = [c for c in asked if c in stored]
    for name in asked:
        source = products.component(name).derived_from
        if source is not None and products.by_key(source).component not in need:
            need.append(products.by_key(source).component)
    return list(dict.fromkeys(asked)), need


def _check_patch(patch) -> list[float] | None:
    box = canonical_patch(patch)
    if box is not None and np.mod(box[1] - box[0], 360.0) == 0:
        raise ValueError(f"patch {box}: ra0 and ra1 are the same meridian, a box of no width; give "
                         "(ra0, ra1, dec0, dec1) [deg] with the RA range from ra0 east to ra1, or "
                         "patch=None for the full sky")
    return box


def simulate(seed: int, preset="demo", patch=None, components=None, *, model=None, kappa=None,
             skip_vaegan: bool = False, threads: int | None = None) -> xr.Dataset:
    """One realization's products in memory (see the module doc): an ``xarray.Dataset`` equal to
    what ``generate`` stores for the same arguments.

    ``seed``: a non-negative integer; ``preset``: a shipped name or a TOML file (or ``Preset``);
    ``patch``: (ra0, ra1, dec0, dec1) [deg], RA from ra0 east to ra1 (may wrap), -90 <= dec0 < dec1
    <= 90; None: the full sky; ``components``: the names to return (default every stored one; ``y``
    too); ``model``: a model name or directory (default the preset's); ``kappa``: a user kappa map
    or FITS file (``mmdl.pipeline.kappa.read_kappa``); ``threads``: torch threads for the networks.
    Bad input raises ``ValueError`` before any work."""
    return next(simulate_many([seed], preset, patch, components, model=model, kappa=kappa,
                              skip_vaegan=skip_vaegan, threads=threads))


def simulate_many(seeds: Iterable[int], preset="demo", patch=None, components=None, *, patches=None,
                  model=None, kappa=None, skip_vaegan: bool = False, threads: int | None = None,
                  timings: list | None = None) -> Iterator[xr.Dataset]:
    """Yield the in-memory products of every seed, for ``patch`` or for each box of ``patches``
    (seed by seed, each seed's patches in order); arguments as :func:`simulate`. Every seed,
    patch and component is checked before the first realization; the model and its networks are
    loaded once, and each seed's input kappa is drawn once for all its patches. ``timings``: a
    list that receives, per realization, {stage: {"wall": seconds, "cpu": process CPU seconds,
    all threads}} (``products``: collecting them)."""
    seeds = [seeds] if isinstance(seeds, int | np.integer) else list(seeds)
    if not seeds:
        raise ValueError("no seeds given")
    for s in seeds:
        if isinstance(s, bool) or not isinstance(s, int | np.integer) or s < 0:
            raise ValueError(f"seeds are non-negative integers; got {s!r}")
    if patches is not None and patch is not None:
        raise ValueError("give patch or patches, not both")
    boxes = [_check_patch(p) for p in patches] if patches is not None else [_check_patch(patch)]
    if not boxes:
        raise ValueError("no patches given")
    preset = preset if isinstance(preset, Preset) else load_preset(preset)
    model = model if isinstance(model, Model) else load_model(model or preset.model)
    asked, need = _components(preset, components)
    reals = [Realization(int(seeds[0]), preset, model=model, kappa=kappa, patch=box, skip_vaegan=skip_vaegan,
                         threads=threads) for box in boxes]  # each box checked against the sky here
    reals[0].check()
    for seed in seeds:
        kappa_map = None
        for base in reals:
            real = base.for_seed(int(seed))
            real.workdir = MemoryWork(kappa_map)
            yield _run(real, asked, need, timings)
            kappa_map = real.workdir.kappa()


def _run(real: Realization, asked: list[str], need: list[str], timings: list | None) -> xr.Dataset:
    """Run the stages of ``real`` in its in-memory work (the kappa when not there yet) and collect
    the products ``need`` -> the Dataset of ``asked``."""
    opts, seconds = RunOptions(), {}
    for stage in IN_MEMORY_STAGES:
        if stage == "kappa" and "kappa" in real.workdir.arrays:
            continue
        t0, c0 = time.perf_counter(), time.process_time()
        STAGE_FUNCTIONS[stage](real, opts)
        free_after(stage, real.workdir)  # the bands once stitched, the raw maps once corrected
        seconds[stage] = {"wall": time.perf_counter() - t0, "cpu": time.process_time() - c0}
    t0, c0 = time.perf_counter(), time.process_time()
    geom = output_geometry(real)[2]
    writer = ArrayWriter(geom, need)
    write_shards(real, writer)
    attrs = {"mmdl_version": __version__, "seed": real.seed, "geometry": geom.attrs(), "frame": FRAME,
             **product_attrs(real)}
    ds = writer.dataset(attrs)
    for name in asked:
        source = products.component(name).derived_from
        if source is not None:
            src = products.by_key(source)
            ds[name] = derive(name, ds[src.component].sel(freq=src.frequency) if src.frequency
                              else ds[src.component])
    seconds["products"] = {"wall": time.perf_counter() - t0, "cpu": time.process_time() - c0}
    if timings is not None:
        timings.append(seconds)
    return ds[asked]
