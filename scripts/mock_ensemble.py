"""Binned auto spectra at 148 GHz of an ensemble of mock skies beside stored realizations: is a
realization's departure from one mock that mock's variance, or the model's own?

    python scripts/mock_ensemble.py --root /tmp/demo-val --seeds 1000-1002 --mocks 2000-2011 \\
        --json ensemble.json

The realizations are read from ``--root`` (``validate_demo.py`` writes them there); the mocks are
drawn in memory at the demo preset's resolution (about 45 s each on 2 cores), or taken from an
earlier record (``--mocks-from``), in the bins of ``validate_demo.py`` (l = 42-1250). Prints, per
component, the realizations' mean over the ensemble's mean per bin, the mocks' scatter (std over
mean) and the largest deviation of any three mocks' mean from the others' (the floor under a
three-pair comparison).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from validate_demo import COMPONENTS, binned, frequency, spectra

import mmdl
from mmdl.cli import _seeds as seed_range  # the CLI's parser: '1000-1002', '1,5,7'
from mmdl.geometry import fullsky_geometry
from mmdl.mock import mock_sky
from mmdl.pipeline.presets import load_preset


def summary(record: dict) -> dict:
    """Per component: the realizations' mean over the mocks' mean, the mocks' scatter and the
    three-mock floor, per bin."""
    out = {}
    for c in COMPONENTS:
        mocks = np.array([m[c] for m in record["mocks"].values()])
        real = np.array([r[c] for r in record["realizations"].values()])
        mean = mocks.mean(0)
        triples = [mocks[i:i + 3] for i in range(0, len(mocks) - 2, 3)]
        floor = [np.max(np.abs(t.mean(0) / np.delete(mocks, range(i * 3, i * 3 + 3), 0).mean(0) - 1))
                 for i, t in enumerate(triples)]
        out[c] = {"realizations_over_mocks": np.round(real.mean(0) / mean, 3).tolist(),
                  "max_abs_dev": float(np.max(np.abs(real.mean(0) / mean - 1))),
                  "mock_scatter": np.round(mocks.std(0) / mean, 3).tolist(),
                  "three_mock_floor": float(max(floor)) if floor else None}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--root", type=Path, required=True, help="store root holding the realizations")
    p.add_argument("--seeds", default="1000-1002", help="realizations in --root (default 1000-1002)")
    p.add_argument("--mocks", default="2000-2011", help="mock seeds drawn in memory (default 2000-2011)")
    p.add_argument("--mocks-from", type=Path, help="take the mocks' spectra from an earlier --json record")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    preset = load_preset("demo")
    shape, wcs = fullsky_geometry(preset.res_arcmin)
    lmax = preset.lmax
    edges = np.unique(np.geomspace(42, lmax + 1, 13).astype(int))
    record = {"ell_edges": edges.tolist(), "realizations": {}, "mocks": {}}
    for seed in seed_range(args.seeds):
        maps = {c: np.asarray(mmdl.open_product(seed, c, frequency(c), root=args.root).values)
                for c in COMPONENTS}
        record["realizations"][seed] = {c: binned(cl, edges).tolist()
                                        for c, cl in spectra(maps, wcs, lmax).items() if c in COMPONENTS}
    if args.mocks_from:
        record["mocks"] = json.loads(args.mocks_from.read_text())["mocks"]
    for seed in [] if args.mocks_from else seed_range(args.mocks):
        sky = mock_sky(seed, shape, wcs, lmax).network_maps(preset.flux_cut_mjy)
        maps = {c: sky[i] for i, c in enumerate(COMPONENTS)}
        record["mocks"][seed] = {c: binned(cl, edges).tolist()
                                 for c, cl in spectra(maps, wcs, lmax).items() if c in COMPONENTS}
    record["summary"] = summary(record)
    text = json.dumps(record, indent=1)
    if args.json:
        args.json.write_text(text)
    print(json.dumps(record["summary"], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
