"""Benchmark mmdl's full-sky CAR transforms (``mmdl.geometry.harmonics``) against pixell's
whole-map ones, alternated in one process: the analysis (``car_alm`` against
``pixell.curvedsky.map2alm``) and the synthesis into a map (``synthesize_into`` against
``pixell.curvedsky.alm2map``, and against the row-band synthesis by ``synthesize_car_rows`` that
``synthesize_into`` used before session 10). One random float32 map at ``--res`` (default 0.5',
lmax 10000); wall and CPU seconds, medians of ``--repeats``; peak memory is not compared here
(pixell holds the whole map and its copies; mmdl one band and the Legendre coefficients).

Usage: ``python scripts/bench_transforms.py [--res 0.5] [--lmax 10000] [--repeats 2]``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from pixell import curvedsky, enmap

from mmdl.geometry import fullsky_geometry
from mmdl.geometry.harmonics import BAND_ROWS, car_alm, synthesize_car_rows, synthesize_into


def timed(fn) -> tuple[float, float]:
    """(wall, CPU) seconds of ``fn()``."""
    w, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w, time.process_time() - c


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--res", type=float, default=0.5)
    ap.add_argument("--lmax", type=int, default=10000)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    shape, wcs, lmax = *fullsky_geometry(args.res), args.lmax
    m = enmap.ndmap(np.random.default_rng(0).standard_normal(shape, dtype=np.float32), wcs)
    alm = car_alm(m, shape, wcs, lmax)
    out = np.empty(shape, np.float32)

    def banded():
        for y0 in range(0, shape[0], BAND_ROWS):
            y1 = min(y0 + BAND_ROWS, shape[0])
            out[y0:y1] = synthesize_car_rows(alm[None], lmax, shape, wcs, y0, y1)[0]

    runs = {
        "analysis: mmdl `car_alm` (row bands, Legendre coefficients)": lambda: car_alm(m, shape, wcs, lmax),
        "analysis: pixell `map2alm` (whole map)": lambda: curvedsky.map2alm(m, lmax=lmax),
        "synthesis: mmdl `synthesize_into` (Legendre coefficients)": lambda: synthesize_into(alm, lmax, shape,
                                                                                              wcs, out),
        "synthesis: row bands of `synthesize_car_rows` (before session 10)": banded,
        "synthesis: pixell `alm2map` (whole map)": lambda: curvedsky.alm2map(alm, enmap.zeros(shape, wcs,
                                                                                               np.float32)),
    }
    times = {name: [] for name in runs}
    for _ in range(args.repeats):
        for name, fn in runs.items():
            times[name].append(timed(fn))
    print(f"full-sky CAR {shape} at {args.res}', lmax {lmax}; medians of {args.repeats}, alternated")
    print()
    print("| transform | wall [s] | CPU [s] |")
    print("|---|---|---|")
    for name, t in times.items():
        wall, cpu = statistics.median(w for w, _ in t), statistics.median(c for _, c in t)
        print(f"| {name} | {wall:.1f} | {cpu:.1f} |")


if __name__ == "__main__":
    main()
