"""Benchmark the store on a full-sky 0.5' CAR product (synthetic data), against FITS and numpy.

1. write throughput of one product into the store (staged, checksummed, committed) vs ``numpy.save``;
2. a 1 x 1 degree cutout through ``mmdl.open_product`` + ``mmdl.cutout`` vs the same cutout from a
   FITS file (read whole, as users of the FITS release do, and pixell's ``read_map(box=...)``):
   time (median of 5) and bytes read (``rchar`` of /proc/self/io);
3. CAR -> HEALPix nside 8192 at lmax 10000: ``mmdl convert`` route (banded analysis, shard-wise
   synthesis written to the store) vs ``pixell.reproject.map2healpix`` on the same map, each in a
   fresh process: time and peak RSS.

4. ``--read-checks``: the cost of the checks on read (CRC-32C of every chunk and shard index, a
   missing chunk raising): the same map read whole and as a 1-degree cutout through
   ``mmdl.open_product`` against a baseline copy without checksums read by plain ``xarray.open_zarr``
   (same chunks, shards and compressor), alternated, medians of 7.

Usage: ``python scripts/bench_store.py [--res 0.5] [--workdir DIR] [--skip-conversion] [--read-checks]``;
needs ~12 GB of disk and ~16 GB of memory at 0.5'. Prints Markdown for docs/performance.md.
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


def make_product(root: Path, res: float):
    from mmdl.catalog import commit
    from mmdl.geometry import fullsky_geometry
    from mmdl.store import GroupWriter, MapGeometry

    shape, wcs = fullsky_geometry(res)
    rng = np.random.default_rng(0)
    m = rng.standard_normal(shape, dtype=np.float32)
    t0 = time.perf_counter()
    w = GroupWriter(root, "mmdl", 0, MapGeometry.car(shape, wcs), components=["kappa"])
    for sl in w.geometry.shard_slices():
        w.write("kappa", m[sl[0]], rows=sl[0])
    w.commit()
    commit(root, "mmdl", 0, "car", components=["kappa"])
    t_store = time.perf_counter() - t0
    t0 = time.perf_counter()
    np.save(root / "kappa.npy", m)
    os.sync()
    t_npy = time.perf_counter() - t0
    from pixell import enmap

    enmap.write_map(str(root / "kappa.fits"), enmap.ndmap(m, wcs))
    return m, shape, wcs, t_store, t_npy


CONVERT_OURS = """
import json, sys, time
from mmdl.convert import persist
t0 = time.perf_counter()
persist(sys.argv[1], "mmdl", 0, "healpix")
print(json.dumps({"time": time.perf_counter() - t0, "peak_rss_gb": peak_rss_gb()}))
"""

CONVERT_PIXELL = """
import json, sys, time
import numpy as np
from pixell import enmap, reproject
t0 = time.perf_counter()
m = enmap.read_map(sys.argv[1])
h = reproject.map2healpix(m, nside=8192, lmax=10000)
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


def kappa_copy(path: Path, out: Path, checked: bool) -> None:
    """The kappa map of the group at ``path`` rewritten into a one-array group at ``out``, with the
    group's and the array's attributes, consolidated: with the store's CRC-32C chunk codec
    (``checked``) or blosc alone, so that the two copies differ only in the checks."""
    import zarr

    from mmdl.store import CHUNK_COMPRESSORS

    src_group = zarr.open_group(str(path), mode="r")
    src = src_group["kappa"]
    g = zarr.open_group(str(out), mode="w", zarr_format=3, attributes=dict(src_group.attrs))
    a = g.create_array("kappa", shape=src.shape, chunks=src.chunks, shards=src.shards, dtype=src.dtype,
                       fill_value=src.fill_value, dimension_names=src.metadata.dimension_names,
                       compressors=CHUNK_COMPRESSORS if checked else CHUNK_COMPRESSORS[:1],
                       attributes=dict(src.attrs), config={"write_empty_chunks": True})
    for sl in range(0, src.shape[0], src.shards[0]):
        a[sl:sl + src.shards[0]] = src[sl:sl + src.shards[0]]
    zarr.consolidate_metadata(str(out))


def read_checks(work: Path, repeats: int = 7) -> None:
    """Median times of whole-map and 1-degree reads of two copies of one map that differ only in
    the checks: CRC-32C chunk codec, read through ``mmdl.store.strict_store`` (missing chunks
    raise), against blosc alone read by plain ``xarray.open_zarr``; same attributes, both
    consolidated and opened on every read, as a user would."""
    import xarray as xr

    from mmdl.store import group_path, strict_store

    path = group_path(work, "mmdl", 0, "car")
    checked_path, base = work / "checked.zarr", work / "unchecked.zarr"
    kappa_copy(path, checked_path, checked=True)
    kappa_copy(path, base, checked=False)
    ny, _nx = zarr_shape(path)
    res = 180 * 60 / ny
    cut = (slice(ny // 2 - round(30 / res), ny // 2 + round(30 / res)), slice(0, round(60 / res)))

    def checked(sel):
        return xr.open_zarr(strict_store(checked_path), consolidated=True)["kappa"][sel].values

    def plain(sel):
        return xr.open_zarr(base, consolidated=True)["kappa"][sel].values

    whole = (slice(None), slice(None))
    assert np.array_equal(checked(whole), plain(whole))
    times = {k: [] for k in ("cw", "pw", "cc", "pc")}
    for _ in range(repeats):
        for key, fn, sel in (("pw", plain, whole), ("cw", checked, whole), ("pc", plain, cut),
                             ("cc", checked, cut)):
            t0 = time.perf_counter()
            fn(sel)
            times[key].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    print()
    print(f"| read (medians of {repeats}, alternated) | unchecked copy (plain xarray) | checked "
          "(strict store, CRC-32C) | ratio |")
    print("|---|---|---|---|")
    print(f"| whole map | {med['pw']:.2f} s | {med['cw']:.2f} s | {med['cw'] / med['pw']:.3f} |")
    print(f"| 1-degree cutout | {med['pc'] * 1e3:.1f} ms | {med['cc'] * 1e3:.1f} ms | "
          f"{med['cc'] / med['pc']:.3f} |")


def zarr_shape(path: Path) -> tuple[int, int]:
    import zarr

    return tuple(zarr.open_group(str(path), mode="r")["kappa"].shape)


def run_child(code, *args):
    out = subprocess.run([sys.executable, "-c", PEAK + code, *map(str, args)], capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=float, default=0.5)
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--skip-conversion", action="store_true")
    ap.add_argument("--conversion-only", action="store_true", help="only the CAR -> HEALPix comparison")
    ap.add_argument("--read-checks", action="store_true",
                    help="only the cost of the checks on read (checked vs unchecked reads)")
    args = ap.parse_args()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="mmdl-bench-store-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        from pixell import enmap

        import mmdl

        m, shape, _wcs, t_store, t_npy = make_product(work, args.res)
        if args.read_checks:
            print(f"full-sky CAR {shape} float32 = {m.nbytes / 1e9:.2f} GB, {args.res}' pixels")
            del m
            read_checks(work)
            return
        gb = m.nbytes / 1e9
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
        print(f"full-sky CAR {shape} float32 = {gb:.2f} GB, {args.res}' pixels; cutout {cut.shape}")
        print()
        print("| operation | time | bytes read | ratio |")
        print("|---|---|---|---|")
        print(f"| write one product into the store (staged, CRC-32 per shard, committed) | {t_store:.1f} s "
              f"({gb / t_store:.2f} GB/s) | - | {t_npy / t_store:.2f}x numpy.save speed |")
        print(f"| numpy.save of the same array (+ sync) | {t_npy:.1f} s ({gb / t_npy:.2f} GB/s) | - | 1 |")
        print(f"| 1 deg cutout, mmdl.open_product + mmdl.cutout | {t_ours * 1e3:.0f} ms | "
              f"{b_ours / 1e6:.1f} MB | 1 |")
        print(f"| same cutout, FITS read whole then cut | {t_whole:.2f} s | {b_whole / 1e6:.0f} MB | "
              f"{t_whole / t_ours:.0f}x slower |")
        print(f"| same cutout, pixell read_map(box=...) on the FITS file | {t_box * 1e3:.0f} ms | "
              f"{b_box / 1e6:.1f} MB | {t_box / t_ours:.1f}x |")
        del m
        if args.conversion_only or (not args.skip_conversion and args.res == 0.5):
            o = run_child(CONVERT_OURS, work)
            p = run_child(CONVERT_PIXELL, work / "kappa.fits", work / "pixell_hp.npy")
            print()
            print("| CAR 0.5' -> HEALPix nside 8192, lmax 10000 | time | peak RSS |")
            print("|---|---|---|")
            print(f"| mmdl (banded analysis, shard-wise synthesis into the store) | {o['time']:.0f} s | "
                  f"{o['peak_rss_gb']:.1f} GB |")
            print(f"| pixell.reproject.map2healpix (in memory) | {p['time']:.0f} s | "
                  f"{p['peak_rss_gb']:.1f} GB |")
            print(f"| ratio mmdl / pixell | {o['time'] / p['time']:.2f} | "
                  f"{o['peak_rss_gb'] / p['peak_rss_gb']:.2f} |")
            hp_ours = mmdl.open_product(0, "kappa", pixelization="healpix", root=work).values
            hp_pix = np.load(work / "pixell_hp.npy")
            rel = np.sqrt(np.mean((hp_ours - hp_pix) ** 2) / np.mean(hp_pix**2))
            print(f"\nrelative RMS difference of the two HEALPix maps: {rel:.2e}")
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
