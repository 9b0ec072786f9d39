"""Named building blocks of the MillimeterDL networks.

Shapes are (N, C, H, W). Every Down convolution is 4x4, stride 2, padding 1 (halves H and W); an Up
block doubles H and W, by the reference's 4x4 stride-2 transposed convolution or by a resize
convolution (nearest-neighbour doubling, then a 3x3 convolution).
"""

from __future__ import annotations

import torch
from torch import nn

TANH_SCALE = 15.0
"""a of Scaled Tanh a tanh(b x): the output range in normalised units is (-a, a)."""
TANH_SLOPE = 2.0 / 15.0
"""b of Scaled Tanh; a * b = 2 is the slope at the origin."""
LEAKY_SLOPE = 0.2


class LinearChannel(nn.Module):
    """Per-channel gain and offset, y_c = w_c x_c + b_c (the paper's "Linear Channel").

    A broadcast multiply-add; w ~ N(1, 0.02), b ~ N(0, 0.02) at initialisation.
    """

    def __init__(self, channels: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(channels))
        self.bias = nn.Parameter(torch.empty(channels))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        with torch.no_grad():
            self.weight.normal_(1.0, 0.02)
            self.bias.normal_(0.0, 0.02)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.addcmul(self.bias[:, None, None], x, self.weight[:, None, None])


class ScaledTanh(nn.Module):
    """y = a tanh(b x), range (-a, a)."""

    def __init__(self, a: float = TANH_SCALE, b: float = TANH_SLOPE):
        super().__init__()
        self.a, self.b = float(a), float(b)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.a * torch.tanh(self.b * x)

    def extra_repr(self) -> str:
        return f"a={self.a}, b={self.b:.6g}"


class ScaledArcTanh(nn.Module):
    """Inverse of :class:`ScaledTanh`: y = atanh(x / a) / b, for |x| < a (infinite at |x| = a)."""

    def __init__(self, a: float = TANH_SCALE, b: float = TANH_SLOPE):
        super().__init__()
        self.a, self.b = float(a), float(b)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.atanh(x / self.a) / self.b

    def extra_repr(self) -> str:
        return f"a={self.a}, b={self.b:.6g}"


def _activation(name: str) -> nn.Module:
    return {"leaky": nn.LeakyReLU(LEAKY_SLOPE), "relu": nn.ReLU(), "none": nn.Identity()}[name]


class Down(nn.Module):
    """Conv2d(4, stride 2, pad 1) -> [BatchNorm2d] -> activation ('leaky', 'relu' or 'none')."""

    def __init__(self, cin: int, cout: int, norm: bool = True, act: str = "leaky"):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 4, 2, 1)
        self.norm = nn.BatchNorm2d(cout) if norm else nn.Identity()
        self.act = _activation(act)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.norm(self.conv(x)))


UPSAMPLING = ("transpose", "resize")
"""Up block kinds: the paper's ConvTranspose2d(4, 2, 1), or nearest x2 then Conv2d(3, 1, 1).

A stride-2 transposed convolution sums a different pair of kernel taps into even and odd output
pixels, so even a constant input comes out with a 2-pixel period (the checkerboard of Odena et al.
2016, *Deconvolution and Checkerboard Artifacts*); the resize convolution gives a constant input a
constant output away from the border.
"""


class Up(nn.Module):
    """[Upsample(x2, nearest)] -> conv -> [BatchNorm2d] -> activation; doubles H and W.

    ``upsample='transpose'`` (the paper's): conv = ConvTranspose2d(4, stride 2, pad 1).
    ``upsample='resize'``: nearest-neighbour doubling, then conv = Conv2d(3, stride 1, pad 1).
    """

    def __init__(self, cin: int, cout: int, norm: bool = True, act: str = "relu",
                 upsample: str = "transpose"):
        super().__init__()
        if upsample not in UPSAMPLING:
            raise ValueError(f"unknown upsampling {upsample!r}; valid: {', '.join(UPSAMPLING)}")
        if upsample == "transpose":
            self.resize = nn.Identity()
            self.conv = nn.ConvTranspose2d(cin, cout, 4, 2, 1)
        else:
            self.resize = nn.Upsample(scale_factor=2, mode="nearest")
            self.conv = nn.Conv2d(cin, cout, 3, 1, 1)
        self.norm = nn.BatchNorm2d(cout) if norm else nn.Identity()
        self.act = _activation(act)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.norm(self.conv(self.resize(x))))


def init_weights(module: nn.Module) -> None:
    """Reference initialisation: conv weights ~ N(0, 0.02); BatchNorm weight ~ N(1, 0.02), bias 0.

    Linear layers keep PyTorch's defaults; Linear Channel keeps its own.
    """
    for m in module.modules():
        if isinstance(m, nn.Conv2d | nn.ConvTranspose2d):
            nn.init.normal_(m.weight, 0.0, 0.02)
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.normal_(m.weight, 1.0, 0.02)
            nn.init.zeros_(m.bias)


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters())


def check_tile_batch(x: torch.Tensor, channels: int, tile: int, name: str) -> None:
    """Raise ValueError unless x is (N, channels, tile, tile) and finite."""
    if x.ndim != 4 or x.shape[1] != channels or x.shape[2] != tile or x.shape[3] != tile:
        raise ValueError(f"{name} expects input (N, {channels}, {tile}, {tile}); got {tuple(x.shape)}")
    if not torch.isfinite(x).all():
        raise ValueError(f"{name} input holds NaN or infinite values")
