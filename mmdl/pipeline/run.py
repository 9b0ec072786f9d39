"""Generate one realization: stages written to a work directory, resumable, then committed.

Stages (each recorded in ``work/state.json`` when complete; a rerun resumes at the first
incomplete one, and inside ``bands`` at the first missing band):

1. ``kappa``: Gaussian kappa from C_L^kk (or the user's map) on the preset's full-sky CAR grid;
2. ``bands``: one task per tile-row band (dask): tiles -> PIXGAN -> VAEGAN -> stitched rows;
3. ``stitch``: overlap-add of neighbouring bands into the raw 5-channel map;
4. ``corrections``: transfer functions (kappa, ksz, tsz), source corrections and the flux cut;
5. ``cmb``: unlensed T/E/B from the shipped spectra lensed by the network kappa;
6. ``products``: the six frequencies and the total maps, written shard by shard into the store
   (staged, verified, renamed) and recorded in the catalogue.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mmdl import __version__, products
from mmdl.geometry import fullsky_geometry, row_pixel_area, tiling_for
from mmdl.geometry.harmonics import car_alm
from mmdl.pipeline import bands as bandlib
from mmdl.pipeline.cmb import lensed_cmb
from mmdl.pipeline.corrections import (
    apply_kappa_mixing,
    apply_pixel_table,
    apply_transfer_1d,
    apply_transfer_2d,
    correct_source_rows,
)
from mmdl.pipeline.frequencies import block_indices, sources_at, tsz_at
from mmdl.pipeline.kappa import gaussian_kappa, read_kappa
from mmdl.pipeline.model import SMOOTH, load_model
from mmdl.pipeline.presets import Preset, load_preset
from mmdl.pipeline.seeds import layout_record
from mmdl.store import DEFAULT_RELEASE, STAGING, GroupWriter, MapGeometry, group_path, root_dir

STAGES = ("kappa", "bands", "stitch", "corrections", "cmb", "products")
NET = products.NETWORK_CHANNELS


def peak_rss_gb() -> float:
    """This process's peak resident memory [GiB] (VmHWM; ``getrusage`` where there is no /proc)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 2**20
    except OSError:
        import resource
        import sys

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # bytes on macOS, kB elsewhere
        return peak / 2**30 if sys.platform == "darwin" else peak / 2**20
    return float("nan")


def reset_peak_rss() -> None:
    """Restart this process's peak-RSS count (Linux ``clear_refs``), so a task measures its own peak."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        pass


@functools.lru_cache(maxsize=1)
def tune_allocator() -> bool:
    """Undo, once per process, dask's ``MALLOC_TRIM_THRESHOLD_=65536`` for its workers: setting it
    turns off glibc's adaptive mmap threshold, so every buffer above 128 kB is a fresh mmap and
    page-faulted again; band inference ran 1.6x slower for it (measured). Buffers below 32 MB come
    from the heap again, and the heap keeps up to 256 MB of free memory."""
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3
    return bool(libc.mallopt(m_mmap_threshold, 32 * 2**20) and libc.mallopt(m_trim_threshold, 256 * 2**20))


def set_threads(n: int | None) -> None:
    """Threads for torch, ducc0 and pixell (OpenMP) in this process: a dask worker's share of its
    host's cores, so that worker threads x library threads never exceed the cores."""
    if not n:
        return
    n = max(1, int(n))
    for var in ("OMP_NUM_THREADS", "DUCC0_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(n)
    import ducc0
    import torch

    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    # ducc0 sizes its default pool at import; calls that pass no thread count use that pool
    if hasattr(ducc0.misc, "resize_thread_pool") and ducc0.misc.thread_pool_size() != n:
        ducc0.misc.resize_thread_pool(n)


@dataclass
class Summary:
    seed: int
    stages: dict = field(default_factory=dict)  # stage -> {"seconds", "peak_rss_gb", "skipped"}
    path: str | None = None
    skipped: bool = False

    def table(self) -> str:
        lines = [f"seed {self.seed}: {'already committed' if self.skipped else self.path}"]
        for stage, rec in self.stages.items():
            tag = " (resumed: done before)" if rec.get("skipped") else ""
            lines.append(f"  {stage:<12} {rec['seconds']:8.1f} s   peak RSS {rec['peak_rss_gb']:.2f} GB{tag}")
        return "\n".join(lines)


@functools.lru_cache(maxsize=2)
def _runner(model_path: str, threads: int | None, batch_size: int, skip_vaegan: bool):
    model = load_model(model_path)
    run = model.runner(threads=threads, batch_size=batch_size)
    if skip_vaegan:
        run.vaegan = None
    return run


def _patch_selection(tiling, shape, wcs, patch):
    """(bands, cols, (y0, y1, xs)) covering an RA/Dec box plus one band/tile of margin."""
    from pixell import enmap

    ra0, ra1, dec0, dec1 = patch
    if not (-90 <= dec0 < dec1 <= 90):
        raise ValueError(f"patch declinations must satisfy -90 <= dec0 < dec1 <= 90; got {dec0}, {dec1}")
    ny, nx = shape
    ys = enmap.sky2pix(shape, wcs, np.radians([[dec0, dec1], [ra0, ra0]]))[0]
    y0, y1 = int(np.clip(np.ceil(min(ys) - 0.5), 0, ny - 1)), int(np.clip(np.floor(max(ys) + 0.5), 0, ny - 1)) + 1
    xa = enmap.sky2pix(shape, wcs, np.radians([[0.0, 0.0], [ra0, ra1]]))[1]
    width = round(np.mod(ra1 - ra0, 360.0) / abs(wcs.wcs.cdelt[0]))
    x_start = int(np.round(xa[1] if wcs.wcs.cdelt[0] < 0 else xa[0]))  # columns in the map's own order
    xs = np.mod(x_start + np.arange(width + 1), nx)
    s = tiling.stride
    b_lo = max((y0 - tiling.tile) // s, 0)
    b_hi = min(y1 // s + 1, tiling.rows - 1)
    bands = list(range(b_lo, b_hi + 1))
    smax = tiling.stretch[max(y0 - tiling.tile, 0):min(y1 + tiling.tile, ny)].max()
    reach = (tiling.tile - 1) / 2 * smax + tiling.tile * smax
    centres = tiling.centres()
    d = np.abs(np.mod(centres[:, None] - xs[None, :] + nx / 2, nx) - nx / 2).min(axis=1)
    cols = np.flatnonzero(d <= reach)
    return bands, cols, (y0, y1, xs, x_start)


def _kappa_identity(source, data) -> str:
    if source is None:
        return "gaussian"
    import zlib

    crc = zlib.crc32(memoryview(np.ascontiguousarray(data, np.float32)).cast("B"))
    return f"{source if isinstance(source, str | Path) else 'array'} (crc32 {crc:08x})"


LENS_BUDGET = 8e9  # [bytes] lensing band budget (``Realization.lens_band_rows``)


def lens_band_rows(nx: int, budget_bytes: float = LENS_BUDGET) -> int:
    """Rows lensed per call: pixell's lensing holds ~150 bytes per output pixel (measured: 17.0 GB
    peak for 2480 rows at 0.5'), kept within ``budget_bytes``. Each call also costs about one
    full-sky transform at lmax, so fewer, larger bands are faster."""
    return max(1, int(budget_bytes // (150 * nx)))


def memory_estimate(preset) -> float:
    """Peak memory of one seed's heaviest task [bytes] for a preset (name, file or ``Preset``), from
    the measured figures (docs/performance.md): ~0.4 GB of interpreter, torch and model, plus the
    lensing band (~100 B per output pixel) and pixell's full-sky lensing grid (~11 B per pixel).
    Demo: 2.0 GB (1.8 measured); paper: 16 GB (14.2 measured)."""
    p = preset if isinstance(preset, Preset) else load_preset(preset)
    ny, nx = fullsky_geometry(p.res_arcmin)[0]
    return 0.4e9 + min(lens_band_rows(nx), ny) * nx * 100.0 + 11.0 * ny * nx


class Realization:
    """One seed's run: preset, model, geometry, work directory and its state."""

    def __init__(self, seed: int, preset="demo", root=None, model=None, kappa=None, patch=None,
                 skip_vaegan: bool = False, release: str = DEFAULT_RELEASE, threads: int | None = None):
        self.seed = int(seed)
        if self.seed < 0:
            raise ValueError(f"seeds are non-negative integers; got {seed}")
        self.preset = preset if isinstance(preset, Preset) else load_preset(preset)
        self.model = load_model(model or self.preset.model)
        self._kappa_source = str(Path(kappa).resolve()) if isinstance(kappa, str | Path) else None
        self.root, self.release = root_dir(root), release
        self.shape, self.wcs = fullsky_geometry(self.preset.res_arcmin)
        self.tiling = tiling_for(self.shape, self.wcs, self.preset.tile, self.preset.overlap)
        self.kappa_input = None if kappa is None else read_kappa(kappa, self.shape, self.wcs, self.preset.lmax)
        self.patch = tuple(float(v) for v in patch) if patch is not None else None
        self.skip_vaegan = bool(skip_vaegan)
        self.threads = threads
        if self.patch:
            self.bands, self.cols, self.cut = _patch_selection(self.tiling, self.shape, self.wcs, self.patch)
        else:
            self.bands, self.cols, self.cut = list(range(self.tiling.rows)), None, None
        self.work = self.root / "store" / STAGING / f"work-{release}-{self.seed:05d}"
        self.identity = {"preset": self.preset.record(), "model": self.model.record(), "patch": self.patch,
                         "kappa": _kappa_identity(kappa, self.kappa_input),
                         "skip_vaegan": self.skip_vaegan, "mmdl_version": __version__}

    def for_seed(self, seed: int) -> Realization:
        """The same configuration for another seed (no files read again)."""
        import copy

        other = copy.copy(self)
        other.seed = int(seed)
        if other.seed < 0:
            raise ValueError(f"seeds are non-negative integers; got {seed}")
        other.work = self.root / "store" / STAGING / f"work-{self.release}-{other.seed:05d}"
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

    def memory_estimate(self) -> float:
        """Peak memory of this seed's heaviest task [bytes]; see :func:`memory_estimate`."""
        return memory_estimate(self.preset)

    def pending(self) -> list[str]:
        """Stages not yet recorded as done in the work directory (all of them when there is none)."""
        path = self.work / "state.json"
        if path.is_file():
            state = json.loads(path.read_text())
            if state.get("identity") == self.identity:
                return [s for s in STAGES if s not in state["done"]]
        return list(STAGES)

    def mark_done(self, stage: str) -> None:
        state = self._state()
        if stage not in state["done"]:
            state["done"].append(stage)
            self._save(state)

    def clean_partial(self) -> list[Path]:
        """Remove files half-written by a killed process in the work directory (temporary band and
        state files, zarr ``.partial`` chunks); call only while holding the seed's lease."""
        removed = []
        if self.work.is_dir():
            for p in self.work.rglob("*"):
                if p.is_file() and (p.name.endswith(".partial") or ".tmp" in p.name):
                    p.unlink(missing_ok=True)
                    removed.append(p)
        return removed

    def finish(self) -> None:
        shutil.rmtree(self.work, ignore_errors=True)

    # -- state
    def _state(self) -> dict:
        path = self.work / "state.json"
        if path.is_file():
            state = json.loads(path.read_text())
            if state.get("identity") == self.identity:
                return state
            shutil.rmtree(self.work)  # work of another configuration: start afresh
        self.work.mkdir(parents=True, exist_ok=True)
        state = {"identity": self.identity, "done": []}
        self._save(state)
        return state

    def _save(self, state):
        tmp = self.work / ".state.json.tmp"
        tmp.write_text(json.dumps(state, indent=1))
        os.replace(tmp, self.work / "state.json")

    def _array(self, name, shape=None, chunk_rows: int = 1080):
        """A work array: zarr, uncompressed, in 1080-row chunks (``shape`` given: created anew, zeros).

        Zarr rather than memory maps, so the maps pass through the page cache without being counted
        in (or pinned by) this process's resident memory."""
        import zarr

        path = str(self.work / f"{name}.zarr")
        if shape is None:
            return zarr.open_array(path, mode="r")
        chunks = tuple(1 for _ in shape[:-2]) + (min(chunk_rows, shape[-2]), shape[-1])
        return zarr.create_array(path, shape=shape, chunks=chunks, dtype="float32", compressors=None,
                                 fill_value=0.0, overwrite=True)

    def _channels(self, prefix, shape=None, chunk_rows: int = 1080):
        return [self._array(f"{prefix}_{name}", shape, chunk_rows) for name in NET]

    # -- stages
    def stage_kappa(self):
        # a memory map: band tasks read only their rows of it
        out = np.lib.format.open_memmap(self.work / "kappa.npy", mode="w+", dtype=np.float32, shape=self.shape)
        if self.kappa_input is not None:
            out[:] = self.kappa_input
        else:
            gaussian_kappa(self.seed, self.shape, self.wcs, self.preset.lmax, out=out)
        out.flush()

    def todo_bands(self) -> list[int]:
        return [b for b in self.bands if not bandlib.band_file(self.work, b).is_file()]

    def run_band(self, band: int, threads: int | None = None) -> dict:
        """Infer, stitch and save one band (a no-op when saved before); returns a small record."""
        threads = threads or self.threads
        kappa = np.load(self.work / "kappa.npy", mmap_mode="r")  # the band's rows only are read
        run = _runner(str(self.model.path), threads, self.preset.batch_size, self.skip_vaegan)
        return bandlib.infer_band(self.work, kappa, self.tiling, band, run, self.preset.stitch_smooth, self.cols)

    def stage_bands(self, client=None, progress=None):
        todo = self.todo_bands()
        if client is None:
            for b in todo:
                self.run_band(b)
                if progress:
                    progress(1)
        else:  # each task rebuilds this realization from its spec (paths only) and runs one band
            from dask.distributed import as_completed

            from mmdl.pipeline.cluster import worker_threads

            threads = {} if self.threads else worker_threads(client)
            spec = self.spec()
            futures = [client.submit(stage_task, spec, "band", b, threads, pure=False, retries=2) for b in todo]
            for _ in as_completed(futures):
                if progress:
                    progress(1)
            client.gather(futures)

    def stage_stitch(self):
        raw = self._channels("raw", self.shape, chunk_rows=self.tiling.stride)  # one chunk per band
        bandlib.assemble(self.work, self.tiling, self.bands, raw)
        if self.patch:  # outside the patch keep the input kappa, so lensing sees a full-sky field
            kappa = np.load(self.work / "kappa.npy", mmap_mode="r")
            y0, y1, xs, _ = self.cut
            inside = np.zeros(self.shape[1], bool)
            inside[xs] = True
            for a in range(0, self.shape[0], 1080):
                b = min(a + 1080, self.shape[0])
                rows = np.arange(a, b)
                keep = ((rows >= y0) & (rows < y1))[:, None] & inside[None, :]
                raw[0][a:b] = np.where(keep, raw[0][a:b], kappa[a:b])

    def stage_corrections(self):
        """Pixel tables, transfer functions, source corrections and the kappa mixing (in that order),
        streaming through the work arrays; only the 2-D Fourier filter (when the model has one)
        holds one full map and its FFT."""

        raw = self._channels("raw")
        out = self._channels("corrected", self.shape)
        geom = MapGeometry.car(self.shape, self.wcs)
        cal = self.model.calibration
        lmax = self.preset.lmax
        block = 1080
        for c, name in enumerate(NET):
            if name not in SMOOTH:
                continue
            has2d, has1d = f"tf2d_{name}_py" in cal, f"tf1d_{name}" in cal and f"mix_{name}_beta" not in cal
            src = raw[c]
            if f"pix_{name}_in" in cal:  # the pixel table first, as it was fitted on the raw maps
                for y0 in range(0, self.shape[0], block):
                    out[c][y0:y0 + block] = apply_pixel_table(raw[c][y0:y0 + block], cal[f"pix_{name}_in"],
                                                              cal[f"pix_{name}_out"])
                src = out[c]
            if has2d:
                out[c][:] = apply_transfer_2d(np.asarray(src[:]), cal[f"tf2d_{name}_py"], cal[f"tf2d_{name}_px"])
            if has1d:  # the analysis completes before the synthesis writes, so in place is safe
                apply_transfer_1d(out[c] if has2d else src, geom, cal[f"tf1d_{name}"], lmax, out=out[c])
            if src is raw[c] and not (has1d or has2d):
                for y0 in range(0, self.shape[0], block):
                    out[c][y0:y0 + block] = raw[c][y0:y0 + block]
        ic, ir = NET.index("cib"), NET.index("radio")

        def area(a, b):
            return row_pixel_area(self.shape, self.wcs, np.arange(a, b))[:, None]

        for y0 in range(0, self.shape[0], block):
            y1 = min(y0 + block, self.shape[0])
            out[ic][y0:y1], out[ir][y0:y1] = correct_source_rows(raw[ic], raw[ir], y0, y1, area,
                                                                 self.preset.flux_cut_mjy, cal)
        mixed = [c for c, name in enumerate(NET) if f"mix_{name}_beta" in cal]
        if mixed:
            kalm = car_alm(out[NET.index("kappa")], geom.shape, geom.wcs, lmax)
            for c in mixed:
                apply_kappa_mixing(out[c], kalm, geom, cal[f"mix_{NET[c]}_alpha"], cal[f"mix_{NET[c]}_beta"], lmax,
                                   out=out[c])

    def stage_cmb(self):
        """Lensed CMB on the output rows (the patch's, or the full sky in bands of <= 2 GB)."""
        kappa = self._array("corrected_kappa")
        geom = MapGeometry.car(self.shape, self.wcs)
        lmax = self.preset.lmax_cmb
        kalm = car_alm(kappa, geom.shape, geom.wcs, lmax)
        rows = (self.cut[0], self.cut[1]) if self.patch else (0, self.shape[0])
        out = self._array("cmb", (3, rows[1] - rows[0], self.shape[1]))
        lensed_cmb(self.seed, kalm, self.shape, self.wcs, lmax, out=out, rows=rows, band_rows=self.lens_band_rows())

    def lens_band_rows(self, budget_bytes: float = LENS_BUDGET) -> int:
        """Rows lensed per call (:func:`lens_band_rows`)."""
        return lens_band_rows(self.shape[1], budget_bytes)

    def stage_products(self, force=False, before_commit=None) -> Path:
        """Write the products shard by shard, verify, commit (``before_commit()`` is called first:
        the job runner checks its lease there) and record them in the catalogue."""
        from mmdl.catalog import commit

        corrected = self._channels("corrected")
        cmb = self._array("cmb")
        if self.patch:
            y0, y1, xs, x_start = self.cut
            shape = (y1 - y0, len(xs))
            wcs = self.wcs.deepcopy()
            wcs.wcs.crpix[1] -= y0
            wcs.wcs.crpix[0] -= x_start
        else:
            y0, xs = 0, None
            shape, wcs = self.shape, self.wcs

        def rows_of(arr, r0, r1, offset=y0):
            """Output rows r0:r1 of a full-sky-shaped array (``offset``: its first row in the output)."""
            out = np.asarray(arr[..., offset + r0:offset + r1, :])
            return out if xs is None else out[..., xs]

        geom = MapGeometry.car(shape, wcs)
        attrs = {"preset": self.preset.record(), "model": self.model.record(), "seed_layout": layout_record(),
                 "patch": self.patch, "kappa_input": self.identity["kappa"], "skip_vaegan": self.skip_vaegan}
        writer = GroupWriter(self.root, self.release, self.seed, geom, attrs=attrs, overwrite=force)
        full_area = row_pixel_area(self.shape, self.wcs)[:, None]
        try:
            for block, sl in enumerate(geom.shard_slices()):
                r0, r1 = sl[0].start, sl[0].stop
                k = rows_of(corrected[NET.index("kappa")], r0, r1)
                ksz = rows_of(corrected[NET.index("ksz")], r0, r1)
                tsz148 = rows_of(corrected[NET.index("tsz")], r0, r1)
                t = rows_of(cmb, r0, r1, offset=0)  # the cmb array holds the output rows only
                area = full_area[y0 + r0:y0 + r1]
                writer.write("kappa", k, rows=sl[0])
                writer.write("ksz", ksz, rows=sl[0])
                for i in range(3):
                    writer.write("cmb", t[i], index=i, rows=sl[0])
                src = {}
                for comp in ("cib", "radio"):
                    s148 = rows_of(corrected[NET.index(comp)], r0, r1)
                    alphas = block_indices(self.seed, comp, block, int(np.count_nonzero(s148)))
                    src[comp] = (s148, alphas)
                cut = self.preset.flux_cut_mjy if self.preset.flux_cut_all_frequencies else None
                for i, nu in enumerate(products.FREQUENCIES_GHZ):
                    tsz = tsz_at(tsz148, nu)
                    cib = sources_at(src["cib"][0], nu, src["cib"][1], area, cut)
                    radio = sources_at(src["radio"][0], nu, src["radio"][1], area, cut)
                    writer.write("tsz", tsz, index=i, rows=sl[0])
                    writer.write("cib", cib, index=i, rows=sl[0])
                    writer.write("radio", radio, index=i, rows=sl[0])
                    total = t[0] + ksz + tsz + cib + radio
                    writer.write("total", total, index=i, rows=sl[0])
            if before_commit is not None:
                before_commit()
            path = writer.commit()
        except BaseException:
            writer.abort()
            raise
        commit(self.root, self.release, self.seed, "car",
               provenance={"preset": self.preset.name, "model": self.model.name})
        return path

    def run(self, client=None, force=False, stop_after=None, progress=True) -> Summary:
        summary = Summary(self.seed)
        final = group_path(self.root, self.release, self.seed, "car")
        if final.exists() and not force:
            summary.skipped, summary.path = True, str(final)
            return summary
        state = self._state()
        bar = None
        for stage in STAGES:
            t0 = time.perf_counter()
            skipped = stage in state["done"]
            if not skipped:
                if progress:
                    from tqdm import tqdm

                    total = len(self.bands) if stage == "bands" else 1
                    bar = tqdm(total=total, desc=f"seed {self.seed} {stage}", unit="band" if stage == "bands" else "stage",
                               leave=False)
                if stage == "bands":
                    self.stage_bands(client, bar.update if bar else None)
                elif stage == "products":
                    summary.path = str(self.stage_products(force))
                else:
                    getattr(self, f"stage_{stage}")()
                if bar is not None:
                    bar.update(bar.total - bar.n)
                    bar.close()
                state["done"].append(stage)
                self._save(state)
            summary.stages[stage] = {"seconds": time.perf_counter() - t0, "peak_rss_gb": peak_rss_gb(),
                                     "skipped": skipped}
            if stop_after == stage:
                return summary
        shutil.rmtree(self.work, ignore_errors=True)
        return summary


@functools.lru_cache(maxsize=8)
def from_spec(spec: str) -> Realization:
    """Rebuild a realization from :meth:`Realization.spec` (cached per process)."""
    d = json.loads(spec)
    return Realization(d["seed"], Preset(**d["preset"]), d["root"], d["model"], d["kappa"], d["patch"],
                       d["skip_vaegan"], d["release"], d["threads"])


def stage_task(spec: str, stage: str, band: int | None = None, threads=None, force: bool = False,
               lease=None) -> dict:
    """One stage (or, for ``stage="band"``, one band) of one seed, as a dask task.

    ``threads``: {worker address: library threads} (see ``mmdl.pipeline.cluster.worker_threads``);
    ``lease``: (path, token) of the seed's lease, checked before the products are committed. Writes
    into the work directory and the store; returns a small record (seconds, peak RSS of the task,
    tiles, worker)."""
    worker = None
    try:
        from distributed import get_worker

        worker = get_worker()
    except (ImportError, ValueError):
        pass
    n = None
    if isinstance(threads, dict) and worker is not None:
        n = threads.get(worker.address)
        if n is None:  # a worker that joined after the plan was made
            n = max(1, (os.cpu_count() or 1) // max(1, worker.state.nthreads))
    elif isinstance(threads, int):
        n = threads
    real = from_spec(spec)
    tune_allocator()
    set_threads(real.threads or n)
    reset_peak_rss()
    t0 = time.perf_counter()
    rec = {"seed": real.seed, "stage": stage, "band": band, "tiles": 0}
    if stage == "band":
        out = real.run_band(band, real.threads or n)
        rec["tiles"] = 0 if out.get("skipped") else out.get("tiles", 0)
    elif stage == "products":
        check = None
        if lease is not None:
            from mmdl.pipeline.lease import LeaseLost, read_holder

            def check():
                holder = read_holder(Path(lease[0]))
                if not holder or holder.get("token") != lease[1]:
                    raise LeaseLost(f"seed {real.seed}: the lease was taken over by another job; not committing")
        rec["path"] = str(real.stage_products(force, before_commit=check))
    elif stage in STAGES and stage != "bands":
        getattr(real, f"stage_{stage}")()
    else:
        raise ValueError(f"unknown stage {stage!r}; valid: band, {', '.join(s for s in STAGES if s != 'bands')}")
    rec.update(seconds=time.perf_counter() - t0, peak_rss_gb=peak_rss_gb(),
               worker=worker.address if worker is not None else None, pid=os.getpid())
    return rec


def generate(seed: int, preset="demo", root=None, model=None, kappa=None, patch=None, skip_vaegan=False,
             release: str = DEFAULT_RELEASE, client=None, force=False, threads=None, stop_after=None,
             progress=True) -> Summary:
    """Generate, store and catalogue one realization; see :class:`Realization` and the module doc."""
    real = Realization(seed, preset, root, model, kappa, patch, skip_vaegan, release, threads)
    return real.run(client=client, force=force, stop_after=stop_after, progress=progress)

