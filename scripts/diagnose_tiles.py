"""The networks' own tiles against the mock's: spectra, correlation with kappa, grid-axis power.

    python scripts/diagnose_tiles.py --model DIR --patches PRIMARY.zarr [--n 1024] [--json OUT]
                                     [--pixgan-checkpoint step2/checkpoint.pt]
                                     [--vaegan-checkpoint step3/all/checkpoint.pt]

No stitching and no corrections: Gaussian kappa tiles (``mmdl.train.recipe.gaussian_kappa_patches``,
the pipeline's input) go through PIXGAN (and VAEGAN), and their outputs are compared with the test
split of the primary patches (the mock sky the model was trained on), per channel:

- the tile power spectrum (2-D FFT, mean-subtracted tiles, |k| bins in FFT grid units; a tile of
  64 px x 4' has l = 42 |k|), network over mock;
- the cross-correlation coefficient with the tile's own kappa per |k| bin;
- the grid-axis power R of single tiles (``mmdl.stats.anisotropy.axis_power_ratio``; ~1 isotropic);
- the scatter of the tile means, the fraction of non-zero pixels, pixel quantiles (``QUANTILES``)
  and the 1-D Wasserstein distance of the pixel values in network units (``pdf_w1``: what
  ``mmdl.train.wgan.pdf_loss`` trains on).

A trainer checkpoint (``--pixgan-checkpoint`` / ``--vaegan-checkpoint``) replaces the model's weights,
so a training run can be looked at while it runs. Figures: docs/validation.md.
"""

from __future__ import annotations

import argparse
import itertools
import json

import numpy as np
import torch
import zarr
from scipy.stats import wasserstein_distance

from mmdl.nets.checkpoint import load
from mmdl.nets.inference import TileInference
from mmdl.pipeline.model import load_model
from mmdl.products import NETWORK_CHANNELS
from mmdl.sky.normalization import normalize
from mmdl.stats.anisotropy import axis_power_ratio
from mmdl.train.recipe import gaussian_kappa_patches

K_EDGES = (0.5, 1.5, 2.5, 3.5, 5.5, 8.5, 13.5, 21.5, 32.0)
QUANTILES = (0.001, 0.01, 0.1, 0.5, 0.9, 0.99, 0.999)


def binned_cross(a: np.ndarray, b: np.ndarray, edges=K_EDGES) -> np.ndarray:
    """Mean cross power of (N, T, T) tiles a and b (tile means removed) in |k| bins [FFT grid units]."""
    t = a.shape[-1]
    k = np.fft.fftfreq(t) * t
    kr = np.hypot(k[:, None], k[None, :])
    fa = np.fft.fft2(a - a.mean(axis=(-2, -1), keepdims=True))
    fb = np.fft.fft2(b - b.mean(axis=(-2, -1), keepdims=True))
    c = (fa * fb.conj()).real.mean(0)
    return np.array([c[(kr >= lo) & (kr < hi)].mean() for lo, hi in itertools.pairwise(edges)])


def tile_statistics(x: np.ndarray, n_axis: int = 256) -> dict:
    """Per channel of (N, 5, T, T) physical tiles: power, r with channel 0, R, tile-mean scatter."""
    out = {}
    pk = binned_cross(x[:, 0], x[:, 0])
    for i, c in enumerate(NETWORK_CHANNELS):
        p = binned_cross(x[:, i], x[:, i])
        out[c] = {"power": p.tolist(), "r": (binned_cross(x[:, i], x[:, 0]) / np.sqrt(p * pk)).tolist(),
                  "axis_power": float(np.mean([axis_power_ratio(t) for t in x[:n_axis, i]])),
                  "tile_mean_std": float(x[:, i].mean(axis=(1, 2)).std()),
                  "nonzero": float((x[:, i] != 0).mean()),
                  "quantiles": np.quantile(x[:, i], QUANTILES).tolist()}
    return out


def pixel_w1(truth: np.ndarray, net: np.ndarray, table) -> dict:
    """Per channel: the 1-D Wasserstein distance of the pixel values of (N, 5, T, T) physical tiles
    in network units (``normalization`` table ``table``)."""
    return {c: float(wasserstein_distance(normalize(truth[:, i], c, table).ravel(),
                                          normalize(net[:, i], c, table).ravel()))
            for i, c in enumerate(NETWORK_CHANNELS)}


def network_tiles(model_dir, n: int, pixgan_ckpt=None, vaegan_ckpt=None, seed: int = 777) -> np.ndarray:
    """(n, 5, T, T) physical network tiles from Gaussian kappa tiles at the demo's 4' and lmax 1250."""
    model = load_model(model_dir, calibration=False)
    pix, vae = load(model.pixgan, kind="pixgan"), load(model.vaegan, kind="vaegan")
    for net, ckpt in ((pix, pixgan_ckpt), (vae, vaegan_ckpt)):
        if ckpt:
            net.load_state_dict(torch.load(ckpt, weights_only=True)["generator"])
    tile = pix.config["tile"]
    kappa = gaussian_kappa_patches(n, tile, 4.0, 1250, seed=seed)
    run = TileInference(pix.eval(), vae.eval(), batch_size=64, threads=1, normalization=model.normalization)
    return run(normalize(kappa, "kappa", model.normalization)[:, None].astype(np.float32)).astype(float)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True)
    p.add_argument("--patches", required=True, help="a primary patch dataset (mmdl prepare); its test split")
    p.add_argument("--n", type=int, default=1024)
    p.add_argument("--pixgan-checkpoint")
    p.add_argument("--vaegan-checkpoint")
    p.add_argument("--json")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    truth = np.asarray(zarr.open_array(f"{args.patches}/test", mode="r")[: args.n]).astype(float)
    net = network_tiles(args.model, len(truth), args.pixgan_checkpoint, args.vaegan_checkpoint)
    w1 = pixel_w1(truth, net, load_model(args.model, calibration=False).normalization)
    rec = {"k_edges": list(K_EDGES), "quantiles": list(QUANTILES), "mock": tile_statistics(truth),
           "network": tile_statistics(net), "pdf_w1": w1}
    for c in NETWORK_CHANNELS:
        m, n = rec["mock"][c], rec["network"][c]
        print(f"{c:>6}: R mock {m['axis_power']:.2f} network {n['axis_power']:.2f}; "
              f"non-zero {m['nonzero']:.3f} / {n['nonzero']:.3f}; W1 (network units) {w1[c]:.3f}")
        print(f"        quantiles {QUANTILES}: mock {np.round(m['quantiles'], 3)}")
        print(f"                          network {np.round(n['quantiles'], 3)}")
        print(f"        P network/mock {np.round(np.array(n['power']) / np.array(m['power']), 2)}")
        print(f"        r mock         {np.round(m['r'], 2)}")
        print(f"        r network      {np.round(n['r'], 2)}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rec, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
