"""RA power transfer of an identity tile round trip (extract, stitch, no network) by declination.

For each declination, one band of ``tile`` CAR rows centred on it (with their stretches 1/cos dec)
holds rows band-limited at ``--lmax`` along RA (a flat spectrum); the script prints, per l bin, the
stitched rows' power over the input's, for the tile-extraction modes 'exact' and 'reference' and
for the interpolation mmdl used before the modes existed ('legacy': exact positions, cubic spline
in, linear out). Rows are processed one by one, so one band is the whole computation for them;
``--ring`` shortens the periodic ring (the sample phases within a tile are unchanged).

    python scripts/tile_transfer.py                       # paper geometry: 0.5', 128 px, overlap 20
    python scripts/tile_transfer.py --res 4 --tile 64 --overlap 10 --lmax 1250 \\
        --edges 250 500 750 1000 1125 1250                 # the demo geometry
"""

from __future__ import annotations

import argparse
import itertools
import time

import numpy as np

from mmdl import geometry
from mmdl.geometry.tiles import SMOOTH_METHODS, Tiling

# name: (sample positions, extraction, stitching of smooth fields)
MODES = {"exact": ("exact", *SMOOTH_METHODS["exact"]),
         "reference": ("reference", *SMOOTH_METHODS["reference"]),
         "legacy": ("exact", "cubic", "linear")}


def transfer(dec0, res, tile, overlap, ring, lmax, edges, mode, seed=0) -> tuple[np.ndarray, float]:
    """(power ratio per l bin, seconds) for one band centred on ``dec0`` [deg]."""
    nx_sky = round(360 * 60 / res)
    dec = np.radians(dec0 + (np.arange(tile) - (tile - 1) / 2) * res / 60)
    cols = int(np.ceil((ring - overlap) / (tile - overlap)))
    tiling = Tiling((tile, ring), tile, overlap, 1, cols, True, 1 / np.cos(dec))
    rng = np.random.default_rng(seed)
    m = np.arange(ring // 2 + 1)
    ell = m[None, :] * (nx_sky / ring) / np.cos(dec)[:, None]
    coef = (rng.normal(size=ell.shape) + 1j * rng.normal(size=ell.shape)) * ((ell <= lmax) & (m > 0))
    rows = np.fft.irfft(coef, ring, axis=1)
    positions, extract, stitch = MODES[mode]
    t0 = time.perf_counter()
    tiles = geometry.extract_band(rows, tiling, 0, extract, polefix=False, dtype=np.float64,
                                  extraction=positions)
    num, den = geometry.stitch_band(tiles[:, None], tiling, 0, stitch, extraction=positions)
    seconds = time.perf_counter() - t0
    p_in = np.abs(np.fft.rfft(rows, axis=1)) ** 2
    p_out = np.abs(np.fft.rfft(num[0] / den[0], axis=1)) ** 2
    ratio = [p_out[(ell >= lo) & (ell < hi)].sum() / p_in[(ell >= lo) & (ell < hi)].sum()
             for lo, hi in itertools.pairwise(edges)]
    return np.array(ratio), seconds


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--res", type=float, default=0.5, help="pixel size [arcmin]")
    ap.add_argument("--tile", type=int, default=128)
    ap.add_argument("--overlap", type=int, default=20)
    ap.add_argument("--ring", type=int, default=None, help="ring length [pixels] (default: the full sky's)")
    ap.add_argument("--lmax", type=float, default=10000, help="band limit of the input rows")
    ap.add_argument("--edges", type=float, nargs="+", default=[2000, 4000, 6000, 7000, 8000, 9000])
    ap.add_argument("--decs", type=float, nargs="+", default=[0, 1, 3, 6, 10, 20, 45, 60, 80])
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=list(MODES))
    args = ap.parse_args()
    ring = args.ring or round(360 * 60 / args.res)
    edges = np.asarray(args.edges)
    print(f"{args.res}' pixels, {args.tile}-px tiles, overlap {args.overlap}, ring {ring} px, "
          f"input l <= {args.lmax:g}")
    print("l bins: " + "  ".join(f"[{lo:g}, {hi:g})" for lo, hi in itertools.pairwise(edges)))
    for mode in args.modes:
        print(f"\n{mode} ({' + '.join(MODES[mode][1:])} on the {MODES[mode][0]} positions)")
        for dec0 in args.decs:
            ratio, sec = transfer(dec0, args.res, args.tile, args.overlap, ring, args.lmax, edges, mode)
            cells = " ".join(f"{r:6.4f}" for r in ratio)
            print(f"  dec {dec0:5.1f}: {cells}   ({sec:.2f} s per band)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
