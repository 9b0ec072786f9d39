"""The MillimeterDL networks (torch): building blocks, the three generators, the critic, reference
checkpoint loading, our self-describing checkpoints, and the tile-inference runner.

Defaults with no arguments are the paper's networks; widths, depth and tile size are arguments.
"""

from mmdl.nets.blocks import LinearChannel, ScaledArcTanh, ScaledTanh, count_parameters
from mmdl.nets.checkpoint import UnsafeCheckpointError, load, read_metadata, save
from mmdl.nets.cosmikyu import cosmikyu_layout, from_cosmikyu_state_dict, to_cosmikyu_state_dict
from mmdl.nets.critic import Critic
from mmdl.nets.dcgan import DCGANGenerator
from mmdl.nets.inference import TileInference
from mmdl.nets.kinds import KINDS, build
from mmdl.nets.unet import UNetGenerator
from mmdl.nets.vaegan import VAEGANGenerator

__all__ = [
    "KINDS",
    "Critic",
    "DCGANGenerator",
    "LinearChannel",
    "ScaledArcTanh",
    "ScaledTanh",
    "TileInference",
    "UNetGenerator",
    "UnsafeCheckpointError",
    "VAEGANGenerator",
    "build",
    "cosmikyu_layout",
    "count_parameters",
    "from_cosmikyu_state_dict",
    "load",
    "read_metadata",
    "save",
    "to_cosmikyu_state_dict",
]
