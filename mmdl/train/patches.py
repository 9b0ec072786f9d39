"""Primary patch datasets: random square patches of the equatorial band of training skies.

A dataset is one Zarr group::

    <name>.zarr/
        train, validation, test       (N, 5, T, T) float32, channels [kappa, ksz, tsz, cib, radio]
                                      at 148 GHz in uK_CMB (kappa dimensionless), sources cut at 7 mJy
        train_index, ...              (N, 3) int32: sky number, first row, first column in the band
        attrs: provenance (source, skies, resolution, band, seed, counts), "normalization"
               (the paper's table form, from the validation split), "complete"

Patches of a split are distinct positions of its sky's band (the three splits never share a
position); positions are drawn per sky from ``SeedSequence([seed, sky])``, so a dataset is
reproducible from its attributes. The group is written as ``<name>.zarr.partial`` with a per-sky
checkpoint, and renamed into place when complete: nothing partial is ever at the final path, and a
killed run resumes at its first unfinished sky.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import zarr
from tqdm import tqdm

from mmdl import __version__, products
from mmdl.geometry import fullsky_geometry, row_dec
from mmdl.sky import normalize
from mmdl.sky.normalization import NormParams

SPLITS = ("train", "validation", "test")
PAPER_COUNTS = {"train": 200_000, "validation": 30_000, "test": 30_000}
LOG_CHANNELS = ("tsz", "cib", "radio")
CHANNELS = products.NETWORK_CHANNELS


def equatorial_rows(shape, wcs, dec_max_deg: float) -> slice:
    """Rows of a CAR geometry with |dec| < dec_max_deg."""
    rows = np.flatnonzero(np.abs(np.degrees(row_dec(shape, wcs))) < dec_max_deg)
    return slice(int(rows[0]), int(rows[-1]) + 1)


def band_geometry(res_arcmin: float, dec_max_deg: float = 10.0):
    """(shape, wcs) of the rows of the full-sky CAR grid at ``res_arcmin`` with |dec| < dec_max_deg."""
    shape, wcs = fullsky_geometry(res_arcmin)
    rows = equatorial_rows(shape, wcs, dec_max_deg)
    band_wcs = wcs.deepcopy()
    band_wcs.wcs.crpix[1] -= rows.start
    return (rows.stop - rows.start, shape[1]), band_wcs


def per_sky_counts(total: int, n_skies: int) -> list[int]:
    """``total`` split as evenly as possible over skies (the first ones take the remainder)."""
    base, extra = divmod(int(total), n_skies)
    return [base + (i < extra) for i in range(n_skies)]


def draw_positions(seed: int, sky: int, counts: dict, band_rows: int, nx: int, tile: int) -> dict:
    """Distinct (row, col) corners per split for one sky: {split: (n, 2) int}. Columns wrap in RA."""
    ny_valid = band_rows - tile + 1
    if ny_valid < 1:
        raise ValueError(f"the band has {band_rows} rows, fewer than one {tile}-pixel patch")
    need = sum(counts.values())
    if need > ny_valid * nx:
        raise ValueError(f"{need} distinct patches asked of a band with {ny_valid * nx} positions")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(sky)]))
    flat = rng.choice(ny_valid * nx, size=need, replace=False)
    out, start = {}, 0
    for split in SPLITS:
        n = counts.get(split, 0)
        sel = flat[start:start + n]
        out[split] = np.stack([sel // nx, sel % nx], axis=1)
        start += n
    return out


def cut_patches(band: np.ndarray, corners: np.ndarray, tile: int) -> np.ndarray:
    """(n, C, T, T) patches of a (C, rows, nx) band at (row, col) corners, wrapping in RA."""
    nx = band.shape[-1]
    out = np.empty((len(corners), band.shape[0], tile, tile), np.float32)
    cols = np.arange(tile)
    for i, (y, x) in enumerate(corners):
        out[i] = band[:, y:y + tile][:, :, (x + cols) % nx]
    return out


def prepare_patches(out, sky_for, skies, counts=None, tile: int = 128, res_arcmin: float = 0.5,
                    dec_max_deg: float = 10.0, seed: int = 0, source: str = "", progress: bool = True
                    ) -> Path:
    """Write a patch dataset to ``out`` (a ``.zarr`` path).

    ``sky_for(*key) -> (5, rows, nx)`` gives the band of one training sky, for each key of ``skies``:
    (psi, theta) rotations of S10 (see :func:`mmdl.train.s10.rotated_sky`), or e.g. (seed, psi, theta)
    of mock skies; ``counts`` the patches per split (all skies together, spread evenly)."""
    counts = dict(PAPER_COUNTS if counts is None else counts)
    unknown = set(counts) - set(SPLITS)
    if unknown:
        raise ValueError(f"unknown split(s) {sorted(unknown)}; valid: {', '.join(SPLITS)}")
    out = Path(out)
    if out.suffix != ".zarr":
        raise ValueError(f"a patch dataset is a .zarr directory; got {out}")
    if out.exists():
        raise FileExistsError(f"{out} exists; remove it or choose another name")
    shape, _ = band_geometry(res_arcmin, dec_max_deg)
    per_rot = {s: per_sky_counts(counts.get(s, 0), len(skies)) for s in SPLITS}
    # the first sky takes the most patches: if its draw is possible, every one is (checked before any sky)
    draw_positions(seed, 0, {s: per_rot[s][0] for s in SPLITS}, shape[0], shape[1], tile)
    provenance = {"source": source, "skies": [list(r) for r in skies], "tile": tile,
                  "res_arcmin": res_arcmin, "dec_max_deg": dec_max_deg, "seed": seed, "counts": counts,
                  "channels": list(CHANNELS), "units": {c: products.component(c).units for c in CHANNELS},
                  "flux_cut_mjy_148": 7.0, "mmdl_version": __version__}
    partial = out.with_name(out.name + ".partial")
    if partial.exists():
        group = zarr.open_group(str(partial), mode="r+")
        if group.attrs.get("provenance") != json.loads(json.dumps(provenance)):
            raise ValueError(f"{partial} holds an unfinished dataset of another configuration; remove it")
    else:
        group = zarr.open_group(str(partial), mode="w")
        for s in SPLITS:
            n = counts.get(s, 0)
            group.create_array(s, shape=(n, 5, tile, tile), chunks=(max(1, min(n, 32)), 5, tile, tile),
                               dtype="float32", fill_value=np.nan)
            group.create_array(f"{s}_index", shape=(n, 3), chunks=(max(1, n), 3), dtype="int32",
                               fill_value=-1)
        group.attrs.update({"provenance": provenance, "done_skies": 0, "complete": False})
    done = int(group.attrs["done_skies"])
    bar = None
    if progress:
        bar = tqdm(total=len(skies), initial=done, desc="skies", unit="sky")
    offsets = {s: sum(per_rot[s][:done]) for s in SPLITS}
    for r in range(done, len(skies)):
        band = sky_for(*skies[r])
        if band.shape != (5,) + shape:
            raise ValueError(f"training sky {skies[r]}: band of shape {band.shape}, expected {(5,) + shape}")
        corners = draw_positions(seed, r, {s: per_rot[s][r] for s in SPLITS}, shape[0], shape[1], tile)
        for s in SPLITS:
            n = per_rot[s][r]
            if n == 0:
                continue
            a = offsets[s]
            group[s][a:a + n] = cut_patches(band, corners[s], tile)
            group[f"{s}_index"][a:a + n] = np.column_stack([np.full(n, r), corners[s]]).astype(np.int32)
            offsets[s] += n
        group.attrs["done_skies"] = r + 1
        if bar:
            bar.update(1)
    if bar:
        bar.close()
    if counts.get("validation", 0):
        table = normalization_stats(group["validation"])
        group.attrs["normalization"] = {k: vars(v) for k, v in table.items()}
    group.attrs["complete"] = True
    os.replace(partial, out)
    return out


def normalization_stats(patches, block: int = 1024) -> dict[str, NormParams]:
    """The paper's normalisation table from (N, 5, T, T) patches, streaming in blocks: for tsz, cib,
    radio the log scale s is the raw std and v -> sign(v) ln(1 + |v|/s); then mean and std of v."""
    n = patches.shape[0]

    def moments(fn):
        s1 = np.zeros(5)
        s2 = np.zeros(5)
        for a in range(0, n, block):
            x = fn(np.asarray(patches[a:a + block], np.float64))
            s1 += x.sum(axis=(0, 2, 3))
            s2 += (x**2).sum(axis=(0, 2, 3))
        count = n * patches.shape[2] * patches.shape[3]
        mean = s1 / count
        return mean, np.sqrt(np.maximum(s2 / count - mean**2, 0.0))

    _, raw_std = moments(lambda x: x)
    scale = np.array([raw_std[c] if name in LOG_CHANNELS else np.nan for c, name in enumerate(CHANNELS)])

    def logged(x):
        for c, name in enumerate(CHANNELS):
            if name in LOG_CHANNELS:
                x[:, c] = np.sign(x[:, c]) * np.log1p(np.abs(x[:, c]) / scale[c])
        return x

    mean, std = moments(logged)
    return {name: NormParams(log_scale=float(scale[c]) if name in LOG_CHANNELS else None,
                             mean=float(mean[c]), std=float(std[c])) for c, name in enumerate(CHANNELS)}


def dataset_normalization(path) -> dict[str, NormParams]:
    """The normalisation table stored with a patch dataset."""
    group = zarr.open_group(str(path), mode="r")
    if "normalization" not in group.attrs:
        raise ValueError(f"{path} has no normalisation statistics (it was made without a validation split)")
    return {k: NormParams(**v) for k, v in group.attrs["normalization"].items()}


def write_normalization(path, table: dict[str, NormParams], description: str) -> Path:
    """A normalisation table as JSON in the form of ``mmdl/data/normalization.json``."""
    path = Path(path)
    record = {"description": description, **{k: vars(v) for k, v in table.items()}}
    path.write_text(json.dumps(record, indent=1))
    return path


class PatchDataset:
    """A torch ``Dataset`` over one split: normalised (5, T, T) float32 tensors with random flips.

    The Zarr store is opened lazily inside each process, so it is safe with ``DataLoader`` workers
    (use the ``spawn`` start method; nothing unpicklable is held before the first item)."""

    def __init__(self, path, split: str = "train", normalization=None, flips: bool = True):
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; valid: {', '.join(SPLITS)}")
        self.path, self.split, self.flips = str(path), split, flips
        group = zarr.open_group(self.path, mode="r")
        if not group.attrs.get("complete"):
            raise ValueError(f"{path} is not a complete patch dataset")
        self.length = group[split].shape[0]
        self.normalization = normalization or dataset_normalization(path)
        self._array = None

    def __len__(self) -> int:
        return self.length

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_array"] = None
        return state

    def __getitem__(self, i):
        import torch  # noqa: PLC0415 -- only the torch Dataset needs torch; mmdl prepare never loads it

        if self._array is None:
            self._array = zarr.open_array(f"{self.path}/{self.split}", mode="r")
        x = np.asarray(self._array[int(i)])
        x = np.stack([normalize(x[c], name, self.normalization) for c, name in enumerate(CHANNELS)])
        if self.flips:
            if torch.rand(()) < 0.5:
                x = x[:, ::-1]
            if torch.rand(()) < 0.5:
                x = x[:, :, ::-1]
        return torch.from_numpy(np.ascontiguousarray(x, np.float32))
