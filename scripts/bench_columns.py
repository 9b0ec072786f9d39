"""Benchmark the two tile-column layouts (``tiling_for(columns=...)``) on one full sky: tiles, and
the wall time of the networks' pass (extract kappa tiles, run the networks, stitch the five
channels) over every band, for 'pixels' (columns every ``stride`` CAR pixels, the `exact` mode)
and 'sky' (every ``stride`` tile pixels on the sky, the `sky` mode), in the same run.

Usage: ``python scripts/bench_columns.py [--res 4] [--tile 64] [--overlap 10] [--model demo]
[--repeat 3] [--threads 1]``. Prints a Markdown table for docs/performance.md (medians).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from mmdl import geometry
from mmdl.pipeline.bands import stitch_methods
from mmdl.pipeline.kappa import gaussian_kappa
from mmdl.pipeline.model import load_model
from mmdl.sky import normalize


def full_pass(kappa, tiling, runner, extraction: str) -> float:
    t0 = time.perf_counter()
    for band in range(tiling.rows):
        tiles = geometry.extract_band(kappa, tiling, band, method="quintic", extraction=extraction)
        out = runner(normalize(tiles, "kappa", runner.normalization))
        geometry.stitch_band(out, tiling, band, stitch_methods(extraction), extraction=extraction)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=float, default=4.0, help="resolution [arcmin]")
    ap.add_argument("--tile", type=int, default=64)
    ap.add_argument("--overlap", type=int, default=10)
    ap.add_argument("--model", default="demo")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    shape, wcs = geometry.fullsky_geometry(args.res)
    kappa = gaussian_kappa(1, shape, wcs, int(180 * 60 / args.res / 2.16))
    runner = load_model(args.model, calibration=False).runner(threads=args.threads, batch_size=64)
    rows = {}
    for columns, extraction in (("pixels", "exact"), ("sky", "sky")):
        tiling = geometry.tiling_for(shape, wcs, args.tile, args.overlap, columns=columns)
        times = [full_pass(kappa, tiling, runner, extraction) for _ in range(args.repeat)]
        rows[columns] = (tiling.n_tiles, statistics.median(times))
    print(f"| layout | tiles | networks' pass, full sky [s] | ratio |  ({shape[0]} x {shape[1]} at "
          f"{args.res}', {args.tile}-px tiles, overlap {args.overlap}, {args.threads} thread(s))")
    print("|---|---|---|---|")
    base = rows["pixels"][1]
    for name, (n, t) in rows.items():
        print(f"| {name} | {n:,} | {t:.1f} | {t / base:.2f} |")
    print(f"tiles: sky / pixels = {rows['sky'][0] / rows['pixels'][0]:.3f} (2/pi = {2 / np.pi:.3f})")


if __name__ == "__main__":
    main()
