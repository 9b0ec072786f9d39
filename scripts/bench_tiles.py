"""Benchmark the tile engine at 0.5 arcmin: extraction and stitching per band, peak memory per band,
projected full-sky time, against a per-row ``scipy.interpolate.interp1d`` stitching loop (the
reference code's approach).

Usage: ``python scripts/bench_tiles.py [--res 0.5] [--every 10] [--baseline-tiles 20]``.
Prints a Markdown table for docs/performance.md. Timings are medians over ``--repeat`` runs.
"""

from __future__ import annotations

import argparse
import statistics
import time
import tracemalloc

import numpy as np
from scipy.interpolate import interp1d

from mmdl import geometry
from mmdl.geometry.extract import sample_positions


def timed(fn, repeat):
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def interp1d_stitch(tiles, tiling, band, n_tiles):
    """Reference-style stitching of the first ``n_tiles`` tiles of a band: one interp1d per tile row."""
    nx = tiling.shape[1]
    t = tiling.tile
    taper = tiling.taper()
    x = sample_positions(tiling, band)
    num = np.zeros((t, nx))
    den = np.zeros((t, nx))
    for c in range(n_tiles):
        for j in range(t):
            xs = x[j, c]
            targets = np.arange(np.ceil(xs[0]), np.floor(xs[-1]) + 1)
            w = taper * taper[j]
            idx = np.mod(targets.astype(int), nx)
            num[j, idx] += interp1d(xs, tiles[c, j] * w, kind="linear")(targets)
            den[j, idx] += interp1d(xs, w, kind="linear")(targets)
    return num, den


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=float, default=0.5, help="resolution [arcmin]")
    ap.add_argument("--every", type=int, default=10, help="time every N-th band and project")
    ap.add_argument("--baseline-tiles", type=int, default=20)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    shape, wcs = geometry.fullsky_geometry(args.res)
    tiling = geometry.tiling_for(shape, wcs)
    rng = np.random.default_rng(0)
    sky = np.zeros(shape, np.float32)  # pages of untouched rows are never allocated
    print(f"geometry {shape}, tile grid {tiling.rows} x {tiling.cols} = {tiling.n_tiles} tiles")

    sample = list(range(0, tiling.rows, args.every))
    ext_t, st_t = {}, {}
    for b in sample:
        rows = tiling.band_rows(min(max(b, 1), tiling.rows - 2))
        for r in (tiling.band_rows(b), rows):
            r = r[r < shape[0]]
            sky[r] = rng.standard_normal((len(r), shape[1]), dtype=np.float32)
        ext_t[b], tiles = timed(lambda b=b: geometry.extract_band(sky, tiling, b)[:, None], args.repeat)
        st_t[b], _ = timed(lambda b=b, tiles=tiles: geometry.stitch_band(tiles, tiling, b, "linear"),
                           args.repeat)
        print(f"band {b:4d}: extract {ext_t[b]:.3f} s, stitch {st_t[b]:.3f} s", flush=True)

    eq = tiling.rows // 2
    r = tiling.band_rows(eq)
    sky[r] = rng.standard_normal((len(r), shape[1]), dtype=np.float32)
    tracemalloc.start()
    tiles = geometry.extract_band(sky, tiling, eq)[:, None]
    _ = geometry.stitch_band(tiles, tiling, eq, "linear")
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    tiles5 = np.repeat(tiles, 5, axis=1)
    st5, _ = timed(lambda: geometry.stitch_band(tiles5, tiling, eq, ["linear"] * 3 + ["nearest"] * 2),
                   args.repeat)

    nb = args.baseline_tiles
    base_t, (bnum, bden) = timed(lambda: interp1d_stitch(tiles[:, 0], tiling, eq, nb), 1)
    # same tiles through ours, for the rate comparison and a correctness check
    sub = np.zeros_like(tiles)
    sub[:nb] = tiles[:nb]
    ours_num, ours_den = geometry.stitch_band(sub, tiling, eq, "linear")
    # our weights include every tile of the band (the last one wraps onto columns < overlap):
    # compare them where only the first nb tiles reach
    only = slice(tiling.overlap, tiling.stride * (nb - 1))
    ok = (np.allclose(ours_num[0], bnum, atol=1e-4)
          and np.allclose(ours_den[0][:, only], bden[:, only], atol=1e-5))

    n_band = tiling.cols
    ext_eq_t, _ = timed(lambda: geometry.extract_band(sky, tiling, eq), args.repeat)
    ext_rate = n_band / ext_eq_t
    ours_eq_t, _ = timed(lambda: geometry.stitch_band(tiles, tiling, eq, "linear"), args.repeat)
    base_rate = nb / base_t
    ours_rate = n_band / ours_eq_t
    proj_ext = sum(ext_t.values()) * args.every
    proj_st = sum(st_t.values()) * args.every

    print()
    print("| quantity | value |")
    print("|---|---|")
    print(f"| extraction, equatorial band (1 channel) | {ext_rate:.0f} tiles/s |")
    print(f"| stitching, equatorial band (1 channel, linear) | {ours_rate:.0f} tiles/s |")
    print(f"| stitching, equatorial band (5 channels, 3 linear + 2 nearest) | {n_band / st5:.0f} tiles/s |")
    print(f"| baseline: per-row interp1d stitching, same band (1 channel) | {base_rate:.1f} tiles/s |")
    print(f"| speed-up of stitching over the interp1d loop | "
          f"{ours_rate / base_rate:.0f}x (results agree: {ok}) |")
    print(f"| peak traced memory, extract + stitch of one band (1 channel) | {peak / 2**20:.0f} MiB |")
    print(f"| projected full sky, extraction (1 channel, {len(sample)} sampled bands) | {proj_ext:.0f} s |")
    print(f"| projected full sky, stitching (1 channel) | {proj_st:.0f} s |")
    print(f"| projected full sky, stitching (5 channels, scaled by equatorial ratio) | "
          f"{proj_st * st5 / ours_eq_t:.0f} s |")
    print(f"| projected full sky, interp1d baseline (1 channel, at its equatorial rate) | "
          f"{tiling.n_tiles / base_rate:.0f} s |")


if __name__ == "__main__":
    main()
