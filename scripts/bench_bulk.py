"""Benchmark bulk generation: seeds per hour with 1 and 2 LocalCluster workers, and tiles per second
end to end against the inference-only rate of the same networks, all in one run.

The demo preset (4', 64-pixel tiles, 5000 tiles per seed) with the shipped demo model when it
exists (``mmdl/data/models/demo/model.json``), else a random-weight model of the demo's size
(throughput does not depend on the weights). Each job is ``mmdl generate --seeds ... --workers W``
in a fresh process on a fresh root; its job log gives the job's seconds (cluster start-up
excluded), the tiles and the band tasks' seconds. The inference-only rate (the runner on batches of
normalised kappa tiles, all cores, the preset's batch size) is measured before and after the jobs
and the median taken.

Usage: ``python scripts/bench_bulk.py [--seeds 4] [--workdir DIR]``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from mmdl import nets
from mmdl.pipeline.model import load_model, save_model_dir
from mmdl.pipeline.presets import load_preset

DEMO_NETS = {"pixgan": {"base": 16, "depth": 6, "max_width": 128, "tile": 64},
             "vaegan": {"base": 16, "depth": 5, "tile": 64}}


def model_dir(work: Path) -> tuple[str, str]:
    try:
        return str(load_model("demo").path), "the shipped demo model"
    except FileNotFoundError:
        torch.manual_seed(0)
        pix = nets.UNetGenerator(**DEMO_NETS["pixgan"]).eval()
        vae = nets.VAEGANGenerator(**DEMO_NETS["vaegan"]).eval()
        path = save_model_dir(work / "model", pix, vae, name="random-demo-size", trained_on="nothing: random weights")
        n = sum(p.numel() for p in pix.parameters()) + sum(p.numel() for p in vae.parameters())
        return str(path), f"a random-weight model of the demo's size ({n / 1e6:.2f} M parameters)"


def inference_only(model: str, batch: int, repeat: int = 5) -> float:
    """Tiles/s of the runner alone on normalised kappa tiles, all cores (median of ``repeat``)."""
    torch.set_num_threads(os.cpu_count() or 1)
    run = load_model(model).runner(batch_size=batch, threads=os.cpu_count())
    x = np.random.default_rng(0).normal(size=(4 * batch, 1, 64, 64)).astype(np.float32)
    run(x[:batch])
    rates = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        run(x)
        rates.append(len(x) / (time.perf_counter() - t0))
    return statistics.median(rates)


def job(model: str, root: Path, seeds: int, workers: int) -> dict:
    log = root / "job.jsonl"
    cmd = [sys.executable, "-m", "mmdl.cli", "generate", "--preset", "demo", "--model", model,
           "--seeds", f"0-{seeds - 1}", "--workers", str(workers), "--root", str(root), "--dashboard", "none",
           "--no-progress", "--log", str(log)]
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    if out.returncode:
        raise RuntimeError(out.stdout[-2000:] + out.stderr[-3000:])
    recs = [json.loads(line) for line in log.read_text().splitlines()]
    end = recs[-1]
    seeds_recs = [r for r in recs if r["event"] == "seed" and r["status"] == "committed"]
    band_s = sum(r["stages"]["bands"]["task_seconds"] for r in seeds_recs)
    stage_s = {s: statistics.median(r["stages"][s]["task_seconds"] for r in seeds_recs)
               for s in seeds_recs[0]["stages"]}
    return {"workers": workers, "seeds": end["committed"], "seconds": end["seconds"], "wall": wall,
            "tiles": end["tiles"], "band_task_seconds": band_s, "stage_median": stage_s,
            "peak_rss_gb": max(r["peak_rss_gb"] for r in seeds_recs),
            "seed_seconds": statistics.median(r["seconds"] for r in seeds_recs)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--workdir", type=Path)
    args = ap.parse_args()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="mmdl-bench-bulk-"))
    preset = load_preset("demo")
    try:
        model, what = model_dir(work)
        inf = [inference_only(model, preset.batch_size)]
        runs = []
        for workers in (1, 2):
            root = work / f"root-{workers}"
            runs.append(job(model, root, args.seeds, workers))
            shutil.rmtree(root / "store", ignore_errors=True)  # ~1.2 GB per seed
        inf.append(inference_only(model, preset.batch_size))
        rate = statistics.median(inf)
        cores = os.cpu_count()
        print(f"demo preset (4', 64-px tiles), {what}, {cores} cores, CPU; {args.seeds} seeds per job")
        print(f"inference only (runner, batch {preset.batch_size}, {cores} threads): "
              f"{rate:.1f} tiles/s (runs: {', '.join(f'{r:.1f}' for r in inf)})")
        print()
        print("| workers | job [s] | seeds/hour | scaling efficiency | tiles/s end to end | vs inference only "
              "| band tasks: tiles/s per worker | vs inference only | median seed [s] | peak task RSS [GB] |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        base = None
        for r in runs:
            sph = 3600 * r["seeds"] / r["seconds"]
            base = base or sph
            eff = sph / (base * r["workers"])
            tps = r["tiles"] / r["seconds"]
            band = r["tiles"] / r["band_task_seconds"] * r["workers"]  # tiles/s of the workers while in band tasks
            print(f"| {r['workers']} | {r['seconds']:.0f} | {sph:.1f} | {eff:.0%} | {tps:.1f} | {tps / rate:.0%} "
                  f"| {band / r['workers']:.1f} | {band / rate:.0%} | {r['seed_seconds']:.0f} | {r['peak_rss_gb']:.2f} |")
        print()
        print("median task seconds per stage (per seed):")
        for r in runs:
            print(f"  {r['workers']} worker(s): " + ", ".join(f"{k} {v:.1f}" for k, v in r["stage_median"].items()))
        print(json.dumps({"inference_only": inf, "runs": runs}))
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
