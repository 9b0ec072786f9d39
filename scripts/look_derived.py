"""Cutouts (20 x 20 deg) of maps computed on read: cib 350, radio 90, tsz 90 and total 219 GHz of
one realization at three declinations (-18 deg lies on the first chunk-row boundary at 4'), to see
that sources are >= 0, tSZ is a decrement, and no seam marks a chunk edge.

    mmdl generate --preset demo --seed 0 --root /tmp/look
    python scripts/look_derived.py --root /tmp/look --out derived-maps-demo.png
"""

import argparse

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import mmdl

DECS = (-48, -18, 30)  # [deg] box centres
MAPS = (("cib", 350), ("radio", 90), ("tsz", 90), ("total", 219))  # (component, GHz)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="derived-maps.png")
    args = ap.parse_args()
    fig, axes = plt.subplots(len(DECS), len(MAPS), figsize=(16, 11))
    for i, dec in enumerate(DECS):
        for j, (comp, freq) in enumerate(MAPS):
            da = mmdl.open_product(args.seed, comp, freq, root=args.root)
            v = np.asarray(mmdl.cutout(da, [-10, 10, dec - 10, dec + 10]).values)  # uK_CMB
            lo, hi = np.percentile(v, [1, 99.5])
            cmap = "RdBu_r" if comp in ("tsz", "total") else "magma"
            axes[i, j].imshow(v, origin="lower", vmin=lo, vmax=hi, cmap=cmap)
            axes[i, j].set_title(f"{comp} {freq} GHz, dec {dec}: min {v.min():.3g}, max {v.max():.3g} uK",
                                 fontsize=8)
            print(f"{comp} {freq} GHz dec {dec}: min {v.min():.4g} uK, non-zero {(v != 0).mean():.3f}")
    fig.tight_layout()
    fig.savefig(args.out, dpi=70)


if __name__ == "__main__":
    main()
