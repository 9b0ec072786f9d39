"""Tile inference: normalised kappa tiles -> physical [kappa, ksz, tsz, cib, radio] tiles.

PIXGAN maps kappa to the four foregrounds; VAEGAN then corrects [kappa, foregrounds] jointly
(skip it for already non-Gaussian input kappa). Runs batched in ``torch.inference_mode`` on CUDA
when available (optionally in bf16/fp16 there), else on the CPU with an explicit thread count.
The runner works on copies of the networks prepared for inference (:func:`inference_copy`): batch
norm folded into the convolutions, in-place activations, channels-last memory.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from mmdl.nets.blocks import Down, Up
from mmdl.products import NETWORK_CHANNELS, SOURCE_MAPS
from mmdl.sky.normalization import NORMALIZATION

PRECISIONS = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}


def inference_copy(module: nn.Module, device: torch.device | str = "cpu") -> nn.Module:
    """An eval-mode copy of ``module`` on ``device`` for inference only: every :class:`Down` and
    :class:`Up` block's BatchNorm2d folded into its Conv2d or ConvTranspose2d with its running
    statistics (``torch.nn.utils.fusion.fuse_conv_bn_eval``; outputs equal the unfolded module's to
    float32 rounding), activations in place, weights channels-last. ``module`` is left as it is."""
    out = copy.deepcopy(module).eval()
    for block in out.modules():
        if isinstance(block, Down | Up):
            if isinstance(block.norm, nn.BatchNorm2d):
                block.conv = fuse_conv_bn_eval(block.conv, block.norm,
                                               transpose=isinstance(block.conv, nn.ConvTranspose2d))
                block.norm = nn.Identity()
            if isinstance(block.act, nn.LeakyReLU | nn.ReLU):
                block.act.inplace = True
    return out.to(device, memory_format=torch.channels_last)


class TileInference:
    """Batched PIXGAN (+ VAEGAN) runner.

    ``__call__(kappa)`` takes normalised kappa tiles (N, 1, T, T) or (N, T, T) and returns physical
    tiles (N, 5, T, T) float32 in channel order ``NETWORK_CHANNELS`` (kappa dimensionless, the rest
    uK_CMB), negative point-source values clipped to 0. ``threads`` sets torch's CPU thread count
    (give each dask worker its share of the cores). ``pixgan`` and ``vaegan`` are used through
    :func:`inference_copy` (batch norm folded); the caller's modules are not changed.
    """

    def __init__(self, pixgan: nn.Module, vaegan: nn.Module | None = None, *, batch_size: int = 32,
                 device: str | torch.device | None = None, precision: str = "fp32",
                 threads: int | None = None, normalization=None, clip_sources: bool = True):
        if precision not in PRECISIONS:
            raise ValueError(f"unknown precision {precision!r}; valid: {', '.join(PRECISIONS)}")
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        if precision != "fp32" and self.device.type != "cuda":
            raise ValueError(f"precision {precision!r} is for CUDA devices; use 'fp32' on {self.device}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be positive; got {batch_size}")
        if threads is not None:
            torch.set_num_threads(int(threads))
        cfg = pixgan.config
        if cfg["in_channels"] != 1 or cfg["out_channels"] != len(NETWORK_CHANNELS) - 1:
            raise ValueError(f"PIXGAN must map 1 channel to {len(NETWORK_CHANNELS) - 1}; got {cfg}")
        if vaegan is not None and (vaegan.config["channels"] != len(NETWORK_CHANNELS)
                                   or vaegan.config["tile"] != cfg["tile"]):
            raise ValueError(f"VAEGAN must map {len(NETWORK_CHANNELS)} channels on {cfg['tile']}-pixel "
                             f"tiles; got {vaegan.config}")
        self.tile = cfg["tile"]
        self.pixgan = inference_copy(pixgan, self.device)
        self.vaegan = inference_copy(vaegan, self.device) if vaegan is not None else None
        self.batch_size = int(batch_size)
        self.precision = precision
        self.normalization = normalization
        self.clip_sources = clip_sources

    def check(self, kappa: np.ndarray) -> np.ndarray:
        """Validate and return kappa tiles as (N, 1, T, T) float32."""
        kappa = np.asarray(kappa)
        if kappa.ndim == 3:
            kappa = kappa[:, None]
        t = self.tile
        if kappa.ndim != 4 or kappa.shape[1:] != (1, t, t):
            raise ValueError(f"kappa tiles must be (N, 1, {t}, {t}) or (N, {t}, {t}); got {kappa.shape}")
        if not np.isfinite(kappa).all():
            raise ValueError("kappa tiles hold NaN or infinite values")
        if np.abs(kappa).max(initial=0) >= 15:
            raise ValueError("normalised kappa tiles reach |kappa| >= 15, "
                             "outside the networks' range (-15, 15)")
        return np.ascontiguousarray(kappa, dtype=np.float32)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Raw network pass on a normalised batch (N, 1, T, T) -> normalised (N, 5, T, T)."""
        # channels-last again: torch.cat follows its first input, and a 1-channel tile reads as NCHW
        out = torch.cat([x, self.pixgan(x)], dim=1).contiguous(memory_format=torch.channels_last)
        return self.vaegan(out) if self.vaegan is not None else out

    def _unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        """In-place un-normalisation of a normalised batch (N, 5, T, T), the inverse of
        ``mmdl.sky.normalize`` per channel, with negative sources clipped."""
        table = self.normalization if self.normalization is not None else NORMALIZATION
        for c, name in enumerate(NETWORK_CHANNELS):
            p = table[name]
            v = y[:, c].mul_(p.std).add_(p.mean)
            if p.log_scale is not None:
                v.copy_(torch.sign(v) * p.log_scale * torch.expm1(v.abs()))
            if self.clip_sources and name in SOURCE_MAPS:
                v.clamp_(min=0)
        return y

    def _run(self, kappa: np.ndarray, physical: bool) -> np.ndarray:
        kappa = self.check(kappa)
        out = np.empty((kappa.shape[0], len(NETWORK_CHANNELS), self.tile, self.tile), np.float32)
        dtype = PRECISIONS[self.precision]
        with torch.inference_mode():
            for i in range(0, kappa.shape[0], self.batch_size):
                x = torch.from_numpy(kappa[i:i + self.batch_size]).to(self.device, non_blocking=True,
                                                                      memory_format=torch.channels_last)
                if dtype is None:
                    y = self.forward(x)
                else:
                    with torch.autocast(self.device.type, dtype=dtype):
                        y = self.forward(x)
                y = y.float()
                if physical:
                    y = self._unnormalize(y)
                out[i:i + len(x)] = y.cpu().numpy()
        return out

    def normalized(self, kappa: np.ndarray) -> np.ndarray:
        """Normalised 5-channel output (N, 5, T, T) float32 for normalised kappa tiles."""
        return self._run(kappa, physical=False)

    def __call__(self, kappa: np.ndarray) -> np.ndarray:
        return self._run(kappa, physical=True)

