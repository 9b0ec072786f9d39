"""The WGAN-GP critic shared by all three training steps."""

from __future__ import annotations

import torch
from torch import nn

from mmdl.nets.blocks import Down, check_tile_batch, init_weights


class Critic(nn.Module):
    """``depth`` Conv(4, s2) + LeakyReLU(0.2) layers of widths base * 2^i, no batch norm, linear head.

    Input (N, in_channels, tile, tile) -> raw critic score (N, 1). Paper: 11,164,609 parameters for
    5 channels, 128-pixel tiles, base 64, depth 5.
    """

    def __init__(self, in_channels: int = 5, base: int = 64, depth: int = 5, tile: int = 128):
        super().__init__()
        if tile % 2**depth:
            raise ValueError(f"tile {tile} must be divisible by 2^depth = {2**depth}")
        self.config = {"in_channels": in_channels, "base": base, "depth": depth, "tile": tile}
        widths = [in_channels] + [base * 2**i for i in range(depth)]
        self.features = nn.Sequential(*(Down(widths[i], widths[i + 1], norm=False) for i in range(depth)))
        self.head = nn.Linear(widths[-1] * (tile // 2**depth) ** 2, 1)
        init_weights(self)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x).flatten(1))

    def check_input(self, x: torch.Tensor) -> None:
        check_tile_batch(x, self.config["in_channels"], self.config["tile"], "Critic")
