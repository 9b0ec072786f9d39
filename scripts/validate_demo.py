"""Validate the shipped demo model against a fresh mock sky (issue acceptance; docs/validation.md).

    python scripts/validate_demo.py --root /tmp/demo-val [--seed 1000] [--mock-seed 2000]
                                    [--pairs N] [--report DIR]

Generates one realization with the demo preset (the shipped, calibrated demo model) and stores a
fresh mock sky at the same resolution, then compares, over the multipoles between a tile
(64 px x 4' = 4.3 deg, l ~ 42) and the preset's band limit (l = 1250):

- auto spectra of kappa, ksz, tsz, cib, radio at 148 GHz (ratio per bin; target within 10 %);
- cross-correlation coefficients r_l = C_l^{kX} / sqrt(C_l^kk C_l^XX) with kappa (bin averages;
  target within 0.1 of the mock's);
- one-point PDFs of the unit-variance maps (half the L1 distance of histograms) and the 148 GHz
  source counts (dN/dS per deg^2 per flux bin, ratio and distance);
- checks that cannot be matched by construction (``mmdl.stats``): the grid-axis power ratio of
  every component (stripes, tile seams; ~1 for an isotropic sky), the band-filtered skewness,
  kurtosis and cross-moments with kappa of tsz, cib and radio against a Gaussian field with the
  mock's auto and cross spectra (is the realization closer to the mock than that baseline?), the
  negative and non-zero pixel fractions of the source maps, and the sign of the 148 GHz tSZ.

Prints a JSON record (and writes it with ``--json``); with ``--pairs N`` one record per pair
(seeds and mock seeds counting up) and a summary: the mean over the pairs, and the largest
deviation between the mock skies' own spectra, the floor under any one-pair comparison.
``--report DIR`` also draws ``mmdl report`` for the first pair.
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np
from pixell import enmap

from mmdl import products, stats

COMPONENTS = products.NETWORK_CHANNELS


def frequency(component: str) -> int | None:
    """The frequency [GHz] a component is compared at: the networks' (148), or None (no frequency axis)."""
    return products.REFERENCE_FREQUENCY_GHZ if products.component(component).frequency_axis else None


def spectra(maps: dict, wcs, lmax: int) -> dict:
    from pixell import curvedsky, enmap

    alms = {c: curvedsky.map2alm(enmap.ndmap(np.asarray(m, np.float64), wcs), lmax=lmax)
            for c, m in maps.items()}
    out = {c: curvedsky.alm2cl(a) for c, a in alms.items()}
    for c in COMPONENTS[1:]:
        out[f"kappa x {c}"] = curvedsky.alm2cl(alms["kappa"], alms[c])
    return out


def binned(cl: np.ndarray, edges) -> np.ndarray:
    ell = np.arange(len(cl))
    return np.array([np.sum((2 * ell[a:b] + 1) * cl[a:b]) / np.sum(2 * ell[a:b] + 1)
                     for a, b in itertools.pairwise(edges)])


def pdf_distance(a, b, bins: int = 80) -> float:
    a = (a - a.mean()) / a.std()
    b = (b - b.mean()) / b.std()
    lo, hi = np.percentile(np.concatenate([a, b]), [0.01, 99.99])
    ha, _ = np.histogram(a, bins, (lo, hi))
    hb, _ = np.histogram(b, bins, (lo, hi))
    return 0.5 * float(np.abs(ha / ha.sum() - hb / hb.sum()).sum())


def counts(m_uk, area, edges_mjy):
    from mmdl.sky import uk_to_mjy

    s = uk_to_mjy(m_uk, 148, area).ravel()
    n, _ = np.histogram(s[s > 0], edges_mjy)
    deg2 = np.broadcast_to(area, m_uk.shape).sum() * (180 / np.pi) ** 2
    return n / deg2 / np.diff(edges_mjy)


def validate_pair(seed: int, mock_seed: int, root: Path, model=None) -> dict:
    """One realization against one fresh mock sky: the record described in the module doc."""
    import mmdl
    from mmdl.geometry import fullsky_geometry, row_pixel_area
    from mmdl.mock import mock_sky, store_mock
    from mmdl.pipeline.presets import load_preset
    from mmdl.pipeline.run import generate
    from mmdl.store import group_path

    preset = load_preset("demo")
    shape, wcs = fullsky_geometry(preset.res_arcmin)
    lmax = preset.lmax
    generate(seed, preset="demo", root=root, model=model, progress=False)
    if not group_path(root, "mock", mock_seed, "car").exists():
        store_mock(mock_sky(mock_seed, shape, wcs, lmax), root)
    net = {c: np.asarray(mmdl.open_product(seed, c, frequency(c), root=root).values)
           for c in COMPONENTS}
    ref = {c: np.asarray(mmdl.open_product(mock_seed, c, frequency(c), root=root,
                                           release="mock").values) for c in COMPONENTS}
    edges = np.unique(np.geomspace(42, lmax + 1, 13).astype(int))
    s_net, s_ref = spectra(net, wcs, lmax), spectra(ref, wcs, lmax)
    record = {"seed": seed, "mock_seed": mock_seed, "ell_edges": edges.tolist(), "auto": {}, "r": {},
              "pdf_distance": {}, "counts": {},
              "mock_auto": {c: binned(s_ref[c], edges).tolist() for c in COMPONENTS}}
    for c in COMPONENTS:
        ratio = binned(s_net[c], edges) / binned(s_ref[c], edges)
        record["auto"][c] = {"ratio": np.round(ratio, 3).tolist(),
                             "max_abs_dev": float(np.max(np.abs(ratio - 1)))}
        record["pdf_distance"][c] = pdf_distance(net[c].ravel(), ref[c].ravel())
    for c in COMPONENTS[1:]:
        rn, rr = (binned(s[f"kappa x {c}"], edges) / np.sqrt(binned(s["kappa"], edges) * binned(s[c], edges))
                  for s in (s_net, s_ref))
        record["r"][c] = {"net": np.round(rn, 3).tolist(), "mock": np.round(rr, 3).tolist(),
                          "max_abs_diff": float(np.max(np.abs(rn - rr)))}
    area = row_pixel_area(shape, wcs)[:, None] * np.ones((1, shape[1]))
    fedges = np.geomspace(0.1, 7.0, 15)
    for c in products.SOURCE_MAPS:
        cn, cr = counts(net[c], area, fedges), counts(ref[c], area, fedges)
        ok = cr > 0
        record["counts"][c] = {"flux_edges_mjy": np.round(fedges, 3).tolist(),
                               "ratio": np.round(np.where(ok, cn / np.where(ok, cr, 1), np.nan), 3).tolist(),
                               "median_abs_log10_ratio":
                                   float(np.median(np.abs(np.log10(np.maximum(cn[ok], 1e-12) / cr[ok]))))}
    record["grid_axis_power"] = {}
    for name, maps in (("realization", net), ("mock", ref)):
        axis = {c: stats.grid_axis_power(enmap.ndmap(maps[c], wcs)) for c in COMPONENTS}
        record["grid_axis_power"][name] = {c: {"ratio": round(a["ratio"], 3), "error": round(a["error"], 3)}
                                           for c, a in axis.items()}
    record["moments_vs_gaussian"] = {}
    for c in ("tsz", *products.SOURCE_MAPS):
        cmp = stats.compare_to_gaussian(enmap.ndmap(net[c], wcs), enmap.ndmap(ref[c], wcs),
                                        kappa=enmap.ndmap(net["kappa"], wcs),
                                        reference_kappa=enmap.ndmap(ref["kappa"], wcs), lmax=lmax,
                                        seed=mock_seed)
        record["moments_vs_gaussian"][c] = {k: cmp[k] for k in ("distance", "gaussian_distance", "closer")}
    pixels = {c: stats.source_pixel_fractions(enmap.ndmap(net[c], wcs)) for c in products.SOURCE_MAPS}
    record["source_pixels"] = {c: {k: f[k] for k in ("negative", "nonzero", "min_mjy")}
                               for c, f in pixels.items()}
    record["tsz_148_max_uk"] = float(net["tsz"].max())
    return record


def summarize(records: list[dict]) -> dict:
    """Over several pairs: the mean auto ratio and mean r difference per bin (their max abs), and
    the largest pairwise deviation between the mock skies' own spectra (the realization floor)."""
    out = {"pairs": len(records), "mean_auto_max_abs_dev": {}, "mean_r_max_abs_diff": {},
           "mock_vs_mock_max_dev": {}}
    for c in COMPONENTS:
        mean = np.mean([r["auto"][c]["ratio"] for r in records], axis=0)
        out["mean_auto_max_abs_dev"][c] = float(np.max(np.abs(mean - 1)))
        mocks = np.array([r["mock_auto"][c] for r in records])
        out["mock_vs_mock_max_dev"][c] = (float(np.max(np.abs(mocks[:, None] / mocks[None] - 1)))
                                          if len(records) > 1 else None)
    for c in COMPONENTS[1:]:
        diff = np.mean([np.subtract(r["r"][c]["net"], r["r"][c]["mock"]) for r in records], axis=0)
        out["mean_r_max_abs_diff"][c] = float(np.max(np.abs(diff)))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, required=True)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--mock-seed", type=int, default=2000)
    p.add_argument("--pairs", type=int, default=1,
                   help="validate seeds seed.. seed+N-1 against mock-seed.. mock-seed+N-1, and summarize")
    p.add_argument("--model", default=None,
                   help="model directory (default: the preset's, i.e. the shipped demo)")
    p.add_argument("--json", type=Path)
    p.add_argument("--report", type=Path)
    args = p.parse_args(argv)
    if args.pairs < 1:
        p.error(f"--pairs must be at least 1; got {args.pairs}")

    records = [validate_pair(args.seed + k, args.mock_seed + k, args.root, args.model)
               for k in range(args.pairs)]
    result = records[0] if args.pairs == 1 else {"pairs": records, "summary": summarize(records)}
    text = json.dumps(result, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text)
    if args.report:
        from mmdl.report import build_report

        build_report(args.seed, reference=f"mock:{args.mock_seed}", root=args.root, out=args.report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
