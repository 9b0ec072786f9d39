"""Benchmark the store on a full-sky CAR product (synthetic data), against raw files and FITS.

1. write: one map into the store (``GroupWriter``: encoded, written, checked against the CRC-32C of
   what was encoded, committed), a smooth field (codec ``none``) and a sparse source map (``lz4``),
   against ``ndarray.tofile`` + ``fsync`` of the same array, alternated, medians of ``--repeats``;
   the same maps through tensorstore (``--tensorstore``: write, then read back and compare) and,
   once, through the previous writer (zarr's own sharded writes, blosc-lz4 with shuffle, CRC-32 of
   every shard, every shard decoded again before the commit);
2. a 1 x 1 degree cutout through ``mmdl.open_product`` + ``mmdl.cutout`` vs the same cutout from a
   FITS file (read whole, as users of the FITS release do, and pixell's ``read_map(box=...)``):
   time (median of 5) and bytes read (``rchar`` of /proc/self/io);
3. CAR -> HEALPix (nside 8192 * 0.5' / res, lmax 10000 * 0.5' / res for both): ``mmdl convert``
   route (banded analysis, shard-wise synthesis written to the store) vs
   ``pixell.reproject.map2healpix`` on the same map, each in a fresh process: time and peak RSS.
4. ``--read-checks``: the cost of the checks on read (CRC-32C of every chunk and shard index, a
   missing chunk raising): a smooth and a source map read whole and as a 1-degree cutout through
   ``mmdl.store.strict_store`` against a copy without the CRC-32C codec (same chunks, shards and
   compressor) read by plain ``xarray.open_zarr``, alternated, medians of 7; also the checked copy
   read with zarr's own (google-crc32c) implementation, what a client without mmdl pays.

Usage: ``python scripts/bench_store.py [--res 0.5] [--workdir DIR] [--write-only] [--tensorstore]
[--skip-conversion] [--conversion-only] [--read-checks]``; at 0.5' it needs ~12 GB of disk and
~5 GB of memory (~10 GB for the conversion's pixell side). Prints Markdown for docs/performance.md.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def rchar() -> int:
    with open("/proc/self/io") as fh:
        for line in fh:
            if line.startswith("rchar:"):
                return int(line.split()[1])
    return 0


def median_of(fn, n=5):
    times, nbytes = [], []
    for _ in range(n):
        b0, t0 = rchar(), time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        nbytes.append(rchar() - b0)
    return statistics.median(times), statistics.median(nbytes)


def sparse_map(shape, seed=1, density=1e-3, out=None) -> np.ndarray:
    """A point-source-like map (float32, into ``out`` if given): zeros but for a fraction
    ``density`` of pixels."""
    rng = np.random.default_rng(seed)
    m = np.zeros(shape, np.float32) if out is None else out
    m[...] = 0
    n = int(density * m.size)
    m.reshape(-1)[rng.integers(0, m.size, n)] = rng.uniform(1, 50, n).astype(np.float32)
    return m


def tofile_fsync(m: np.ndarray, path: Path) -> float:
    t0 = time.perf_counter()
    with open(path, "wb") as fh:
        m.tofile(fh)
        fh.flush()
        os.fsync(fh.fileno())
    dt = time.perf_counter() - t0
    path.unlink()
    return dt


def store_write(root: Path, m: np.ndarray, wcs, codec: str, seed: int, keep: bool = False) -> float:
    """Time to write ``m`` as one map (kappa) of a group with ``codec``, shard by shard, committed."""
    from mmdl.store import GroupWriter, MapGeometry, group_path

    shutil.rmtree(group_path(root, "mmdl", seed, "car"), ignore_errors=True)
    t0 = time.perf_counter()
    w = GroupWriter(root, "mmdl", seed, MapGeometry.car(m.shape, wcs), components=["kappa"],
                    codecs={"kappa": codec})
    for sl in w.geometry.shard_slices():
        w.write("kappa", m[sl[0]], rows=sl[0])
    w.commit()
    dt = time.perf_counter() - t0
    if keep:
        from mmdl.catalog import commit

        commit(root, "mmdl", seed, "car", components=["kappa"])
    else:
        shutil.rmtree(group_path(root, "mmdl", seed, "car"))
    return dt


def empty_array(path: Path, m: np.ndarray, wcs, codec: str):
    """A staged-like one-array group with the store's metadata for ``m`` (nothing written)."""
    import zarr

    from mmdl.store import MapGeometry, chunk_compressors

    geom = MapGeometry.car(m.shape, wcs)
    g = zarr.open_group(str(path), mode="w", zarr_format=3)
    return g.create_array("kappa", shape=m.shape, chunks=geom.chunks(), shards=geom.shards(), dtype="float32",
                          fill_value=np.nan, config={"write_empty_chunks": True},
                          compressors=chunk_compressors(codec)), geom


def tensorstore_write(work: Path, m: np.ndarray, wcs, codec: str) -> float:
    """tensorstore's zarr3 driver writing the same sharded array, shard by shard, then reading it
    back and comparing each shard's CRC-32C with the source's (a decode-based check)."""
    import crc32c
    import tensorstore as ts

    path = work / "ts.zarr"
    _arr, geom = empty_array(path, m, wcs, codec)
    t0 = time.perf_counter()
    arr = ts.open({"driver": "zarr3", "kvstore": {"driver": "file", "path": str(path / "kappa")}}).result()
    sums = []
    for sl in geom.shard_slices():
        arr[sl].write(m[sl]).result()
        sums.append(crc32c.crc32c(np.ascontiguousarray(m[sl])))
    for sl, want in zip(geom.shard_slices(), sums):
        assert crc32c.crc32c(arr[sl].read().result()) == want
    dt = time.perf_counter() - t0
    shutil.rmtree(path)
    return dt


def previous_writer(work: Path, m: np.ndarray, wcs) -> float:
    """The writer before this one: zarr's sharded writes with blosc-lz4 + shuffle and zarr's own
    CRC-32C, a CRC-32 of every shard's data, every shard read back and decoded before the commit."""
    import zarr

    from mmdl.store import shard_checksum

    path = work / "previous.zarr"
    with zarr.config.set({"codecs.crc32c": "zarr.codecs.crc32c_.Crc32cCodec"}):
        t0 = time.perf_counter()
        arr, geom = empty_array(path, m, wcs, "lz4-shuffle")
        sums = []
        for sl in geom.shard_slices():
            arr[sl] = m[sl]
            sums.append(shard_checksum(m[sl]))
        for sl, want in zip(geom.shard_slices(), sums):
            assert shard_checksum(arr[sl]) == want
        dt = time.perf_counter() - t0
    shutil.rmtree(path)
    return dt


def write_bench(work: Path, res: float, repeats: int, with_tensorstore: bool):
    """Print the write table; leaves the smooth map committed as seed 0 (for the cutouts) and
    returns it."""
    from mmdl.geometry import fullsky_geometry

    shape, wcs = fullsky_geometry(res)
    m = np.random.default_rng(0).standard_normal(shape, dtype=np.float32)
    gb = m.nbytes / 1e9
    rows = []
    for kind, codec in (("smooth field", "none"), ("source map", "lz4")):
        if kind == "source map":
            sparse_map(shape, out=m)
        times = {k: [] for k in ("tofile", "store", "tensorstore")}
        for _ in range(repeats):
            times["tofile"].append(tofile_fsync(m, work / "raw.bin"))
            times["store"].append(store_write(work, m, wcs, codec, 1))
            if with_tensorstore:
                times["tensorstore"].append(tensorstore_write(work, m, wcs, codec))
        base = statistics.median(times["tofile"])
        rows.append(f"| {kind}: `ndarray.tofile` + `fsync` | {base:.2f} s ({gb / base:.2f} GB/s) | 1 |")
        t = statistics.median(times["store"])
        rows.append(f"| {kind}: store, codec `{codec}` (encoded in threads, written once, checked, "
                    f"committed) | {t:.2f} s ({gb / t:.2f} GB/s) | **{base / t:.2f}x** |")
        if with_tensorstore:
            t = statistics.median(times["tensorstore"])
            rows.append(f"| {kind}: tensorstore zarr3, same codecs, written then read back and compared | "
                        f"{t:.2f} s ({gb / t:.2f} GB/s) | {base / t:.2f}x |")
        if kind == "smooth field":
            t = previous_writer(work, m, wcs)
            rows.append(f"| {kind}: previous writer (zarr writes, blosc-lz4 + shuffle, decoded again) | "
                        f"{t:.2f} s ({gb / t:.2f} GB/s) | {base / t:.2f}x (once) |")
    print(f"full-sky CAR {shape} float32 = {gb:.2f} GB, {res}' pixels; medians of {repeats}, alternated")
    print()
    print("| write one map | time | speed vs tofile + fsync |")
    print("|---|---|---|")
    print("\n".join(rows))
    m = np.random.default_rng(0).standard_normal(shape, dtype=np.float32)
    store_write(work, m, wcs, "none", 0, keep=True)
    return m, shape, wcs


CONVERT_OURS = """
import json, sys, time
from mmdl.convert import ConversionOptions, persist
t0 = time.perf_counter()
persist(sys.argv[1], "mmdl", 0, "healpix", options=ConversionOptions(lmax=int(sys.argv[2])))
print(json.dumps({"time": time.perf_counter() - t0, "peak_rss_gb": peak_rss_gb()}))
"""

CONVERT_PIXELL = """
import json, sys, time
import numpy as np
from pixell import enmap, reproject
t0 = time.perf_counter()
m = enmap.read_map(sys.argv[1])
h = reproject.map2healpix(m, nside=int(sys.argv[3]), lmax=int(sys.argv[4]))
np.save(sys.argv[2], h.astype(np.float32))
print(json.dumps({"time": time.perf_counter() - t0, "peak_rss_gb": peak_rss_gb()}))
"""

# VmHWM (peak resident set of this process image; unlike ru_maxrss it is not inherited across exec)
PEAK = """
def peak_rss_gb():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 2**20
"""


def conversion(work: Path, res: float, m: np.ndarray, wcs) -> None:
    """CAR -> HEALPix of the committed seed-0 kappa: mmdl's route vs pixell's map2healpix."""
    from pixell import enmap

    import mmdl

    enmap.write_map(str(work / "kappa.fits"), enmap.ndmap(m, wcs))
    nside, lmax = round(8192 * 0.5 / res), round(10000 * 0.5 / res)
    o = run_child(CONVERT_OURS, work, lmax)
    p = run_child(CONVERT_PIXELL, work / "kappa.fits", work / "pixell_hp.npy", nside, lmax)
    print()
    print(f"| CAR {res}' -> HEALPix nside {nside}, lmax {lmax} | time | peak RSS |")
    print("|---|---|---|")
    print(f"| mmdl (rows' and rings' Legendre coefficients, written into the store) | {o['time']:.0f} s | "
          f"{o['peak_rss_gb']:.1f} GB |")
    print(f"| pixell.reproject.map2healpix (in memory) | {p['time']:.0f} s | {p['peak_rss_gb']:.1f} GB |")
    print(f"| ratio mmdl / pixell | {o['time'] / p['time']:.2f} | "
          f"{o['peak_rss_gb'] / p['peak_rss_gb']:.2f} |")
    hp_ours = mmdl.open_product(0, "kappa", pixelization="healpix", root=work).values
    hp_pix = np.load(work / "pixell_hp.npy")
    rel = np.sqrt(np.mean((hp_ours - hp_pix) ** 2) / np.mean(hp_pix**2))
    print(f"\nrelative RMS difference of the two HEALPix maps: {rel:.2e}")


def map_copy(src, out: Path, compressors) -> None:
    """The array ``src`` rewritten into a one-array group at ``out`` with ``compressors``, with
    its attributes, consolidated."""
    import zarr

    g = zarr.open_group(str(out), mode="w", zarr_format=3)
    a = g.create_array("kappa", shape=src.shape, chunks=src.chunks, shards=src.shards, dtype=src.dtype,
                       fill_value=src.fill_value, dimension_names=src.metadata.dimension_names,
                       compressors=compressors, attributes=dict(src.attrs),
                       config={"write_empty_chunks": True})
    for sl in range(0, src.shape[0], src.shards[0]):
        a[sl:sl + src.shards[0]] = src[sl:sl + src.shards[0]]
    zarr.consolidate_metadata(str(out))


def read_checks(work: Path, res: float, repeats: int = 7) -> None:
    """Median times of whole-map and 1-degree reads of two copies of one map that differ only in
    the checks: the store's codecs, read through ``mmdl.store.strict_store`` (missing chunks
    raise), against the same without CRC-32C read by plain ``xarray.open_zarr``; both consolidated
    and opened on every read, as a user would. For a smooth field and a source map."""
    import xarray as xr
    import zarr

    from mmdl.geometry import fullsky_geometry
    from mmdl.store import chunk_compressors, group_path, strict_store

    shape, wcs = fullsky_geometry(res)
    ny = shape[0]
    cut = (slice(ny // 2 - round(30 / res), ny // 2 + round(30 / res)), slice(0, round(60 / res)))
    whole = (slice(None), slice(None))
    checked_path, base = work / "checked.zarr", work / "unchecked.zarr"

    def checked(sel):
        return xr.open_zarr(strict_store(checked_path), consolidated=True)["kappa"][sel].values

    def zarr_crc(sel):
        with zarr.config.set({"codecs.crc32c": "zarr.codecs.crc32c_.Crc32cCodec"}):
            return xr.open_zarr(strict_store(checked_path), consolidated=True)["kappa"][sel].values

    def plain(sel):
        return xr.open_zarr(base, consolidated=True)["kappa"][sel].values

    print(f"full-sky CAR {shape} float32 = {4 * ny * shape[1] / 1e9:.2f} GB, {res}' pixels; medians of "
          f"{repeats}, alternated")
    print()
    print("| map, read | unchecked copy (plain xarray) | checked (strict store, mmdl's CRC-32C) | ratio | "
          "checked, zarr's own CRC-32C | ratio |")
    print("|---|---|---|---|---|---|")
    for kind, codec in (("smooth field", "none"), ("source map", "lz4")):
        m = (np.random.default_rng(0).standard_normal(shape, dtype=np.float32) if codec == "none"
             else sparse_map(shape))
        store_write(work, m, wcs, codec, 2, keep=True)
        del m
        src = zarr.open_group(str(group_path(work, "mmdl", 2, "car")), mode="r")["kappa"]
        map_copy(src, checked_path, chunk_compressors(codec))
        map_copy(src, base, chunk_compressors(codec)[:-1])

        assert np.array_equal(checked(whole), plain(whole))
        times = {}
        for _ in range(repeats):
            for key, fn, sel in (("pw", plain, whole), ("cw", checked, whole), ("zw", zarr_crc, whole),
                                 ("pc", plain, cut), ("cc", checked, cut), ("zc", zarr_crc, cut)):
                t0 = time.perf_counter()
                fn(sel)
                times.setdefault(key, []).append(time.perf_counter() - t0)
        med = {k: statistics.median(v) for k, v in times.items()}
        print(f"| {kind} (`{codec}`), whole map | {med['pw']:.3f} s | {med['cw']:.3f} s | "
              f"**{med['cw'] / med['pw']:.3f}** | {med['zw']:.3f} s | {med['zw'] / med['pw']:.3f} |")
        print(f"| {kind} (`{codec}`), 1-degree cutout | {med['pc'] * 1e3:.1f} ms | "
              f"{med['cc'] * 1e3:.1f} ms | "
              f"**{med['cc'] / med['pc']:.3f}** | {med['zc'] * 1e3:.1f} ms | {med['zc'] / med['pc']:.3f} |")
        shutil.rmtree(checked_path)
        shutil.rmtree(base)


def cutouts(work: Path, res: float, m: np.ndarray, wcs) -> None:
    from pixell import enmap

    import mmdl

    enmap.write_map(str(work / "kappa.fits"), enmap.ndmap(m, wcs))
    box_deg = (10.0, 11.0, -0.5, 0.5)  # (ra0, ra1, dec0, dec1)

    def ours():
        da = mmdl.open_product(0, "kappa", root=work)
        return mmdl.cutout(da, box=box_deg).values

    def fits_whole():
        full = enmap.read_map(str(work / "kappa.fits"))
        return full.submap(np.radians([[-0.5, 11.0], [0.5, 10.0]]))

    def fits_box():
        return enmap.read_map(str(work / "kappa.fits"), box=np.radians([[-0.5, 11.0], [0.5, 10.0]]))

    ref = fits_box()
    cut = ours()
    assert cut.size == ref.size, (cut.shape, ref.shape)
    t_ours, b_ours = median_of(ours)
    t_whole, b_whole = median_of(fits_whole, 3)
    t_box, b_box = median_of(fits_box)
    print()
    print(f"| 1-degree cutout {cut.shape} | time | bytes read | ratio |")
    print("|---|---|---|---|")
    print(f"| mmdl.open_product + mmdl.cutout | {t_ours * 1e3:.0f} ms | {b_ours / 1e6:.1f} MB | 1 |")
    print(f"| FITS read whole then cut | {t_whole:.2f} s | {b_whole / 1e6:.0f} MB | "
          f"{t_whole / t_ours:.0f}x slower |")
    print(f"| pixell read_map(box=...) on the FITS file | {t_box * 1e3:.0f} ms | {b_box / 1e6:.1f} MB | "
          f"{t_box / t_ours:.1f}x |")


def run_child(code, *args):
    out = subprocess.run([sys.executable, "-c", PEAK + code, *map(str, args)], capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=float, default=0.5)
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--tensorstore", action="store_true", help="also time tensorstore's writes")
    ap.add_argument("--write-only", action="store_true", help="only the write table")
    ap.add_argument("--skip-conversion", action="store_true")
    ap.add_argument("--conversion-only", action="store_true", help="only the CAR -> HEALPix comparison")
    ap.add_argument("--read-checks", action="store_true",
                    help="only the cost of the checks on read (checked vs unchecked reads)")
    args = ap.parse_args()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="mmdl-bench-store-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        if args.read_checks:
            read_checks(work, args.res, max(7, args.repeats))
            return
        if args.conversion_only:
            from mmdl.geometry import fullsky_geometry

            shape, wcs = fullsky_geometry(args.res)
            m = np.random.default_rng(0).standard_normal(shape, dtype=np.float32)
            store_write(work, m, wcs, "none", 0, keep=True)
        else:
            m, shape, wcs = write_bench(work, args.res, args.repeats, args.tensorstore)
            if args.write_only:
                return
            cutouts(work, args.res, m, wcs)
        if args.conversion_only or not args.skip_conversion:
            conversion(work, args.res, m, wcs)
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
