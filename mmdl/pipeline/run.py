"""Generate one realization: the stages in order, each resumable, the products committed last.

The stage table (name -> function, in order); each function takes the :class:`Realization` and
the run's :class:`RunOptions`, reads and writes its work directory (``mmdl.pipeline.workdir``):

==============  ====================================  ==============================================
stage           function                              what it does
==============  ====================================  ==============================================
``kappa``       ``kappa.write_kappa``                 Gaussian kappa from C_L^kk (or the user's map)
``bands``       ``bands.infer_bands``                 per tile-row band: tiles -> PIXGAN -> VAEGAN
``stitch``      ``bands.assemble_raw``                overlap-add of the bands: raw 5-channel maps
``corrections`` ``corrections.correct_maps``          the model's calibrated corrections, flux cut
``cmb``         ``cmb.write_lensed_cmb``              unlensed T/E/B lensed by the corrected kappa
``products``    ``products.write_products``           the 29 products into the store and catalogue
==============  ====================================  ==============================================

Each stage is recorded in ``state.json`` when complete; a rerun resumes at the first incomplete
one, and inside ``bands`` at the first missing band. Nothing is visible in the store or the
catalogue before the products are verified and committed.

A run works on its seed only under the seed's lease (``mmdl.pipeline.lease``), the one bulk jobs
take: a second run of the seed waits or says who holds it; the holder first removes what a killed
run of the seed left (staging groups, half-written work files). The model is checked against the
preset (``model.check_model``) before the lease is taken and before any stage.
"""

from __future__ import annotations

import functools
import json
import sys
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mmdl import __version__
from mmdl.catalog import commit, record_path
from mmdl.geometry import fullsky_geometry, patch_selection, tiling_for
from mmdl.geometry.tiles import column_layout
from mmdl.pipeline.bands import assemble_raw, check_tile_extraction, infer_bands, run_band, todo_bands
from mmdl.pipeline.cmb import LENS_OPTIONAL, lensing_memory, write_lensed_cmb
from mmdl.pipeline.corrections import correct_maps
from mmdl.pipeline.kappa import read_kappa, write_kappa
from mmdl.pipeline.lease import DEFAULT_TIMEOUT, fs_now, held
from mmdl.pipeline.model import Model, check_model, load_model
from mmdl.pipeline.presets import Preset, load_preset
from mmdl.pipeline.process import peak_rss_gb, reset_peak_rss
from mmdl.pipeline.products import shard_count, stored_components, write_products
from mmdl.pipeline.workdir import WorkDir
from mmdl.store import DEFAULT_RELEASE, STAGING, MapGeometry, clean_seed_staging, group_path, root_dir

STAGE_TABLE = (
    ("kappa", write_kappa),
    ("bands", infer_bands),
    ("stitch", assemble_raw),
    ("corrections", correct_maps),
    ("cmb", write_lensed_cmb),
    ("products", write_products),
)
STAGES = tuple(name for name, _ in STAGE_TABLE)
STAGE_FUNCTIONS = dict(STAGE_TABLE)
def free_after(stage: str, work) -> None:
    """Delete what of ``work`` no stage after ``stage`` reads, once it is done: the band files after
    the stitch, the raw network maps after the corrections (a WorkDir or a MemoryWork)."""
    if stage == "stitch":
        work.drop_bands()
    elif stage == "corrections":
        work.drop_channels("raw")


@dataclass
class RunOptions:
    """What a run passes to its stages: a dask ``client`` for the bands (None: this process),
    ``force`` (replace a committed group), ``before_commit()`` (called just before the products
    are committed), ``progress(n)`` (n more bands, or product shards, done), ``materialize`` (store
    the maps computed on read too, in the same commit)."""

    client: Any = None
    force: bool = False
    before_commit: Any = None
    progress: Any = None
    materialize: bool = False


@dataclass
class Summary:
    seed: int
    # stage -> {"seconds", "peak_rss_gb" (the stage's own peak on Linux, VmHWM reset at its start), "skipped"}
    stages: dict = field(default_factory=dict)
    path: str | None = None
    skipped: bool = False
    notes: list = field(default_factory=list)  # what the run tidied first, in words

    def table(self) -> str:
        lines = [f"seed {self.seed}: {'already committed' if self.skipped else self.path}"]
        lines += [f"  ({note})" for note in self.notes]
        for stage, rec in self.stages.items():
            tag = " (resumed: done before)" if rec.get("skipped") else ""
            lines.append(f"  {stage:<12} {rec['seconds']:8.1f} s   peak RSS {rec['peak_rss_gb']:.2f} GB{tag}")
        return "\n".join(lines)


def _kappa_identity(source, data) -> str:
    if source is None:
        return "gaussian"
    crc = zlib.crc32(memoryview(np.ascontiguousarray(data, np.float32)).cast("B"))
    return f"{source if isinstance(source, str | Path) else 'array'} (crc32 {crc:08x})"


def memory_estimate(preset) -> float:
    """Peak memory of one seed's heaviest task [bytes] for a preset (name, file or ``Preset``), from
    the measured figures (docs/performance.md): ~1.1 GB of interpreter, torch, model and the
    corrected kappa's preparation (session 11's full run: the cmb stage 16.93 GB against the lone
    stage's 15.85), plus the lensing stage of its backend (``cmb.lensing_memory``: the full-sky alm
    and grid and one band, and the unlensed maps and phi when the preset asks for them). Paper:
    20.6 GB (ducc0, 3 calls; the lone stage measured 19.4, and 19.42 in session 14's full run),
    15.4 GB (pixell; 14.2 measured)."""
    p = preset if isinstance(preset, Preset) else load_preset(preset)
    optional = bool(set(LENS_OPTIONAL) & set(p.optional_products))
    return 1.1e9 + lensing_memory(fullsky_geometry(p.res_arcmin)[0], p.lensing_backend, optional)


class Realization:
    """One seed's configuration: preset, model, geometry and tiling, patch, work directory."""

    def __init__(self, seed: int, preset="demo", root=None, model=None, kappa=None, patch=None,
                 skip_vaegan: bool = False, release: str = DEFAULT_RELEASE, threads: int | None = None):
        self.seed = _check_seed(seed)
        self.preset = preset if isinstance(preset, Preset) else load_preset(preset)
        self.model = model if isinstance(model, Model) else load_model(model or self.preset.model)
        self._kappa_source = str(Path(kappa).resolve()) if isinstance(kappa, str | Path) else None
        self.root, self.release = root_dir(root), release
        self.shape, self.wcs = fullsky_geometry(self.preset.res_arcmin)
        # the WCS as the store records it (rebuilt from its FITS header): the harmonic analyses of
        # the corrections and the lensing use it, so that they equal those of the stored maps
        self.stored_wcs = MapGeometry.car(self.shape, self.wcs).wcs
        self.tiling = tiling_for(self.shape, self.wcs, self.preset.tile, self.preset.overlap,
                                 columns=column_layout(self.preset.tile_extraction))
        self.kappa_input = None
        if kappa is not None:
            self.kappa_input = read_kappa(kappa, self.shape, self.wcs, self.preset.lmax)
        self.patch = canonical_patch(patch)
        self.skip_vaegan = bool(skip_vaegan)
        self.threads = threads
        if self.patch:
            self.bands, self.cols, self.cut = patch_selection(self.tiling, self.shape, self.wcs, self.patch)
        else:
            self.bands, self.cols, self.cut = list(range(self.tiling.rows)), None, None
        self.identity = {"preset": self.preset.record(), "model": self.model.record(), "patch": self.patch,
                         "kappa": _kappa_identity(kappa, self.kappa_input),
                         "skip_vaegan": self.skip_vaegan, "mmdl_version": __version__}
        self.workdir = self._workdir()

    def _workdir(self) -> WorkDir:
        path = self.root / "store" / STAGING / f"work-{self.release}-{self.seed:05d}"
        return WorkDir(path, self.identity, STAGES)

    def for_seed(self, seed: int) -> Realization:
        """The same configuration for another seed (no files read again)."""
        other = object.__new__(Realization)
        other.__dict__.update(self.__dict__)
        other.seed = _check_seed(seed)
        other.workdir = other._workdir()
        return other

    def spec(self) -> str:
        """This realization as a small JSON text (preset values, absolute paths), from which
        :func:`from_spec` rebuilds it in another process: what dask tasks ship instead of maps."""
        if self.kappa_input is not None and self._kappa_source is None:
            raise ValueError("a kappa given as an array cannot be shipped to dask workers; pass a file")
        return json.dumps({"seed": self.seed, "preset": self.preset.record(), "root": str(self.root),
                           "model": str(self.model.path), "kappa": self._kappa_source, "patch": self.patch,
                           "skip_vaegan": self.skip_vaegan, "release": self.release, "threads": self.threads},
                          sort_keys=True)

    def __reduce__(self):  # pickled (for a dask worker) as its spec, never as maps
        return from_spec, (self.spec(),)

    @property
    def n_tiles(self) -> int:
        """Tiles the networks run on for this realization (its bands' columns, or a patch's)."""
        if self.cols is not None:
            return sum(len(self.cols[b]) for b in self.bands)
        return sum(self.tiling.columns(b) for b in self.bands)

    def memory_estimate(self) -> float:
        """Peak memory of this seed's heaviest task [bytes]; see :func:`memory_estimate`."""
        return memory_estimate(self.preset)

    def todo_bands(self) -> list[int]:
        return todo_bands(self)

    def run_band(self, band: int, threads: int | None = None) -> dict:
        """Infer, stitch and save one band (a no-op when saved before); returns a small record."""
        return run_band(self, band, threads or self.threads)

    def run_stage(self, stage: str, force: bool = False, before_commit=None, client=None, progress=None,
                  materialize: bool = False):
        """Run one stage by name (``STAGES``); ``products`` returns the committed group's path."""
        if stage not in STAGE_FUNCTIONS:
            raise ValueError(f"unknown stage {stage!r}; valid: {', '.join(STAGES)}")
        opts = RunOptions(client=client, force=force, before_commit=before_commit, progress=progress,
                          materialize=materialize)
        return STAGE_FUNCTIONS[stage](self, opts)

    def check(self) -> None:
        """Refuse, before any work, a model that cannot run on this preset (``check_model``: its
        checkpoints load, its networks fit the preset's tile, its calibration the map) or whose
        calibration was fitted in another tile-extraction mode."""
        check_model(self.model, self.preset.tile, self.shape)
        check_tile_extraction(self)

    def committed(self, since: float | None = None) -> bool:
        """The seed's CAR group is in the store (with ``since``: committed at or after that
        filesystem time [s])."""
        final = group_path(self.root, self.release, self.seed, "car")
        if not (final / "zarr.json").is_file():
            return False
        return since is None or final.stat().st_mtime >= since - 1

    def clean_killed(self) -> list[str]:
        """Remove what a killed run of this seed left: its staging groups and half-written work
        files. Call only holding the seed's lease; returns what was removed, in words."""
        groups = [p for p in clean_seed_staging(self.root, self.release, self.seed, "car")
                  if p.name.endswith(".zarr")]
        partial = self.workdir.clean_partial()
        notes = [f"removed {len(groups)} staging group(s) a killed run left"] if groups else []
        return notes + ([f"removed {len(partial)} half-written work file(s)"] if partial else [])

    def tidy_committed(self) -> list[str]:
        """For a committed seed, what a run killed between its commit and its cleanup left: the
        catalogue record written when missing, the work directory and staging groups removed. Call
        only holding the seed's lease; returns what was done, in words."""
        notes = self.clean_killed()
        if not record_path(self.root, self.release, self.seed, "car").is_file():
            commit(self.root, self.release, self.seed, "car", components=stored_components(self.preset),
                   provenance={"preset": self.preset.name, "model": self.model.name})
            notes.append("catalogue record restored")
        if self.workdir.path.exists():
            self.workdir.remove()
            notes.append("work directory removed")
        return notes

    def raw_maps(self, progress=False) -> np.ndarray:
        """The stitched network maps (5, ny, nx) before any correction, running the seed up to its
        stitch stage. A work directory that went past the corrections (which frees them) is redone:
        call it where no other run of the seed is under way (calibration's, diagnostics' own roots)."""
        if "corrections" in self.workdir.state()["done"]:
            self.workdir.remove()
        self.run(stop_after="stitch", progress=progress)
        return np.stack([np.asarray(a[:]) for a in self.workdir.channels("raw")])

    def run(self, client=None, force=False, stop_after=None, progress=True, wait=False,
            lease_timeout: float = DEFAULT_TIMEOUT, materialize: bool = False) -> Summary:
        """Every pending stage in order, under the seed's lease (see the module doc): held by another
        live run, :class:`~mmdl.pipeline.lease.SeedHeld` naming it, or with ``wait`` once that run
        ends (``lease_timeout`` [s]: a heartbeat older than this is a dead holder's). A committed seed
        is skipped unless ``force``, and even then when committed while this run waited."""
        self.check()
        say = (lambda message: tqdm.write(message, file=sys.stderr)) if progress else None
        summary = Summary(self.seed)
        staging = self.root / "store" / STAGING
        staging.mkdir(parents=True, exist_ok=True)
        started = fs_now(staging)
        with held(self.root, self.release, self.seed, f"generate --seed {self.seed}", wait=wait,
                  timeout=lease_timeout, log=say) as lease:
            if self.committed(since=started if force else None):
                summary.skipped = True
                summary.path = str(group_path(self.root, self.release, self.seed, "car"))
                summary.notes = self.tidy_committed()
                return summary
            summary.notes = self.clean_killed()
            state = self.workdir.state()
            for stage in STAGES:
                t0 = time.perf_counter()
                reset_peak_rss()  # each stage's own peak (Linux), not the process's so far
                skipped = stage in state["done"]
                if not skipped:
                    lease.check()
                    bar = None
                    if progress:
                        steps, unit = {"bands": (len(self.bands), "band"),
                                       "products": (shard_count(self), "shard")}.get(stage, (1, "stage"))
                        bar = tqdm(total=steps, desc=f"seed {self.seed} {stage}", unit=unit, leave=False)
                    out = self.run_stage(stage, force=force, before_commit=lease.check, client=client,
                                         progress=bar.update if bar else None, materialize=materialize)
                    if stage == "products":
                        summary.path = str(out)
                    if bar is not None:
                        bar.update(bar.total - bar.n)
                        bar.close()
                    state["done"].append(stage)
                    self.workdir.save(state)
                free_after(stage, self.workdir)  # after a resumed stage too: a run killed before freeing
                summary.stages[stage] = {"seconds": time.perf_counter() - t0, "peak_rss_gb": peak_rss_gb(),
                                         "skipped": skipped}
                if stop_after == stage:
                    return summary
            self.workdir.remove()
        return summary


def canonical_patch(patch) -> list[float] | None:
    """The box (ra0, ra1, dec0, dec1) [deg] as a list of 4 floats (None: full sky), the one form
    the identity, the spec and ``state.json`` hold, so that a JSON round trip compares equal."""
    if patch is None:
        return None
    box = [float(v) for v in patch]
    if len(box) != 4 or not all(np.isfinite(box)):
        raise ValueError(f"a patch is 4 finite numbers (ra0, ra1, dec0, dec1) [deg]; got {patch!r}")
    return box


def _check_seed(seed) -> int:
    if int(seed) < 0:
        raise ValueError(f"seeds are non-negative integers; got {seed}")
    return int(seed)



@functools.lru_cache(maxsize=8)
def from_spec(spec: str) -> Realization:
    """Rebuild a realization from :meth:`Realization.spec` (cached per process)."""
    d = json.loads(spec)
    return Realization(d["seed"], Preset(**d["preset"]), d["root"], d["model"], d["kappa"], d["patch"],
                       d["skip_vaegan"], d["release"], d["threads"])


def generate(seed: int, preset="demo", root=None, model=None, kappa=None, patch=None, skip_vaegan=False,
             release: str = DEFAULT_RELEASE, client=None, force=False, threads=None, stop_after=None,
             progress=True, wait=False, lease_timeout: float = DEFAULT_TIMEOUT, materialize: bool = False
             ) -> Summary:
    """Generate, store and catalogue one realization; see :class:`Realization`, :meth:`Realization.run`
    and the module doc."""
    real = Realization(seed, preset, root, model, kappa, patch, skip_vaegan, release, threads)
    return real.run(client=client, force=force, stop_after=stop_after, progress=progress, wait=wait,
                    lease_timeout=lease_timeout, materialize=materialize)
