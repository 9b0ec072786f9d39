"""Benchmark ``mmdl.simulate`` against ``generate`` on the same patch: wall time per call after the
first, and where the in-memory path spends it.

One process: a first ``simulate`` (torch import, model and networks loaded), then ``--repeats``
calls of ``simulate`` and of ``generate`` (each into a fresh root, store and catalogue written)
alternately on new seeds, so both see the same load; then ``simulate_many`` over the same seeds
(one input kappa per seed). Prints medians and the per-stage medians of the in-memory calls, and
the process CPU time per call (all threads), which a loaded machine inflates less than the wall
time. Usage: ``python scripts/bench_simulate.py [--preset demo] [--patch 10 20 -5 5]
[--repeats 5] [--threads N]``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from mmdl.pipeline.run import generate
from mmdl.simulation import simulate, simulate_many


def timed(fn, *args, **kw):
    """(fn(*args, **kw), wall seconds, process CPU seconds)."""
    w, c = time.perf_counter(), time.process_time()
    out = fn(*args, **kw)
    return out, time.perf_counter() - w, time.process_time() - c


def one(seed: int, preset, patch, threads, timings: list):
    return next(simulate_many([seed], preset, patch, threads=threads, timings=timings))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--patch", type=float, nargs=4, default=[10.0, 20.0, -5.0, 5.0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    _, first, _ = timed(simulate, 0, args.preset, args.patch, threads=args.threads)
    sim, gen, sim_cpu, gen_cpu, stages = [], [], [], [], []
    work = Path(tempfile.mkdtemp(prefix="bench-simulate-"))
    try:
        for i in range(1, args.repeats + 1):
            timings = []
            _, w, c = timed(one, i, args.preset, args.patch, args.threads, timings)
            sim.append(w)
            sim_cpu.append(c)
            stages.append(timings[0])
            root = work / f"root{i}"
            _, w, c = timed(generate, i, args.preset, root, patch=args.patch, threads=args.threads,
                            progress=False)
            gen.append(w)
            gen_cpu.append(c)
            shutil.rmtree(root)
        seeds = list(range(1, args.repeats + 1))
        _, many, _ = timed(list, simulate_many(seeds, args.preset, args.patch, threads=args.threads))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    med = statistics.median
    result = {
        "preset": args.preset, "patch": args.patch, "repeats": args.repeats, "first_simulate_s": first,
        "simulate_s": med(sim), "simulate_cpu_s": med(sim_cpu), "generate_s": med(gen),
        "generate_cpu_s": med(gen_cpu), "simulate_many_per_seed_s": many / len(seeds),
        "simulate_stages_s": {k: med(t[k] for t in stages) for k in stages[0]},
        "simulate_all_s": sim, "generate_all_s": gen,
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
