"""Benchmark ``mmdl.simulate`` (and ``generate``) on one patch: wall and CPU time per call after the
first, per stage, optionally against another checkout of mmdl in the same run.

Each code tree runs in its own worker process (``PYTHONPATH`` = the tree): a first ``simulate``
(torch import, model and networks loaded), then, repeat by repeat and tree by tree alternately (so
all see the same load), one ``simulate`` on a new seed and, for this tree, one ``generate`` of the
same seed into a fresh root (store, catalogue and work directory written); then ``simulate_many``
over the same seeds. Prints medians: wall, process CPU (all threads; a loaded machine inflates it
less than the wall), and per stage. Usage: ``python scripts/bench_simulate.py [--preset demo]
[--patch 10 20 -5 5] [--repeats 5] [--threads N] [--baseline DIR] [--no-generate]``; ``--baseline``:
the root of another checkout (e.g. ``git worktree add /tmp/sim-base HEAD``).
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

HERE = Path(__file__).resolve().parents[1]


def timed(fn, *args, **kw):
    """(fn(*args, **kw), wall seconds, process CPU seconds)."""
    w, c = time.perf_counter(), time.process_time()
    out = fn(*args, **kw)
    return out, time.perf_counter() - w, time.process_time() - c


def serve(preset: str, patch: list, threads) -> None:
    """A worker: one JSON request per stdin line, one JSON answer per stdout line."""
    from mmdl.pipeline.run import generate  # the worker's own tree (PYTHONPATH), imported here
    from mmdl.simulation import simulate, simulate_many

    _, first, _ = timed(simulate, 0, preset, patch, threads=threads)
    print(json.dumps({"first_s": first}), flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        if req["op"] == "simulate":
            timings = []
            calls = simulate_many([req["seed"]], preset, patch, threads=threads, timings=timings)
            _, w, c = timed(next, calls)  # the generator's body (checks included) runs in next
            stages = {k: v if isinstance(v, dict) else {"wall": v} for k, v in timings[0].items()}
            answer = {"wall": w, "cpu": c, "stages": stages}
        elif req["op"] == "generate":
            _, w, c = timed(generate, req["seed"], preset, req["root"], patch=patch, threads=threads,
                            progress=False)
            shutil.rmtree(req["root"])
            answer = {"wall": w, "cpu": c}
        else:
            _, w, c = timed(list, simulate_many(req["seeds"], preset, patch, threads=threads))
            answer = {"wall": w / len(req["seeds"]), "cpu": c / len(req["seeds"])}
        print(json.dumps(answer), flush=True)


class Worker:
    def __init__(self, tree: Path, args):
        env = dict(os.environ, PYTHONPATH=str(tree))
        cmd = [sys.executable, __file__, "--serve", "--preset", args.preset, "--patch",
               *map(str, args.patch)] + (["--threads", str(args.threads)] if args.threads else [])
        self.proc = subprocess.Popen(cmd, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.first = self._read()["first_s"]

    def _read(self) -> dict:
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"worker exited with {self.proc.wait()}")
        return json.loads(line)

    def ask(self, **req) -> dict:
        self.proc.stdin.write(json.dumps(req) + "\n")
        self.proc.stdin.flush()
        return self._read()

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait()


def summary(calls: list[dict]) -> dict:
    med = statistics.median
    out = {"wall_s": med(c["wall"] for c in calls), "cpu_s": med(c["cpu"] for c in calls),
           "wall_all_s": [round(c["wall"], 2) for c in calls]}
    if "stages" in calls[0]:
        first = calls[0]["stages"]
        out["stages_s"] = {k: {m: round(med(c["stages"][k][m] for c in calls), 3) for m in first[k]}
                           for k in first}
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--patch", type=float, nargs=4, default=[10.0, 20.0, -5.0, 5.0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--baseline", type=Path, help="root of another mmdl checkout, timed alongside")
    ap.add_argument("--no-generate", action="store_true", help="time simulate only")
    ap.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.serve:
        return serve(args.preset, args.patch, args.threads)
    trees = {"current": HERE} | ({"baseline": args.baseline.resolve()} if args.baseline else {})
    load0 = os.getloadavg()
    workers = {name: Worker(tree, args) for name, tree in trees.items()}
    sims = {name: [] for name in trees}
    gens = []
    work = Path(tempfile.mkdtemp(prefix="bench-simulate-"))
    try:
        for i in range(1, args.repeats + 1):
            for name, worker in workers.items():
                sims[name].append(worker.ask(op="simulate", seed=i))
            if not args.no_generate:
                gens.append(workers["current"].ask(op="generate", seed=i, root=str(work / f"root{i}")))
        seeds = list(range(1, args.repeats + 1))
        many = {name: worker.ask(op="many", seeds=seeds) for name, worker in workers.items()}
    finally:
        for worker in workers.values():
            worker.close()
        shutil.rmtree(work, ignore_errors=True)
    result = {"preset": args.preset, "patch": args.patch, "repeats": args.repeats,
              "load_average_before_after": [round(load0[0], 2), round(os.getloadavg()[0], 2)],
              "cores": os.cpu_count()}
    for name in trees:
        result[name] = {"tree": str(trees[name]), "first_simulate_s": workers[name].first,
                        "simulate": summary(sims[name]), "simulate_many_per_seed": many[name]}
    if gens:
        result["current"]["generate"] = summary(gens)
    if args.baseline:
        now, before = result["current"]["simulate"], result["baseline"]["simulate"]
        result["simulate_wall_ratio"] = now["wall_s"] / before["wall_s"]
        result["simulate_cpu_ratio"] = now["cpu_s"] / before["cpu_s"]
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
