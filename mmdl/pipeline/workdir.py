"""A seed's work: the stages' intermediate arrays, on disk (:class:`WorkDir`, with ``state.json``,
the record of which stages are done for which configuration, its *identity*) or in memory
(:class:`MemoryWork`, for ``mmdl.simulate``). The stages see only the interface the two share
(``kappa``, ``new_kappa``, ``has_band`` / ``save_band`` / ``load_band``, ``array``, ``channels``,
``channel``, ``cached``, ``drop``, ``drop_bands``, ``drop_channels``), so both run the same code on the same
values. Once a stage is done, the work no later stage reads is deleted (``run.free_after``: the
band files after the stitch, the raw network maps after the corrections): at 0.5' that is 29 GB and
19 GB of the ~110 GB a realization's work and products would otherwise hold at once.

A rerun with the same identity resumes at the first stage not recorded as done; a work directory
of another identity is discarded. Work arrays are uncompressed zarr in 1080-row chunks rather
than memory maps, so maps pass through the page cache without being counted in (or pinned by)
the process's resident memory.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import zarr

from mmdl.products import NETWORK_CHANNELS

CHUNK_ROWS = 1080


class WorkDir:
    """The work directory ``path`` of one seed; ``stages``: all stage names, in order."""

    def __init__(self, path: Path, identity: dict, stages: tuple[str, ...]):
        # the identity as state.json holds it (tuples become lists), so that a rerun's compares equal
        self.path, self.identity, self.stages = Path(path), json.loads(json.dumps(identity)), tuple(stages)

    # -- state
    def state(self) -> dict:
        """The recorded state ({"identity", "done"}); creates the directory (and discards one of
        another configuration) when needed."""
        path = self.path / "state.json"
        if path.is_file():
            state = json.loads(path.read_text())
            if state.get("identity") == self.identity:
                return state
            shutil.rmtree(self.path)  # work of another configuration: start afresh
        self.path.mkdir(parents=True, exist_ok=True)
        state = {"identity": self.identity, "done": []}
        self.save(state)
        return state

    def save(self, state: dict) -> None:
        tmp = self.path / ".state.json.tmp"
        tmp.write_text(json.dumps(state, indent=1))
        os.replace(tmp, self.path / "state.json")

    def pending(self) -> list[str]:
        """Stages not yet recorded as done (all of them when there is no state of this identity)."""
        path = self.path / "state.json"
        if path.is_file():
            state = json.loads(path.read_text())
            if state.get("identity") == self.identity:
                return [s for s in self.stages if s not in state["done"]]
        return list(self.stages)

    def mark_done(self, stage: str) -> None:
        state = self.state()
        if stage not in state["done"]:
            state["done"].append(stage)
            self.save(state)

    def clean_partial(self) -> list[Path]:
        """Remove files half-written by a killed process (temporary band and state files, zarr
        ``.partial`` chunks); call only while holding the seed's lease."""
        removed = []
        if self.path.is_dir():
            for p in self.path.rglob("*"):
                if p.is_file() and (p.name.endswith(".partial") or ".tmp" in p.name):
                    p.unlink(missing_ok=True)
                    removed.append(p)
        return removed

    def remove(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)

    # -- arrays
    def array(self, name: str, shape=None, chunk_rows: int = CHUNK_ROWS, dtype: str = "float32"):
        """The work array ``name`` (zarr, float32 unless ``dtype``): read-only, or with ``shape``
        created anew as zeros."""
        path = str(self.path / f"{name}.zarr")
        if shape is None:
            return zarr.open_array(path, mode="r")
        chunks = tuple(1 for _ in shape[:-2]) + (min(chunk_rows, shape[-2]), shape[-1])
        return zarr.create_array(path, shape=shape, chunks=chunks, dtype=dtype, compressors=None,
                                 fill_value=0, overwrite=True)

    def drop(self, name: str) -> None:
        """Delete the work array ``name`` (once no later step reads it)."""
        shutil.rmtree(self.path / f"{name}.zarr", ignore_errors=True)

    def channels(self, prefix: str, shape=None, chunk_rows: int = CHUNK_ROWS) -> list:
        """One work array per network channel (``NETWORK_CHANNELS`` order): ``<prefix>_<channel>``."""
        return [self.array(f"{prefix}_{name}", shape, chunk_rows) for name in NETWORK_CHANNELS]

    def channel(self, prefix: str, name: str):
        """The read-only work array of one channel, ``<prefix>_<name>``."""
        return self.array(f"{prefix}_{name}")

    @property
    def kappa_path(self) -> Path:
        """The input kappa (a .npy memory map: band tasks read only their rows)."""
        return self.path / "kappa.npy"

    def new_kappa(self, shape, fill) -> None:
        """Create the input kappa map (float32 ``shape``, a memory map) and ``fill(map)`` it."""
        out = np.lib.format.open_memmap(self.kappa_path, mode="w+", dtype=np.float32, shape=tuple(shape))
        fill(out)
        out.flush()

    def kappa(self) -> np.ndarray:
        """The input kappa, read-only (a memory map: only the rows read are loaded)."""
        return np.load(self.kappa_path, mmap_mode="r")

    # -- bands
    def band_path(self, band: int) -> Path:
        return self.path / "bands" / f"band_{band:05d}.npz"

    def has_band(self, band: int) -> bool:
        return self.band_path(band).is_file()

    def save_band(self, band: int, parts: dict) -> None:
        """Save one band's arrays (written to a temporary file, then renamed into place)."""
        path = self.band_path(band)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.npz")
        np.savez(tmp, **parts)
        os.replace(tmp, path)

    def load_band(self, band: int) -> dict:
        with np.load(self.band_path(band)) as f:
            return {k: f[k] for k in f.files}

    # -- freeing what no later stage reads
    def drop_bands(self) -> None:
        """Delete the band files (once the stitch stage has assembled them)."""
        shutil.rmtree(self.path / "bands", ignore_errors=True)

    def drop_channels(self, prefix: str) -> None:
        """Delete the work arrays ``<prefix>_<channel>`` (once no later stage reads them)."""
        for name in NETWORK_CHANNELS:
            self.drop(f"{prefix}_{name}")

    def cached(self, key, compute):
        """``compute()``: a work directory keeps no values between stages (they may run in other
        processes)."""
        return compute()


class MemoryWork:
    """A seed's work held in memory: the interface of :class:`WorkDir` on numpy arrays, with no
    files, state or resumption; ``cached`` keeps values (e.g. the corrected kappa's alm) for the
    stages that follow."""

    def __init__(self, kappa: np.ndarray | None = None):
        self.arrays: dict[str, np.ndarray] = {}
        self.bands: dict[int, dict] = {}
        self.values: dict = {}
        if kappa is not None:
            self.arrays["kappa"] = kappa

    def new_kappa(self, shape, fill) -> None:
        self.arrays["kappa"] = np.zeros(shape, np.float32)
        fill(self.arrays["kappa"])

    def kappa(self) -> np.ndarray:
        return self.arrays["kappa"]

    def has_band(self, band: int) -> bool:
        return band in self.bands

    def save_band(self, band: int, parts: dict) -> None:
        self.bands[band] = parts

    def load_band(self, band: int) -> dict:
        return self.bands[band]

    def drop_bands(self) -> None:
        self.bands.clear()

    def drop_channels(self, prefix: str) -> None:
        for name in NETWORK_CHANNELS:
            self.drop(f"{prefix}_{name}")

    def array(self, name: str, shape=None, chunk_rows: int = CHUNK_ROWS,
              dtype: str = "float32") -> np.ndarray:
        if shape is not None:
            self.arrays[name] = np.zeros(shape, dtype)
        return self.arrays[name]

    def drop(self, name: str) -> None:
        self.arrays.pop(name, None)

    def channels(self, prefix: str, shape=None, chunk_rows: int = CHUNK_ROWS) -> list:
        return [self.array(f"{prefix}_{name}", shape) for name in NETWORK_CHANNELS]

    def channel(self, prefix: str, name: str) -> np.ndarray:
        return self.arrays[f"{prefix}_{name}"]

    def cached(self, key, compute):
        """The value of ``key``, from ``compute()`` the first time."""
        if key not in self.values:
            self.values[key] = compute()
        return self.values[key]
