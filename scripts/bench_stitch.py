"""Benchmark the band stitching of the paper preset at 0.5': interpolation taps per pixel against
the cumulative sums of pieces (``mmdl.geometry.stitch.stitch_row_pieces``) on the stretched rows.

Each sampled band is stitched both ways, alternated in one process, with the paper's channels
(reference positions; 3 linear + 2 nearest) of random tiles; the outputs are compared. The
full-sky projection adds the four polar bands to ``--every`` times the others.

Usage: ``python scripts/bench_stitch.py [--res 0.5] [--every 10] [--repeat 1]``. Prints Markdown.
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time

import numpy as np

from mmdl.geometry import fullsky_geometry, stitch, tiling_for

METHODS = ["linear", "linear", "linear", "nearest", "nearest"]
DEFAULT = stitch.PIECEWISE_STRETCH  # the pieces' threshold; np.inf: taps only


def timed(fn, repeat: int):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def stitch_with(threshold: float, tiles, tiling, band):
    stitch.PIECEWISE_STRETCH = threshold
    try:
        return stitch.stitch_band(tiles, tiling, band, METHODS, extraction="reference")
    finally:
        stitch.PIECEWISE_STRETCH = DEFAULT


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=float, default=0.5)
    ap.add_argument("--every", type=int, default=10)
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args()
    shape, wcs = fullsky_geometry(args.res)
    tiling = tiling_for(shape, wcs, 128, 20)
    polar = [0, 1, tiling.rows - 2, tiling.rows - 1]
    sampled = sorted(set(range(args.every // 2, tiling.rows, args.every)) - set(polar))
    rows, totals = [], {"taps": 0.0, "pieces": 0.0}
    for band in polar + sampled:
        rng = np.random.default_rng(band)
        cols, t = tiling.columns(band), tiling.tile
        tiles = np.cumsum(rng.normal(size=(cols, len(METHODS), t, t)), axis=-1).astype(np.float32)
        tiles[:, 3:] = np.where(rng.uniform(size=(cols, 2, t, t)) < 0.05, np.abs(tiles[:, 3:]), 0)
        t_taps, (n0, _) = timed(functools.partial(stitch_with, np.inf, tiles, tiling, band), args.repeat)
        t_pieces, (n1, _) = timed(functools.partial(stitch_with, DEFAULT, tiles, tiling, band), args.repeat)
        scale = np.abs(n0).max(axis=-1, keepdims=True) + 1e-30
        dev = float((np.abs(n1 - n0) / scale).max())
        same_zeros = bool(np.array_equal(n0[3:] != 0, n1[3:] != 0))
        weight = 1 if band in polar else args.every
        totals["taps"] += weight * t_taps
        totals["pieces"] += weight * t_pieces
        dec = np.degrees(tiling.band_rows(band).mean() * np.pi / shape[0] - np.pi / 2)
        stretch = float(tiling.band_stretch(band, reference=True).max())
        rows.append(f"| {band} | {dec:+.1f} | {stretch:.1f} | {t_taps:.2f} | {t_pieces:.2f} | "
                    f"{t_taps / t_pieces:.1f}x | {dev:.1e} | {'yes' if same_zeros else 'NO'} |")
        print(rows[-1], flush=True)
    print()
    print("| band | dec [deg] | largest stretch | taps [s] | pieces [s] | speed-up | max deviation / row max "
          "| same zero pixels |")
    print("|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    print(f"\nprojected full sky, 5 channels: taps {totals['taps']:.0f} s, pieces {totals['pieces']:.0f} s "
          f"({totals['taps'] / totals['pieces']:.2f}x)")


if __name__ == "__main__":
    main()
