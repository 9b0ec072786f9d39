"""Seconds per training batch of the paper-size networks, and the projected cost of the recipe.

    python scripts/bench_train.py [--batches 3] [--device cpu|cuda] [--tile 128]

For each step's pair (DCWGAN-GP, PIXGAN, VAEGAN, each against the 11.2M-parameter critic) it times,
in the same run: the generator's inference forward pass on a batch (the baseline), one critic batch
(with the gradient penalty), and one generator batch; a training batch costs a critic batch plus a
fifth of a generator batch (n_critic = 5). The projection uses the sample counts of the
checkpoints the paper's code released (DCGAN epoch 30 of 200,000 patches, PIXGAN epoch 6 of 800,000,
VAEGAN 50 + 13 epochs of 200,000).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from bench_inference import median_time  # scripts/ is on sys.path when run as a script

from mmdl import nets
from mmdl.train.wgan import Trainer, WGANConfig

PAPER_SAMPLES = {"dcgan": 30 * 200_000, "pixgan": 6 * 800_000, "vaegan": 63 * 200_000}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batches", type=int, default=3)
    p.add_argument("--device", default=None)
    p.add_argument("--tile", type=int, default=128)
    args = p.parse_args(argv)
    t = args.tile
    gens = {"dcgan": (nets.DCGANGenerator(tile=t), 5), "pixgan": (nets.UNetGenerator(tile=t), 5),
            "vaegan": (nets.VAEGANGenerator(tile=t), 10)}
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    print(f"device {device}, torch threads {torch.get_num_threads()}, batch 32, tile {t}")
    print(f"{'network':<8} {'G fwd [s]':>10} {'critic batch [s]':>17} {'G batch [s]':>12} "
          f"{'train batch [s]':>16} {'paper samples':>14} {'projected [h]':>14}")
    total = 0.0
    for kind, (G, channels) in gens.items():
        data = np.random.default_rng(0).standard_normal((64, channels, t, t)).astype(np.float32)
        tr = Trainer(kind, G, nets.Critic(5, tile=t), data, WGANConfig(variance_penalty=100.0, device=device))
        x = tr.load_batch(0)

        def forward(tr=tr, x=x):
            with torch.no_grad():
                tr._real_fake(x)

        def critic_batch(tr=tr):
            tr.batch = 1  # a batch without a generator step
            tr.step()

        def both_batch(tr=tr):
            tr.batch = 0  # a batch with the generator step
            tr.step()

        t_fwd = median_time(forward, args.batches)
        t_c = median_time(critic_batch, args.batches)
        t_g = max(median_time(both_batch, args.batches) - t_c, 0.0)
        t_train = t_c + t_g / tr.cfg.n_critic
        hours = PAPER_SAMPLES[kind] / 32 * t_train / 3600
        total += hours
        print(f"{kind:<8} {t_fwd:10.2f} {t_c:17.2f} {t_g:12.2f} {t_train:16.2f} {PAPER_SAMPLES[kind]:14,d} "
              f"{hours:14.0f}")
    print(f"projected recipe (three steps) on this device: {total:.0f} h = {total / 24:.1f} days")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
