"""One full-sky 0.5' paper-preset realization, end to end (issue 18 item 1): stage times and peaks.

The model is the paper's networks at their sizes with random weights (``torch.manual_seed(0)``),
saved as the reference code saves them (``generator_6.pt``, ``generator_13.pt``) and imported with
``mmdl model import-cosmikyu`` beside the reference's own transfer functions and normalisation
(``--resources``, default ``../shared/cosmikyu-resources``). Then ``mmdl generate --preset paper
--seed S`` runs in one process from kappa to commit; its stage table (seconds and each stage's own
peak RSS, VmHWM reset at the stage's start) is printed and appended, with the wall time and the
commit, to ``WORK/runs.jsonl``.

Resumable: a rerun reuses the model and the pipeline resumes at the first stage (or band) not
done. The realization needs ~35 GB of disk at its peak (work arrays beside the staging group) and
about 21 GB of memory in its lensing stage. Usage: ``python scripts/full_realization.py
[--work bench_out/paper-full] [--seed 0] [--resources DIR]``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import torch

from mmdl import nets

REFERENCE_FILES = ("033021_mlsims_transf_1dspec_final.npz", "033021_mlsims_transf_2dspec_final.npz",
                   "281220_logz_normalization_info_validation.npz")
CHECKPOINTS = (("pixgan", nets.UNetGenerator, "generator_6.pt"),
               ("vaegan", nets.VAEGANGenerator, "generator_13.pt"))


def random_reference_model(work: Path, resources: Path) -> Path:
    """The model directory ``work/models/paper``: random paper-size networks in the reference's
    checkpoint layout, imported with the reference's transfer functions (built once)."""
    model = work / "models" / "paper"
    if (model / "model.json").is_file():
        return model
    res = work / "resources"
    torch.manual_seed(0)
    for kind, module, name in CHECKPOINTS:
        (res / kind).mkdir(parents=True, exist_ok=True)
        torch.save(nets.to_cosmikyu_state_dict(module().eval(), kind), res / kind / name)
    for name in REFERENCE_FILES:
        shutil.copyfile(resources / name, res / name)
    subprocess.run([sys.executable, "-m", "mmdl.cli", "model", "import-cosmikyu", "--from", str(res),
                    "--out", str(model), "--force"], check=True)
    return model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path("bench_out/paper-full"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--resources", type=Path,
                    default=Path(__file__).resolve().parents[2] / "shared" / "cosmikyu-resources")
    args = ap.parse_args()
    model = random_reference_model(args.work, args.resources)
    cmd = [sys.executable, "-m", "mmdl.cli", "generate", "--preset", "paper", "--model", str(model),
           "--seed", str(args.seed), "--root", str(args.work / "root"), "--no-progress"]
    t0 = time.time()
    log = args.work / f"generate-{time.strftime('%Y%m%dT%H%M%S', time.localtime(t0))}.log"
    print(" ".join(cmd), f"> {log}", flush=True)
    with open(log, "w") as fh:
        rc = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, check=False).returncode
    wall = time.time() - t0
    text = log.read_text()
    print(text[-4000:])
    record = {"started": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(t0)), "wall_s": round(wall, 1),
              "rc": rc, "seed": args.seed, "log": str(log), "tail": text[-4000:]}
    with open(args.work / "runs.jsonl", "a") as fh:
        fh.write(json.dumps(record) + "\n")
    sys.exit(rc)


if __name__ == "__main__":
    main()
