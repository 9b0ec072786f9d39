"""Benchmark tile inference of the paper-size PIXGAN + VAEGAN, and Linear Channel against the
reference code's formulation.

Prints, per device (CPU; CUDA when present): tiles/s of the runner at batch sizes 8, 32, 128, the
raw forward time of the same modules on the same batch, the runner's overhead over raw forward, and
the projected time for the 80,000 tiles of a 0.5' full sky. Timings are medians.

Usage: ``python scripts/bench_inference.py [--batches 8 32 128] [--repeat 3] [--threads N]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch

from mmdl import nets

FULL_SKY_TILES = 80_000


def median_time(fn, repeat, warmup=1):
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def reference_linear_channel(x, weight, bias):
    """The reference code's formulation, paraphrased: an identity tensor of the input's full shape
    (N, C, H, W) with ones on the (H, W) diagonal, scaled per channel, then a batched (H x W) @ (W x W)
    matmul, plus a bias tensor of the input's full shape; all rebuilt on every call."""
    eye = torch.zeros(x.shape, dtype=x.dtype)
    idx = torch.arange(x.shape[-1])
    eye[..., idx, idx] = 1.0
    mat_weight = weight[:, None, None] * eye
    mat_bias = bias[:, None, None] * torch.ones(x.shape, dtype=x.dtype)
    return torch.matmul(x, mat_weight) + mat_bias


def bench_linear_channel(repeat):
    torch.manual_seed(0)
    lc = nets.LinearChannel(5)
    x = torch.randn(32, 5, 128, 128)
    with torch.inference_mode():
        assert torch.allclose(lc(x), reference_linear_channel(x, lc.weight, lc.bias), atol=1e-5)
        ours = median_time(lambda: lc(x), repeat * 10, warmup=3)
        ref = median_time(lambda: reference_linear_channel(x, lc.weight, lc.bias), repeat * 10, warmup=3)
    return ours, ref


def bench_device(device, batches, repeat, precision="fp32"):
    torch.manual_seed(0)
    pix, vae = nets.UNetGenerator().eval(), nets.VAEGANGenerator().eval()
    runner = nets.TileInference(pix, vae, device=device, precision=precision, batch_size=max(batches))
    rows = []
    for b in batches:
        runner.batch_size = b
        kappa = np.random.default_rng(0).normal(size=(b, 1, 128, 128)).astype(np.float32)
        x = torch.from_numpy(kappa).to(device)

        def raw(x=x):
            with torch.inference_mode():
                if precision == "fp32":
                    y = vae(torch.cat([x, pix(x)], 1))
                else:
                    with torch.autocast(device.type, dtype=nets.inference.PRECISIONS[precision]):
                        y = vae(torch.cat([x, pix(x)], 1))
                return y.float().cpu()

        # alternate the two so drifts of the machine hit both alike; medians
        raw()
        runner(kappa)
        t_raw, t_run = [], []
        for _ in range(repeat):
            t_raw.append(median_time(raw, 1, warmup=0))
            t_run.append(median_time(lambda kappa=kappa: runner(kappa), 1, warmup=0))
        t_raw, t_run = statistics.median(t_raw), statistics.median(t_run)
        rows.append((b, b / t_run, t_raw, t_run, 100 * (t_run / t_raw - 1), FULL_SKY_TILES / (b / t_run)))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[8, 32, 128])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--linear-channel-only", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    ours, ref = bench_linear_channel(args.repeat)
    print("| Linear Channel on (32, 5, 128, 128), CPU | time |")
    print("|---|---|")
    print(f"| ours (broadcast multiply-add) | {ours * 1e3:.2f} ms |")
    print(f"| reference formulation (identity matrix + batched matmul) | {ref * 1e3:.2f} ms |")
    print(f"| speed-up | {ref / ours:.1f}x |")
    print()
    if args.linear_channel_only:
        return

    devices = [(torch.device("cpu"), "fp32")]
    if torch.cuda.is_available():
        devices += [(torch.device("cuda"), "fp32"), (torch.device("cuda"), "bf16")]
    for device, precision in devices:
        name = torch.cuda.get_device_name() if device.type == "cuda" else f"CPU, {args.threads} threads"
        print(f"PIXGAN + VAEGAN (paper size), {name}, {precision}")
        print("| batch | runner tiles/s | raw forward [s] | runner [s] | overhead | projected 80,000 tiles |")
        print("|---|---|---|---|---|---|")
        for b, rate, t_raw, t_run, over, proj in bench_device(device, args.batches, args.repeat, precision):
            print(f"| {b} | {rate:.2f} | {t_raw:.3f} | {t_run:.3f} | {over:+.1f} % | {proj / 3600:.2f} h |",
                  flush=True)
        print()


if __name__ == "__main__":
    main()
