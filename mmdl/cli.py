"""The ``mmdl`` command line. Each command imports only the layers it needs."""

from __future__ import annotations

import argparse
import sys
import time


def _cmd_products(args) -> int:
    from mmdl.products import PRODUCTS

    print(f"{'key':<12} {'component':<10} {'freq [GHz]':>10} {'stokes':>6}  units    reference file (seed 0)")
    for p in PRODUCTS:
        freq = "-" if p.frequency is None else str(p.frequency)
        print(f"{p.key:<12} {p.component:<10} {freq:>10} {p.stokes or '-':>6}  {p.units:<8} {p.reference_filename(0)}")
    print(f"{len(PRODUCTS)} products")
    return 0


def _cmd_roundtrip(args) -> int:
    """Cut a band-limited Gaussian sky and a point-source sky into tiles, stitch them back."""
    import numpy as np
    from pixell import curvedsky, enmap, utils

    from mmdl import geometry, products
    from mmdl.sky import theory_spectra

    shape, wcs = geometry.fullsky_geometry(args.res)
    tiling = geometry.tiling_for(shape, wcs, tile=args.tile, overlap=args.overlap)
    lmax = int(180 * 60 / args.res / 4)
    print(f"full sky {shape[0]} x {shape[1]} at {args.res}', tile grid {tiling.rows} x {tiling.cols} "
          f"({tiling.n_tiles} tiles of {args.tile} px, overlap {args.overlap})")
    cl = theory_spectra(lmax)["kk"]
    kappa = np.asarray(curvedsky.alm2map(curvedsky.rand_alm(cl, lmax=lmax, seed=args.seed), enmap.zeros(shape, wcs)))
    rng = np.random.default_rng(args.seed)
    sources = np.zeros(shape)
    n = tiling.n_tiles * 2
    sources[rng.integers(0, shape[0], n), rng.integers(0, shape[1], n)] = rng.pareto(1.5, n) + 1
    dec = np.abs(enmap.pix2sky(shape, wcs, [np.arange(shape[0]), np.zeros(shape[0])])[0] / utils.degree)
    area = np.asarray(enmap.pixsizemap(shape, wcs))
    kappa_spec, radio_spec = products.component("kappa"), products.component("radio")
    cases = (("kappa (C_L^kk, l < lmax/4)", kappa, "kappa", kappa_spec.extract, kappa_spec.stitch),
             ("kappa (C_L^kk, l < lmax/4)", kappa, "kappa", kappa_spec.extract, "cubic"),
             ("point sources", sources, "radio", radio_spec.extract, radio_spec.stitch))
    for name, m, comp, extract, stitch in cases:
        t0 = time.perf_counter()
        bands = ((b, geometry.extract_band(m, tiling, b, method=extract)[:, None]) for b in range(tiling.rows))
        out = geometry.stitch_map(bands, tiling, stitch)[0]
        dt = time.perf_counter() - t0
        print(f"\n{name}: extract '{extract}' + stitch '{stitch}', {dt:.1f} s ({tiling.n_tiles / dt:.0f} tiles/s)")
        for lo, hi in ((0, 30), (30, 60), (60, 80)):
            sel = (dec >= lo) & (dec < hi)
            if comp == "kappa":
                rel = np.sqrt(np.mean((out[sel] - m[sel]) ** 2) / np.mean(m[sel] ** 2))
                print(f"  |dec| in [{lo}, {hi}) deg: relative RMS residual {rel:.2e}")
            else:
                flux = (out * area)[sel].sum() / (m * area)[sel].sum() - 1
                print(f"  |dec| in [{lo}, {hi}) deg: relative flux change {flux:+.2e}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mmdl", description="Deep-learning simulations of the millimetre-wave sky.")
    ap.add_argument("--version", action="version", version=f"mmdl {__import__('mmdl').__version__}")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("products", help="list the 29 products of a realization")
    p.set_defaults(func=_cmd_products)

    p = sub.add_parser("roundtrip", help="tile a Gaussian and a point-source sky and stitch them back")
    p.add_argument("--res", type=float, default=4.0, help="resolution [arcmin] (default 4; the paper uses 0.5)")
    p.add_argument("--tile", type=int, default=128, help="tile size [pixels]")
    p.add_argument("--overlap", type=int, default=20, help="tile overlap and taper width [pixels]")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_cmd_roundtrip)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ValueError as err:
        print(f"mmdl: error: {err}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
