"""VAEGAN generator (training step 3): restores non-Gaussian information, 5 channels -> 5 channels."""

from __future__ import annotations

import torch
from torch import nn

from mmdl.nets.blocks import (
    Down,
    LinearChannel,
    ScaledArcTanh,
    ScaledTanh,
    Up,
    check_tile_batch,
    init_weights,
)


class VAEGANGenerator(nn.Module):
    """Encoder-decoder without skips, residual in pre-tanh space.

    Encoder: ``depth`` Down blocks (LeakyReLU; no BN on the first) of widths base * 2^i; decoder:
    ``depth - 1`` Up blocks (BN, LeakyReLU) back to ``base``, then an Up block to ``channels``
    (``upsample``: :data:`mmdl.nets.blocks.UPSAMPLING`; the paper's are transposed convolutions).
    Output = ScaledTanh(ScaledArcTanh(x) + LinearChannel(decoder(x))), so a zero decoder returns x.
    Input and output are (N, channels, tile, tile) in normalised units, |x| < 15. Paper: 22,301,199
    parameters. ("VAE" names only the shape: there is no stochastic latent.)
    """

    def __init__(self, channels: int = 5, base: int = 64, depth: int = 5, tile: int = 128,
                 upsample: str = "transpose"):
        super().__init__()
        if tile % 2**depth:
            raise ValueError(f"tile {tile} must be divisible by 2^depth = {2**depth}")
        self.config = {"channels": channels, "base": base, "depth": depth, "tile": tile, "upsample": upsample}
        enc = [base * 2**i for i in range(depth)]
        self.down = nn.Sequential(
            *(Down(channels if i == 0 else enc[i - 1], enc[i], norm=i > 0) for i in range(depth))
        )
        self.up = nn.Sequential(*(Up(enc[-1 - i], enc[-2 - i], act="leaky", upsample=upsample)
                                  for i in range(depth - 1)))
        self.output = Up(enc[0], channels, norm=False, act="none", upsample=upsample)
        self.head = LinearChannel(channels)
        self.squash = ScaledTanh()
        self.unsquash = ScaledArcTanh(self.squash.a, self.squash.b)
        init_weights(self)

    def correction(self, x: torch.Tensor) -> torch.Tensor:
        """The learned additive correction in pre-tanh space, LinearChannel(decoder(x))."""
        return self.head(self.output(self.up(self.down(x))))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.squash(self.unsquash(x) + self.correction(x))

    def check_input(self, x: torch.Tensor) -> None:
        check_tile_batch(x, self.config["channels"], self.config["tile"], "VAEGANGenerator")
        if (x.abs() >= self.squash.a).any():
            raise ValueError(f"VAEGANGenerator input must lie strictly inside "
                             f"(-{self.squash.a}, {self.squash.a})")
