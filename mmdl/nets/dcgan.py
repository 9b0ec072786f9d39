"""DCWGAN-GP generator (training step 1): latent vector -> 5-channel tile."""

from __future__ import annotations

import torch
from torch import nn

from mmdl.nets.blocks import LEAKY_SLOPE, LinearChannel, ScaledTanh, Up, init_weights


class DCGANGenerator(nn.Module):
    """z (N, latent) -> Linear -> (width, s, s) -> BN, LeakyReLU -> ``depth - 1`` x [ConvT, BN, LeakyReLU]
    -> ConvT -> Linear Channel -> Scaled Tanh -> (N, channels, tile, tile), with s = tile / 2^depth and
    width = base * 2^(depth-1); ``upsample`` picks the Up blocks' kind (the paper's: transposed
    convolutions). Paper: latent 256, 5 x 128 x 128, 15,361,871 parameters.
    """

    def __init__(self, latent: int = 256, channels: int = 5, base: int = 64, depth: int = 5, tile: int = 128,
                 upsample: str = "transpose"):
        super().__init__()
        if tile % 2**depth:
            raise ValueError(f"tile {tile} must be divisible by 2^depth = {2**depth}")
        self.config = {"latent": latent, "channels": channels, "base": base, "depth": depth, "tile": tile,
                       "upsample": upsample}
        self.start = tile // 2**depth
        widths = [base * 2 ** (depth - 1 - i) for i in range(depth)]
        self.project = nn.Linear(latent, widths[0] * self.start**2)
        self.project_norm = nn.BatchNorm2d(widths[0])
        self.project_act = nn.LeakyReLU(LEAKY_SLOPE)
        self.decoder = nn.Sequential(*(Up(widths[i], widths[i + 1], act="leaky", upsample=upsample)
                                       for i in range(depth - 1)))
        self.output = Up(widths[-1], channels, norm=False, act="none", upsample=upsample)
        self.head = LinearChannel(channels)
        self.squash = ScaledTanh()
        init_weights(self)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        x = self.project(z).view(z.shape[0], -1, self.start, self.start)
        x = self.decoder(self.project_act(self.project_norm(x)))
        return self.squash(self.head(self.output(x)))

    def sample_latent(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """Standard-normal latent vectors (n, latent)."""
        return torch.randn(n, self.config["latent"], generator=generator)
