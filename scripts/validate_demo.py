"""Validate the shipped demo model against a fresh mock sky (issue acceptance; docs/validation.md).

    python scripts/validate_demo.py --root /tmp/demo-val [--seed 1000] [--mock-seed 2000] [--report DIR]

Generates one realization with the demo preset (the shipped, calibrated demo model) and stores a
fresh mock sky at the same resolution, then compares, over the multipoles between a tile
(64 px x 4' = 4.3 deg, l ~ 42) and the preset's band limit (l = 1250):

- auto spectra of kappa, ksz, tsz, cib, radio at 148 GHz (ratio per bin; target within 10 %);
- cross-correlation coefficients r_l = C_l^{kX} / sqrt(C_l^kk C_l^XX) with kappa (bin averages;
  target within 0.1 of the mock's);
- one-point PDFs of the unit-variance maps (half the L1 distance of histograms) and the 148 GHz
  source counts (dN/dS per deg^2 per flux bin, ratio and distance).

Prints a JSON record (and writes it with ``--json``); ``--report DIR`` also draws ``mmdl report``.
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np

COMPONENTS = ("kappa", "ksz", "tsz", "cib", "radio")


def spectra(maps: dict, wcs, lmax: int) -> dict:
    from pixell import curvedsky, enmap

    alms = {c: curvedsky.map2alm(enmap.ndmap(np.asarray(m, np.float64), wcs), lmax=lmax) for c, m in maps.items()}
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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, required=True)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--mock-seed", type=int, default=2000)
    p.add_argument("--model", default=None, help="model directory (default: the preset's, i.e. the shipped demo)")
    p.add_argument("--json", type=Path)
    p.add_argument("--report", type=Path)
    args = p.parse_args(argv)

    import mmdl
    from mmdl.geometry import fullsky_geometry, row_pixel_area
    from mmdl.mock import mock_sky, store_mock
    from mmdl.pipeline.presets import load_preset
    from mmdl.pipeline.run import generate
    from mmdl.store import group_path

    preset = load_preset("demo")
    shape, wcs = fullsky_geometry(preset.res_arcmin)
    lmax = preset.lmax
    generate(args.seed, preset="demo", root=args.root, model=args.model, progress=False)
    if not group_path(args.root, "mock", args.mock_seed, "car").exists():
        store_mock(mock_sky(args.mock_seed, shape, wcs, lmax), args.root)
    net = {c: np.asarray(mmdl.open_product(args.seed, c, None if c in ("kappa", "ksz") else 148, root=args.root).values)
           for c in COMPONENTS}
    ref = {c: np.asarray(mmdl.open_product(args.mock_seed, c, None if c in ("kappa", "ksz") else 148, root=args.root,
                                           release="mock").values) for c in COMPONENTS}
    edges = np.unique(np.geomspace(42, lmax + 1, 13).astype(int))
    s_net, s_ref = spectra(net, wcs, lmax), spectra(ref, wcs, lmax)
    record = {"seed": args.seed, "mock_seed": args.mock_seed, "ell_edges": edges.tolist(), "auto": {}, "r": {},
              "pdf_distance": {}, "counts": {}}
    for c in COMPONENTS:
        ratio = binned(s_net[c], edges) / binned(s_ref[c], edges)
        record["auto"][c] = {"ratio": np.round(ratio, 3).tolist(), "max_abs_dev": float(np.max(np.abs(ratio - 1)))}
        record["pdf_distance"][c] = pdf_distance(net[c].ravel(), ref[c].ravel())
    for c in COMPONENTS[1:]:
        rn = binned(s_net[f"kappa x {c}"], edges) / np.sqrt(binned(s_net["kappa"], edges) * binned(s_net[c], edges))
        rr = binned(s_ref[f"kappa x {c}"], edges) / np.sqrt(binned(s_ref["kappa"], edges) * binned(s_ref[c], edges))
        record["r"][c] = {"net": np.round(rn, 3).tolist(), "mock": np.round(rr, 3).tolist(),
                          "max_abs_diff": float(np.max(np.abs(rn - rr)))}
    area = row_pixel_area(shape, wcs)[:, None] * np.ones((1, shape[1]))
    fedges = np.geomspace(0.1, 7.0, 15)
    for c in ("cib", "radio"):
        cn, cr = counts(net[c], area, fedges), counts(ref[c], area, fedges)
        ok = cr > 0
        record["counts"][c] = {"flux_edges_mjy": np.round(fedges, 3).tolist(),
                               "ratio": np.round(np.where(ok, cn / np.where(ok, cr, 1), np.nan), 3).tolist(),
                               "median_abs_log10_ratio": float(np.median(np.abs(np.log10(np.maximum(cn[ok], 1e-12) / cr[ok]))))}
    text = json.dumps(record, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text)
    if args.report:
        from mmdl.report import build_report

        build_report(args.seed, reference=f"mock:{args.mock_seed}", root=args.root, out=args.report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
