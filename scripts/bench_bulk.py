"""Benchmark bulk generation: seeds per hour with 1 and 2 LocalCluster workers, and tiles per second
end to end against the inference-only rate of the same networks, all in one run.

The demo preset (4', 64-pixel tiles, 5000 tiles per seed) with the shipped demo model when it
exists (``mmdl/data/models/demo/model.json``), else a random-weight model of the demo's size
(throughput does not depend on the weights). Each job is ``mmdl generate --seeds ... --workers W``
in a fresh process on a fresh root; its job log gives the job's seconds (cluster start-up
excluded), the tiles and the band tasks' seconds. The inference-only rate (the runner on batches of
normalised kappa tiles at the preset's batch size, in as many processes of as many threads as the
job's workers, at the same time) is measured before and after the jobs, and the median taken.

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
        path = save_model_dir(work / "model", pix, vae, name="random-demo-size",
                              trained_on="nothing: random weights")
        n = sum(p.numel() for p in pix.parameters()) + sum(p.numel() for p in vae.parameters())
        return str(path), f"a random-weight model of the demo's size ({n / 1e6:.2f} M parameters)"


CHILD = """
import json, sys, time
import numpy as np
from mmdl.pipeline.model import load_model
from mmdl.pipeline.process import set_threads, tune_allocator
model, batch, threads, seconds = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
tune_allocator()
set_threads(threads)
run = load_model(model).runner(batch_size=batch, threads=threads)
x = np.random.default_rng(0).normal(size=(batch, 1, 64, 64)).astype(np.float32)
run(x)
n, t0 = 0, time.perf_counter()
while time.perf_counter() - t0 < seconds:
    run(x)
    n += batch
print(json.dumps(n / (time.perf_counter() - t0)))
"""


def inference_only(model: str, batch: int, workers: int, threads: int, seconds: float = 20.0) -> float:
    """Tiles/s of the runner alone on normalised kappa tiles, laid out as a job's workers are:
    ``workers`` processes of ``threads`` torch threads at the same time, rates summed."""
    procs = [subprocess.Popen([sys.executable, "-c", CHILD, model, str(batch), str(threads), str(seconds)],
                              stdout=subprocess.PIPE, text=True) for _ in range(workers)]
    return sum(float(p.communicate()[0].strip().splitlines()[-1]) for p in procs)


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
        cores = os.cpu_count() or 1
        layouts = {w: (w, max(1, cores // w)) for w in (1, 2)}  # what the LocalCluster plan gives
        inf = {w: [inference_only(model, preset.batch_size, *layout)] for w, layout in layouts.items()}
        runs = []
        for workers in (1, 2):
            root = work / f"root-{workers}"
            runs.append(job(model, root, args.seeds, workers))
            shutil.rmtree(root / "store", ignore_errors=True)  # ~1.2 GB per seed
        for w, layout in layouts.items():  # again after the jobs: the machine drifts
            inf[w].append(inference_only(model, preset.batch_size, *layout))
        rate = {w: statistics.median(v) for w, v in inf.items()}
        print(f"demo preset (4', 64-px tiles), {what}, {cores} cores, CPU; {args.seeds} seeds per job")
        for w, (p, t) in layouts.items():
            print(f"inference only (runner, batch {preset.batch_size}), {p} process(es) x {t} thread(s): "
                  f"{rate[w]:.1f} tiles/s (before, after: {', '.join(f'{r:.1f}' for r in inf[w])})")
        print()
        print("| workers | job [s] | seeds/hour | scaling efficiency | tiles/s end to end "
              "| vs inference only | tiles/s inside band tasks | vs inference only | median seed [s] "
              "| peak task RSS [GB] |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        base = None
        for r in runs:
            w = r["workers"]
            sph = 3600 * r["seeds"] / r["seconds"]
            base = base or sph
            tps = r["tiles"] / r["seconds"]
            band = r["tiles"] / r["band_task_seconds"] * w  # all workers, were they all running band tasks
            print(f"| {w} | {r['seconds']:.0f} | {sph:.1f} | {sph / (base * w):.0%} | {tps:.1f} "
                  f"| {tps / rate[w]:.0%} | {band:.1f} | {band / rate[w]:.0%} | {r['seed_seconds']:.0f} "
                  f"| {r['peak_rss_gb']:.2f} |")
        print()
        print("median task seconds per stage (per seed):")
        for r in runs:
            stages = ", ".join(f"{k} {v:.1f}" for k, v in r["stage_median"].items())
            print(f"  {r['workers']} worker(s): {stages}")
        print(json.dumps({"inference_only": inf, "runs": runs}))
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
