"""Benchmark the realization pipeline: time and peak memory per stage.

1. the demo preset (4', 64-pixel tiles) with a random-weight model of the demo's size;
2. the paper preset (0.5', paper-size networks with random weights) on a dec band of the sky
   (patch mode, |dec| < ``--band-deg``), projected to the full 0.5' sky: the band-parallel stages
   (bands, products) scale with the number of tile rows, the full-sky stages (kappa, stitch,
   corrections) are measured as they are, and the lensing stage is projected from the number of
   lensing calls a full sky needs (each costs about one full-sky transform).

Each run is a fresh process; peak RSS is each stage's own VmHWM (reset at the stage's start). Usage:
``python scripts/bench_pipeline.py [--skip-paper] [--band-deg 1.0] [--workdir DIR]``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

CHILD = """
import json, sys, time, torch
from mmdl import nets
from mmdl.pipeline.model import save_model_dir
from mmdl.pipeline.cmb import lens_band_rows
from mmdl.pipeline.run import Realization
cfg = json.loads(sys.argv[1])
torch.manual_seed(0)
pix = nets.UNetGenerator(**cfg["pixgan"]).eval()
vae = nets.VAEGANGenerator(**cfg["vaegan"]).eval()
model = save_model_dir(cfg["work"] + "/model", pix, vae, name="random-" + cfg["preset"],
                       trained_on="nothing: random weights")
real = Realization(0, cfg["preset"], cfg["work"] + "/root", str(model), patch=cfg.get("patch"))
t0 = time.perf_counter()
s = real.run(progress=False)
print(json.dumps({"stages": s.stages, "total": time.perf_counter() - t0, "bands": len(real.bands),
                  "lens_calls": -(-real.shape[0] // lens_band_rows(real.shape[1])),
                  "rows": real.tiling.rows,
                  "tiles": real.n_tiles,
                  "cut_rows": (real.cut[1] - real.cut[0]) if real.cut else real.shape[0],
                  "ny": real.shape[0]}))
"""

DEMO_NETS = {"pixgan": {"base": 16, "depth": 6, "max_width": 128, "tile": 64},
             "vaegan": {"base": 16, "depth": 4, "tile": 64}}
PAPER_NETS = {"pixgan": {}, "vaegan": {}}


def run(cfg):
    out = subprocess.run([sys.executable, "-c", CHILD, json.dumps(cfg)], capture_output=True, text=True,
                         check=False)
    if out.returncode:
        raise RuntimeError(out.stderr[-3000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def table(res, title, project=None):
    print(f"\n{title}")
    print("| stage | time [s] | peak RSS [GB] |" + (" projected full sky [s] |" if project else ""))
    print("|---|---|---|" + ("---|" if project else ""))
    total = 0.0
    for stage, rec in res["stages"].items():
        extra = ""
        if project:
            p = project(stage, rec["seconds"])
            total += p
            extra = f" {p:.0f} |"
        print(f"| {stage} | {rec['seconds']:.1f} | {rec['peak_rss_gb']:.2f} |{extra}")
    print(f"| total | {res['total']:.1f} | |" + (f" {total:.0f} ({total / 3600:.2f} h) |" if project else ""))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip-paper", action="store_true")
    ap.add_argument("--band-deg", type=float, default=1.0)
    ap.add_argument("--workdir", type=Path)
    args = ap.parse_args()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="mmdl-bench-pipe-"))
    try:
        demo = run({"preset": "demo", "work": str(work / "demo"), **DEMO_NETS})
        table(demo, f"demo preset (4', {demo['tiles']} tiles of 64 px, random-weight demo-size model), CPU")
        if not args.skip_paper:
            d = args.band_deg
            paper = run({"preset": "paper", "work": str(work / "paper"), "patch": [0.0, 359.99, -d, d],
                         **PAPER_NETS})
            scale_bands = paper["rows"] / paper["bands"]
            scale_rows = paper["ny"] / paper["cut_rows"]

            def project(stage, sec):
                if stage == "bands":
                    return sec * scale_bands
                if stage == "products":
                    return sec * scale_rows
                if stage == "cmb":  # the patch is lensed in one call; the full sky takes lens_calls
                    return sec * paper["lens_calls"]
                return sec

            table(paper, f"paper preset on |dec| < {d} deg of the 0.5' sky "
                         f"({paper['bands']} of {paper['rows']} bands, "
                         f"{paper['tiles']} tiles, paper-size random-weight networks), CPU", project)
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
