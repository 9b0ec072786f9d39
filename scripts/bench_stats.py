"""Time each validation statistic on a full-sky CAR product at the demo resolution (4', lmax 1250) and
on a 0.5' patch; prints a table of medians over --repeat runs.

    nice -n 10 python scripts/bench_stats.py [--repeat 3] [--res 4.0] [--patch-deg 10]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from pixell import curvedsky, enmap

from mmdl import geometry
from mmdl import stats as S
from mmdl.sky import normalize, theory_spectra


def timeit(fn, repeat):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--res", type=float, default=4.0)
    ap.add_argument("--patch-deg", type=float, default=10.0)
    args = ap.parse_args()
    rows = []

    shape, wcs = geometry.fullsky_geometry(args.res)
    lmax = S.default_lmax(S.as_map(enmap.zeros(shape, wcs)))
    th = theory_spectra(6000)
    kappa = curvedsky.alm2map(curvedsky.rand_alm(th["kk"][: lmax + 1], lmax=lmax, seed=1),
                              enmap.zeros(shape, wcs))
    rng = np.random.default_rng(0)
    src = enmap.ndmap((rng.random(shape) < 0.01) * rng.pareto(1.5, shape) * 20.0, wcs)
    alm = S.map2alm(kappa, lmax)
    label = f"full sky {shape[0]}x{shape[1]} ({args.res}'), lmax {lmax}"
    cases = [
        ("power spectrum (map2alm + alm2cl)", lambda: S.power_spectrum(kappa, lmax=lmax)),
        ("cross spectrum of two maps", lambda: S.power_spectrum(kappa, src, lmax=lmax)),
        ("one-point PDF", lambda: S.one_point_pdf(kappa)),
        ("Minkowski, 100 tiles of 128 px, 33 thresholds",
         lambda: S.minkowski_tiles(kappa, np.linspace(-3, 5, 33), transform=lambda x: normalize(x, "kappa"))),
        ("source counts", lambda: S.source_counts(src)),
        ("bispectrum, lmax 1000, 10 bins (from alm)",
         lambda: S.bispectrum(None, S.default_edges(1000, 10), alm=_resize(alm, lmax, 1000))),
        ("squeezed bispectrum, lmax 1000 (from alm)",
         lambda: S.squeezed_bispectrum(None, edges=S.default_edges(1000, 10, lmin=100),
                                       alm=_resize(alm, lmax, 1000))),
    ]
    for name, fn in cases:
        rows.append((label, name, *timeit(fn, args.repeat)))

    # lensing on the report's 20-degree equatorial patch of this map
    n = round(20 / (args.res / 60))
    pk = kappa[shape[0] // 2 - n // 2: shape[0] // 2 + n // 2, :n]
    lmax_cmb = int(min(3000, 0.9 * 180 * 60 / args.res))
    t = enmap.rand_map(pk.shape, pk.wcs, th["unlensed_tt"][None, None], seed=2)

    def qe():
        obs = S.observe(S.lens_patch(t, pk))
        return S.reconstruct_kappa(enmap.ndmap(obs, pk.wcs), th["lensed_tt"], lmax=lmax_cmb)

    rows.append((label, f"lensing: lens + QE on the 20 deg patch {pk.shape[0]}^2, lmax {lmax_cmb}",
                 *timeit(qe, args.repeat)))

    # a 0.5' patch
    pshape, pwcs = geometry.patch_geometry([[-args.patch_deg / 2, 0], [args.patch_deg / 2, args.patch_deg]],
                                           0.5)
    ell = np.arange(20001.0)
    ps = np.zeros_like(ell)
    ps[2:] = 1e-7 * (ell[2:] / 1000) ** -2
    pm = enmap.rand_map(pshape, pwcs, ps[None, None], seed=3)
    psrc = enmap.ndmap((rng.random(pshape) < 0.01) * rng.pareto(1.5, pshape) * 20.0, pwcs)
    plabel = f"patch {pshape[0]}x{pshape[1]} (0.5', {args.patch_deg:g} deg)"
    tcmb = enmap.rand_map(pshape, pwcs, th["unlensed_tt"][None, None], seed=4)
    pcases = [
        ("flat power spectrum", lambda: S.flat_power_spectrum(pm, edges=np.linspace(100, 20000, 60))),
        ("one-point PDF", lambda: S.one_point_pdf(pm)),
        ("Minkowski, whole patch, 33 thresholds",
         lambda: S.minkowski_functionals(pm, np.linspace(-3, 5, 33), pixel_size=0.5)),
        ("source counts", lambda: S.source_counts(psrc)),
        ("flat bispectrum, 10 bins to l 10000",
         lambda: S.flat_bispectrum(pm, S.default_edges(10000, 10, lmin=100))),
        ("lensing: lens + QE, lmax 3000", lambda: S.reconstruct_kappa(
            enmap.ndmap(S.observe(S.lens_patch(tcmb, pm)), pwcs), th["lensed_tt"])),
    ]
    for name, fn in pcases:
        rows.append((plabel, name, *timeit(fn, args.repeat)))

    print(f"| map | statistic | median [s] | min [s] |  (repeat {args.repeat})")
    print("|---|---|---:|---:|")
    for lab, name, med, mn in rows:
        print(f"| {lab} | {name} | {med:.2f} | {mn:.2f} |")


def _resize(alm, lin, lout):
    import healpy as hp

    return hp.resize_alm(alm, lin, lin, lout, lout)


if __name__ == "__main__":
    main()
