"""Where do the stripes come from? The grid-axis power of each smooth field, step by step.

    python scripts/diagnose_stripes.py --root WORK [--model DIR] [--seed 0] [--mock-seed 2000]
                                       [--pairs 1] [--calibration-v1 NPZ]
                                       [--out docs/figures/stripes.png] [--json stripes.json]

Steps, each measured with ``mmdl.stats.grid_axis_power`` (R ~ 1 for statistically isotropic maps):

1. ``mock``: the mock sky the model was trained on (the truth);
2. ``tiles``: that mock map cut into the preset's tiles and stitched back, no network (what the
   tile engine, its interpolation and its taper do alone);
3. ``network``: the model's raw stitched output for ``--seed`` (the pipeline up to ``stitch``);
4. ``+ 2-D transfer``, ``+ 1-D transfer``, ``+ kappa mixing``, ``+ pixel table``,
   ``+ modulation``: the model's calibrated corrections (``mmdl.pipeline.corrections``), in the
   pipeline's order.

The figure shows, per field, the same 10 x 10 deg cutout (dec 0) after each step, with R in the
title. Writes a JSON record of the ratios, and per step the power over the mock's and the
correlation with kappa less the mock's, in ``validate_demo.py``'s bins, and the share of the
map's pixel variance that multipoles up to lmax hold, averaged over ``--pairs``
realizations ``--seed`` + i against mocks ``--mock-seed`` + i (R and the figure: the first pair).
With the calibration's own seeds and mocks (``--seed 300 --mock-seed 10300 --pairs 3`` for the
demo model) it shows what each correction leaves of the spectra it was fitted to.
``--calibration-v1 NPZ`` applies a version-1 calibration (mmdl 0.1, which the pipeline now
refuses) in its own order (pixel tables first, the source-map mixing ignored here), to show what
the first demo calibration did.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from pixell import curvedsky, enmap

from mmdl import geometry, stats
from mmdl.geometry.harmonics import car_alm
from mmdl.geometry.tiles import SMOOTH_METHODS
from mmdl.mock import mock_sky
from mmdl.pipeline.calibration import Calibration
from mmdl.pipeline.corrections import (
    apply_kappa_mixing,
    apply_pixel_table,
    apply_source_modulation,
    apply_transfer_1d,
    apply_transfer_2d,
    table_area,
)
from mmdl.pipeline.model import load_model
from mmdl.pipeline.presets import load_preset
from mmdl.pipeline.run import Realization
from mmdl.products import NETWORK_CHANNELS, SMOOTH_FIELDS


def tiles_round_trip(m, real) -> np.ndarray:
    """``m`` cut into the realization's tiles and stitched back (the preset's smooth-field methods)."""
    tiling, mode = real.tiling, real.preset.tile_extraction
    extract, stitch = SMOOTH_METHODS[mode]
    bands = ((b, geometry.extract_band(m, tiling, b, method=extract, extraction=mode)[:, None])
             for b in range(tiling.rows))
    return geometry.stitch_map(bands, tiling, stitch, extraction=mode)[0]


def read_v1(path) -> Calibration:
    """The smooth-field corrections of a version-1 ``calibration.npz`` (no validation)."""
    with np.load(path) as f:
        a = {k: np.asarray(f[k]) for k in f.files}
    comps = SMOOTH_FIELDS
    return Calibration(
        transfer_2d={c: (a[f"tf2d_{c}_py"], a[f"tf2d_{c}_px"]) for c in comps if f"tf2d_{c}_py" in a},
        transfer_1d={c: a[f"tf1d_{c}"] for c in comps if f"tf1d_{c}" in a},
        pixel_tables={c: (a[f"pix_{c}_in"], a[f"pix_{c}_out"]) for c in comps if f"pix_{c}_in" in a},
        mixing={c: (a[f"mix_{c}_alpha"], a[f"mix_{c}_beta"]) for c in comps if f"mix_{c}_beta" in a},
        version=1)


def steps(real, mock, seed_maps, cal) -> dict:
    """{field: [(step, map), ...]} for the smooth fields; ``cal`` version 1 applies the pixel
    tables first, version 2 (the pipeline's) last."""
    shape, wcs, lmax = real.shape, real.stored_wcs, real.preset.lmax
    out = {}
    corrected_kappa = None
    for name in SMOOTH_FIELDS:  # kappa first: the mixing uses the corrected kappa
        raw = seed_maps[NETWORK_CHANNELS.index(name)]
        truth = mock.maps[name]
        seq = [("mock", truth), ("tiles", tiles_round_trip(truth, real)), ("network", raw)]
        m = raw
        if cal.version == 1 and name in cal.pixel_tables:
            m = apply_pixel_table(m, *cal.pixel_tables[name])
            seq.append(("+ pixel table", m))
        if name in cal.transfer_2d:
            m = apply_transfer_2d(m, *cal.transfer_2d[name])
            seq.append(("+ 2-D transfer", m))
        if cal.transfer_1d_applies(name):
            m = apply_transfer_1d(m, shape, wcs, cal.transfer_1d[name], lmax)
            seq.append(("+ 1-D transfer", m))
        if name == "kappa":
            corrected_kappa = car_alm(np.asarray(m, np.float32), shape, wcs, lmax)
        if name in cal.mixing:
            alpha, beta = cal.mixing[name]
            m = apply_kappa_mixing(np.asarray(m, np.float32), corrected_kappa, shape, wcs, alpha, beta, lmax)
            seq.append(("+ kappa mixing", m))
        if cal.version != 1 and name in cal.pixel_tables:
            m = apply_pixel_table(m, *cal.pixel_tables[name])
            seq.append(("+ pixel table", m))
        if name in cal.modulation:  # the tSZ decrement's, last
            m = apply_source_modulation(np.asarray(m, np.float32), corrected_kappa, shape, wcs,
                                        cal.modulation[name], lmax,
                                        table_area(name, shape, wcs, cal.tsz_table_area),
                                        np.inf, sign=-1)
            seq.append(("+ modulation", m))
        out[name] = seq
    return out


def ell_edges(lmax: int) -> np.ndarray:
    """``validate_demo.py``'s multipole bins: 12 logarithmic bins from 42 to lmax."""
    return np.unique(np.geomspace(42, lmax + 1, 13).astype(int))


def step_spectra(table, mock, lmax: int, wcs) -> dict:
    """{field: {step: (binned power over the mock's, binned r with kappa less the mock's, the share
    of the map's pixel variance at multipoles 1..lmax)}}, and {field: {"mock": (that share,)}}: r of
    each step's map with the last kappa step (the corrected kappa), in :func:`ell_edges`' bins."""
    edges = ell_edges(lmax)

    def alm(m):
        return curvedsky.map2alm(enmap.ndmap(np.asarray(m, np.float64), wcs), lmax=lmax)

    def binned(cl):
        return stats.bin_spectrum(cl, edges)[1]

    def r(ka, xa):
        cross, kk, xx = (binned(curvedsky.alm2cl(a, b)) for a, b in ((ka, xa), (ka, ka), (xa, xa)))
        return cross / np.sqrt(kk * xx)

    def within_lmax(m, cl) -> float:
        """The share of a map's pixel variance (area-weighted) that its multipoles 1..lmax hold."""
        m, w = np.asarray(m, np.float64), enmap.pixsizemap(m.shape, wcs)
        var = np.sum(w * (m - np.sum(w * m) / w.sum()) ** 2) / w.sum()
        ell = np.arange(1, len(cl))
        return float(np.sum((2 * ell + 1) * cl[1:]) / (4 * np.pi) / var)

    k_net, k_mock = alm(table["kappa"][-1][1]), alm(mock.maps["kappa"])
    out = {}
    for name, seq in table.items():
        ref = alm(mock.maps[name])
        ref_cl = curvedsky.alm2cl(ref)
        ref_power, ref_r = binned(ref_cl), r(k_mock, ref)
        out[name] = {"mock": (within_lmax(mock.maps[name], ref_cl),)}
        for step, m in seq[1:]:
            a = alm(m)
            dr = r(k_net, a) - ref_r if name != "kappa" else np.zeros(len(edges) - 1)
            cl = curvedsky.alm2cl(a)
            out[name][step] = (binned(cl) / ref_power, dr, within_lmax(m, cl))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, required=True, help="work root for the pipeline run")
    p.add_argument("--model", default=None, help="model directory (default: the preset's)")
    p.add_argument("--preset", default="demo")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mock-seed", type=int, default=2000)
    p.add_argument("--pairs", type=int, default=1,
                   help="spectra averaged over seeds seed + i against mocks mock-seed + i, i < PAIRS")
    p.add_argument("--calibration-v1", type=Path, default=None,
                   help="apply this version-1 calibration.npz instead of the model's")
    p.add_argument("--out", type=Path, default=None, help="figure (PNG)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    model = load_model(args.model or load_preset(args.preset).model, calibration=not args.calibration_v1)
    real = Realization(args.seed, args.preset, args.root, model)
    cal = read_v1(args.calibration_v1) if args.calibration_v1 else model.calibration
    seed_maps = list(real.raw_maps())
    mock = mock_sky(args.mock_seed, real.shape, real.wcs, real.preset.lmax)
    record = {}
    table = steps(real, mock, seed_maps, cal)
    lmax = real.preset.lmax
    pair_spectra = [step_spectra(table, mock, lmax, real.wcs)]
    for i in range(1, args.pairs):  # the other pairs' spectra only
        other = Realization(args.seed + i, args.preset, args.root, model)
        other_mock = mock_sky(args.mock_seed + i, real.shape, real.wcs, lmax)
        pair_spectra.append(step_spectra(steps(other, other_mock, list(other.raw_maps()), cal), other_mock,
                                         lmax, real.wcs))
    spectra = {}
    for name, seq in table.items():
        record[name], spectra[name] = {}, {}
        for step, m in seq:
            r = stats.grid_axis_power(enmap.ndmap(np.asarray(m, np.float64), real.wcs))
            record[name][step] = {"ratio": r["ratio"], "error": r["error"]}
            line = f"{name:6s} {step:16s} R = {r['ratio']:.2f} +- {r['error']:.2f}"
            share = float(np.mean([p[name][step][-1] for p in pair_spectra]))
            spectra[name][step] = {"variance_within_lmax": round(share, 3)}
            line += f"  variance at l <= lmax {share:.2f}"
            if step != "mock":
                power, dr = (np.mean([p[name][step][j] for p in pair_spectra], axis=0) for j in (0, 1))
                spectra[name][step].update(power_over_mock=np.round(power, 3).tolist(),
                                           r_minus_mock=np.round(dr, 3).tolist())
                line += f"  power/mock {np.round(power[[0, 5, -1]], 2)} (bins 1, 6, 12)"
            print(line)
    if args.json:
        args.json.write_text(json.dumps({"model": str(real.model.path), "seed": args.seed,
                                         "calibration": str(args.calibration_v1 or "the model's"),
                                         "mock_seed": args.mock_seed, "pairs": args.pairs,
                                         "grid_axis_power": record, "ell_edges": ell_edges(lmax).tolist(),
                                         "spectra": spectra}, indent=1))
    if args.out:
        ncol = max(len(seq) for seq in table.values())
        fig, axes = plt.subplots(len(table), ncol, figsize=(2.6 * ncol, 2.8 * len(table)), squeeze=False)
        dec = np.degrees(geometry.row_dec(real.shape, real.wcs))
        y0 = int(np.argmin(np.abs(dec - 5.0)))
        n = round(10 * 60 / real.preset.res_arcmin)
        for i, (name, seq) in enumerate(table.items()):
            ref = np.asarray(seq[0][1])[y0:y0 + n, :n]
            lim = np.percentile(np.abs(ref), 99.5) or 1.0
            for j in range(ncol):
                ax = axes[i, j]
                ax.set_xticks([])
                ax.set_yticks([])
                if j >= len(seq):
                    ax.axis("off")
                    continue
                step, m = seq[j]
                ax.imshow(np.asarray(m)[y0:y0 + n, :n], cmap="RdBu_r", vmin=-lim, vmax=lim, origin="lower")
                ax.set_title(f"{name}: {step}\nR = {record[name][step]['ratio']:.2f}", fontsize=8)
        fig.suptitle(f"grid-axis power R, step by step ({real.model.name}, seed {args.seed}; "
                     f"10 x 10 deg at dec 5 to 15)", fontsize=9)
        fig.tight_layout()
        args.out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.out, dpi=90)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
