"""Look for seams where one lensing call's rows meet the next's, in a stored realization's lensed CMB.

The lensing stage lenses a full sky in bands of rows (``mmdl.pipeline.cmb.lens_bands``: at 0.5' six
ducc0 calls, each two mirrored runs of rows). A band boundary that does not join smoothly shows as a
jump between two adjacent map rows. For every boundary the script compares the rms over the ring of
T, Q and U's row-to-row difference across it with the median of the same over the 40 rows around it
(1.0: no seam; the differences of a smooth field at 0.5' vary by a few per cent row to row), and
draws 1 x 1 deg cutouts of T centred on three boundaries with the boundary row marked.

Usage: ``python scripts/check_lensing_seams.py --root ROOT --seed 0 [--out seams.png] [--json F]``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import mmdl
from mmdl.pipeline.cmb import lens_bands

WINDOW = 20  # rows on each side of a boundary


def boundaries(ny: int, step: int, backend: str) -> list[int]:
    """Rows r whose successor r + 1 was lensed by another call (``step`` rows per call)."""
    owner = np.empty(ny, int)
    for i, rows in enumerate(lens_bands(0, ny, ny, step, backend)):
        owner[rows] = i
    return [int(r) for r in np.flatnonzero(np.diff(owner) != 0)]


def jump_ratio(m, row: int) -> float:
    """rms of m[row + 1] - m[row] over the ring, over the median of that for rows row +- WINDOW."""
    block = np.asarray(m[row - WINDOW:row + WINDOW + 2], np.float64)
    steps = np.sqrt(np.mean(np.diff(block, axis=0) ** 2, axis=1))
    return float(steps[WINDOW] / np.median(np.delete(steps, WINDOW)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    maps = {s: mmdl.open_product(args.seed, "cmb", stokes=s, root=args.root) for s in "TQU"}
    lensing = maps["T"].attrs["preset"]["lensing"]  # what the realization's lensing did
    ny, nx = maps["T"].shape
    rows = boundaries(ny, lensing["band_rows"], lensing["backend"])
    record = {}
    print("| boundary row | dec [deg] | T | Q | U |")
    print("|---|---|---|---|---|")
    dec = maps["T"]["dec"].values
    for r in rows:
        ratios = {s: jump_ratio(maps[s].data, r) for s in "TQU"}
        record[r] = {"dec": float(dec[r]), **ratios}
        print(f"| {r} | {dec[r]:.2f} | {ratios['T']:.3f} | {ratios['Q']:.3f} | {ratios['U']:.3f} |")
    if args.json:
        args.json.write_text(json.dumps(record, indent=1))
    if args.out:
        picks = [rows[0], rows[len(rows) // 2], rows[-1]]
        half = round(0.5 / abs(float(dec[1] - dec[0])))  # 0.5 deg in rows
        fig, axes = plt.subplots(1, 3, figsize=(13, 4.4))
        for ax, r in zip(axes, picks):
            cut = np.asarray(maps["T"].data[r - half:r + half, nx // 2 - half:nx // 2 + half])
            ax.imshow(cut, origin="lower", cmap="RdBu_r", extent=(-0.5, 0.5, -0.5, 0.5))
            ax.axhline((0.5 + 0.5 / (2 * half)) - 0.5, color="k", lw=0.6, ls=":")
            ax.set_title(f"lensed T, rows {r}/{r + 1} (dec {dec[r]:.1f}), ratio {record[r]['T']:.3f}",
                         fontsize=9)
            ax.set_xlabel("RA offset [deg]")
        axes[0].set_ylabel("dec offset [deg]")
        fig.tight_layout()
        fig.savefig(args.out, dpi=110)


if __name__ == "__main__":
    main()
