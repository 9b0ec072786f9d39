"""Benchmark tile inference of the paper-size PIXGAN + VAEGAN, and Linear Channel against the
reference code's formulation.

Prints, per device (CPU; CUDA when present): tiles/s of the runner at each batch size, the
forward time of the reference modules on the same batch (the networks as built, conv -> batch
norm -> activation, contiguous NCHW fp32, as the reference code runs them), the runner's time
over theirs (the runner folds batch norm into the convolutions and runs channels-last,
``mmdl.nets.inference.inference_copy``), the largest difference of the two outputs (normalised
units), and the projected time for the 80,000 tiles of a 0.5' full sky. Ratios are given on wall
time and on process CPU time (the fairer one for a 1-thread run on a shared machine). On CUDA the bf16 and
fp16 runners are also compared with the fp32 runner on the outputs' per-channel mean and standard
deviation. Timings are medians of alternated runs, ratios medians of per-round ratios.

Usage: ``python scripts/bench_inference.py [--batches 16 32] [--repeat 5] [--threads N]``.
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
    """Rows (batch, runner tiles/s, reference [s], runner [s], runner / reference on wall and CPU
    time, max |diff|, projected 80,000 tiles [s], half-precision statistics or None)."""
    torch.manual_seed(0)
    pix, vae = nets.UNetGenerator().eval(), nets.VAEGANGenerator().eval()
    for m in list(pix.modules()) + list(vae.modules()):  # batch-norm statistics as after training
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.normal_(0.0, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    pix, vae = pix.to(device), vae.to(device)
    runner = nets.TileInference(pix, vae, device=device, precision=precision, batch_size=max(batches))
    fp32 = (nets.TileInference(pix, vae, device=device, batch_size=max(batches))
            if precision != "fp32" else None)
    rows = []
    for b in batches:
        runner.batch_size = b
        kappa = np.random.default_rng(0).normal(size=(b, 1, 128, 128)).astype(np.float32)
        x = torch.from_numpy(kappa).to(device)

        def reference(x=x):
            with torch.inference_mode():
                return vae(torch.cat([x, pix(x)], 1)).float().cpu()

        want = reference().numpy()
        got = runner.normalized(kappa)
        diff = float(np.abs(got - want).max())
        stats = None
        if fp32 is not None:
            ref32 = fp32.normalized(kappa)
            stats = (np.abs(got.mean((0, 2, 3)) - ref32.mean((0, 2, 3))) / ref32.std((0, 2, 3)),
                     got.std((0, 2, 3)) / ref32.std((0, 2, 3)) - 1)
        t_ref, t_run = [], []
        for _ in range(repeat):  # alternated, so that drifts of the machine hit both alike
            t_ref.append(wall_and_cpu(reference))
            t_run.append(wall_and_cpu(lambda kappa=kappa: runner(kappa)))
        ratio, cpu_ratio = (statistics.median(r[i] / f[i] for r, f in zip(t_run, t_ref, strict=True))
                            for i in (0, 1))
        t_ref, t_run = (statistics.median(t[0] for t in ts) for ts in (t_ref, t_run))
        rows.append((b, b / t_run, t_ref, t_run, ratio, cpu_ratio, diff, FULL_SKY_TILES / (b / t_run), stats))
    return rows


def wall_and_cpu(fn):
    """(wall-clock, process CPU) seconds of one call; on a shared machine a 1-thread run's CPU time
    is the work done, its wall time also the waits for a core."""
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    w0, c0 = time.perf_counter(), time.process_time()
    fn()
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    return time.perf_counter() - w0, time.process_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[16, 32])
    ap.add_argument("--repeat", type=int, default=5)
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
        devices += [(torch.device("cuda"), p) for p in ("fp32", "bf16", "fp16")]
    for device, precision in devices:
        name = torch.cuda.get_device_name() if device.type == "cuda" else f"CPU, {args.threads} threads"
        print(f"PIXGAN + VAEGAN (paper size), {name}, {precision}")
        print("| batch | runner tiles/s | reference modules [s] | runner [s] | runner / reference (wall) | "
              "(CPU time) | max abs diff | projected 80,000 tiles |")
        print("|---|---|---|---|---|---|---|---|")
        for b, rate, t_ref, t_run, ratio, cpu_ratio, diff, proj, stats in bench_device(
                device, args.batches, args.repeat, precision):
            print(f"| {b} | {rate:.2f} | {t_ref:.3f} | {t_run:.3f} | {ratio:.3f} | {cpu_ratio:.3f} | "
                  f"{diff:.1e} | {proj / 3600:.2f} h |", flush=True)
            if stats is not None:
                print(f"|   | {precision} vs fp32 runner: |mean shift| / std per channel "
                      f"{', '.join(f'{v:.1e}' for v in stats[0])}; std ratio - 1 "
                      f"{', '.join(f'{v:+.1e}' for v in stats[1])} | | | | | | |")
        print()


if __name__ == "__main__":
    main()
