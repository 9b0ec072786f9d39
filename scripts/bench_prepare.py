"""Time and peak memory of preparing primary patches, measured on a mock-sky dec band and projected
to the full S10 preparation (25 rotations, 0.5', 128-px patches, 200,000/30,000/30,000).

    python scripts/bench_prepare.py [--res 0.5] [--dec-max 2.5] [--lmax-probe 1500 3000]

Measured on the |dec| < ``--dec-max`` band (default 2.5 deg, a quarter of the paper's 10 deg band:
the 0.5' mock on the full 10 deg band needs more than 19 GB, float64 maps and their FFTs, and was
killed on this 24 GB machine), then scaled by the ratio of band rows, in one run:

1. ``mock band``: the mock sky drawn directly on the |dec| < 10 deg band at ``--res`` (the mock
   itself, not part of an S10 preparation);
2. ``patches``: one rotation's share of the paper's counts (8,000 + 1,200 + 1,200 patches) cut from
   that band and written to Zarr;
3. ``synthesis``: one component's band synthesised from alm at lmax 10000 (``curvedsky.alm2map``
   on the band rows), the per-rotation, per-component harmonic cost of S10;
4. ``rotation``: the three smooth components rotated together (``mmdl.train.s10.rotate_alm`` on
   their stack, ``ducc0.sht.rotate_alm``) at the probe lmax values, the largest scaled as lmax^3
   to 10000 (the cost grows at least as fast as lmax^3 between the probes here);
   beside it, the baseline of the same run: ``healpy.rotate_alm`` on one component at the same
   probes (the former route, three times per rotation);
5. ``sources``: rotating and binning 1e7 catalogue positions (S10 holds ~1e8 IR + radio sources
   after the octant copies), scaled linearly.

The S10 projection is 25 x (rotation + 3 x synthesis + sources + patches), the healpy baseline's
25 x (3 x (rotation + synthesis) + sources + patches), plus the one-off
HEALPix analyses (3 x map2alm at nside 8192, not measured here: about an hour each on 2 cores by
the same lmax^3 scaling of the rotation probes is an upper bound quoted, not measured).
Peak memory is the process's VmHWM after each phase.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--res", type=float, default=0.5)
    p.add_argument("--dec-max", type=float, default=2.5)
    p.add_argument("--lmax-probe", type=int, nargs="+", default=(1500, 3000))
    p.add_argument("--sources", type=int, default=10_000_000)
    p.add_argument("--threads", type=int, default=0,
                   help="ducc0 rotation threads (0: all cores; healpy's follow OMP_NUM_THREADS)")
    args = p.parse_args(argv)
    import healpy

    from mmdl.mock import mock_sky
    from mmdl.pipeline.process import peak_rss_gb as rss_gb
    from mmdl.train import s10
    from mmdl.train.patches import band_geometry, prepare_patches

    lmax = round(5000 / args.res)
    shape, wcs = band_geometry(args.res, args.dec_max)
    scale = band_geometry(args.res, 10.0)[0][0] / shape[0]  # rows of the paper's band / measured rows
    rows = []
    t0 = time.perf_counter()
    sky = mock_sky(0, shape, wcs, lmax)
    rows.append(("mock band (measured)", time.perf_counter() - t0, rss_gb(),
                 f"{shape[0]} x {shape[1]} px, lmax {lmax}"))
    band = sky.network_maps()
    del sky
    tmp = Path(tempfile.mkdtemp())
    try:
        t0 = time.perf_counter()
        share = {k: round(v / scale) for k, v in {"train": 8000, "validation": 1200, "test": 1200}.items()}
        prepare_patches(tmp / "p.zarr", lambda band=band: band, [()], share,
                        tile=128, res_arcmin=args.res, dec_max_deg=args.dec_max, progress=False)
        t_patch = (time.perf_counter() - t0) * scale
        rows.append(("patches (1 rotation)", t_patch, rss_gb(),
                     f"{sum(share.values())} patches of 128 px, Zarr, x {scale:g}"))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    del band
    rng = np.random.default_rng(0)
    alm = (rng.standard_normal((lmax + 1) * (lmax + 2) // 2) + 0j).astype(np.complex128)
    t0 = time.perf_counter()
    s10.synthesize_rows(alm, shape, wcs)
    t_syn = (time.perf_counter() - t0) * scale
    rows.append(("synthesis (1 component)", t_syn, rss_gb(), f"alm2map lmax {lmax} on the band, x {scale:g}"))
    del alm
    probes, baseline = [], []
    for lp in args.lmax_probe:
        n = (lp + 1) * (lp + 2) // 2
        a = (rng.standard_normal((3, n)) + 1j * rng.standard_normal((3, n))).astype(np.complex128)
        t0 = time.perf_counter()
        s10.rotate_alm(a, 45, 40, nthreads=args.threads)
        probes.append((lp, time.perf_counter() - t0))
        one = a[0].copy()
        t0 = time.perf_counter()
        healpy.rotate_alm(one, np.radians(45), np.radians(40), 0.0)
        baseline.append((lp, time.perf_counter() - t0))
    t_rot = max(probes)[1] * (lmax / max(probes)[0]) ** 3
    t_base = max(baseline)[1] * (lmax / max(baseline)[0]) ** 3
    rows.append(("rotation (3 components)", t_rot, rss_gb(),
                 "ducc0 rotate_alm on the stack " + ", ".join(f"{t:.1f} s at {lp}" for lp, t in probes)
                 + f", the largest x (l/lp)^3 to {lmax}"))
    rows.append(("baseline: healpy (1 comp.)", t_base, rss_gb(),
                 "healpy rotate_alm " + ", ".join(f"{t:.1f} s at {lp}" for lp, t in baseline)
                 + f", the largest x (l/lp)^3 to {lmax}; 3 of them: {3 * t_base / t_rot:.1f}x the stack"))
    ra, dec = rng.uniform(0, 360, args.sources), np.degrees(np.arcsin(rng.uniform(-1, 1, args.sources)))
    flux = rng.pareto(1.5, args.sources)
    t0 = time.perf_counter()
    r2, d2 = s10.rotate_positions(ra, dec, 45, 40)
    s10.place_sources(r2, d2, flux, shape, wcs)
    t_src = (time.perf_counter() - t0) * 1e8 / args.sources
    rows.append(("sources (1e8, scaled)", t_src, rss_gb(), f"measured on {args.sources:.0e} positions"))
    per_rot = t_rot + 3 * t_syn + t_src + t_patch
    per_rot_base = 3 * (t_base + t_syn) + t_src + t_patch
    print(f"{'phase':<26} {'seconds':>9} {'peak RSS [GB]':>14}  note")
    for name, t, m, note in rows:
        print(f"{name:<26} {t:9.1f} {m:14.2f}  {note}")
    print(f"\nS10 per rotation: rotation + 3 x synthesis + sources + patches = {per_rot:.0f} s "
          f"(healpy baseline: {per_rot_base:.0f} s)")
    print(f"S10, 25 rotations: {25 * per_rot / 3600:.1f} h "
          f"(healpy baseline: {25 * per_rot_base / 3600:.1f} h; plus the 3 one-off HEALPix analyses)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
