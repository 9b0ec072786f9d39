"""PIXGAN generator (training step 2): U-Net from kappa to the four foregrounds."""

from __future__ import annotations

import torch
from torch import nn

from mmdl.nets.blocks import Down, LinearChannel, ScaledTanh, Up, check_tile_batch, init_weights


class UNetGenerator(nn.Module):
    """U-Net, (N, in_channels, tile, tile) -> (N, out_channels, tile, tile).

    Encoder: ``depth`` Down blocks of widths min(base * 2^i, max_width); the first without batch
    norm, the innermost without batch norm and with ReLU. Decoder: ``depth - 1`` Up blocks (BN, ReLU),
    each followed by concatenation [upsampled, skip] with the mirror encoder output, then a last
    Up block to ``out_channels`` (no BN, no activation), Linear Channel and Scaled Tanh. No dropout.
    ``upsample`` picks the Up blocks' kind (:data:`mmdl.nets.blocks.UPSAMPLING`). Paper: kappa ->
    (ksz, tsz, cib, radio), depth 7 (down to 1 x 1), 6 skips, transposed convolutions, 41,833,484
    parameters.
    """

    def __init__(self, in_channels: int = 1, out_channels: int = 4, base: int = 64, depth: int = 7,
                 max_width: int = 512, tile: int = 128, upsample: str = "transpose"):
        super().__init__()
        if tile % 2**depth:
            raise ValueError(f"tile {tile} must be divisible by 2^depth = {2**depth}")
        self.config = {"in_channels": in_channels, "out_channels": out_channels, "base": base, "depth": depth,
                           "max_width": max_width, "tile": tile, "upsample": upsample}
        enc = [min(base * 2**i, max_width) for i in range(depth)]
        self.down = nn.ModuleList(
            Down(in_channels if i == 0 else enc[i - 1], enc[i],
                 norm=0 < i < depth - 1, act="relu" if i == depth - 1 else "leaky")
            for i in range(depth)
        )
        self.up = nn.ModuleList(
            Up(enc[-1] if i == 0 else 2 * enc[depth - 1 - i], enc[depth - 2 - i], upsample=upsample)
            for i in range(depth - 1)
        )
        self.output = Up(2 * enc[0], out_channels, norm=False, act="none", upsample=upsample)
        self.head = LinearChannel(out_channels)
        self.squash = ScaledTanh()
        init_weights(self)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for block in self.down:
            x = block(x)
            skips.append(x)
        skips.pop()
        for block in self.up:
            x = torch.cat([block(x), skips.pop()], dim=1)
        return self.squash(self.head(self.output(x)))

    def check_input(self, x: torch.Tensor) -> None:
        check_tile_batch(x, self.config["in_channels"], self.config["tile"], "UNetGenerator")
