"""The network kinds: each name's class, building a network from its configuration, and the kind of
a built one. Shared by our checkpoints, the reference translator and the training recipe."""

from __future__ import annotations

from torch import nn

from mmdl.nets.critic import Critic
from mmdl.nets.dcgan import DCGANGenerator
from mmdl.nets.unet import UNetGenerator
from mmdl.nets.vaegan import VAEGANGenerator

KINDS: dict[str, type[nn.Module]] = {
    "pixgan": UNetGenerator, "vaegan": VAEGANGenerator, "dcgan": DCGANGenerator, "critic": Critic,
}


def build(kind: str, **config) -> nn.Module:
    """A new network of ``kind`` (``KINDS``): the paper's configuration unless ``config`` overrides."""
    if kind not in KINDS:
        raise ValueError(f"unknown network kind {kind!r}; valid: {', '.join(KINDS)}")
    return KINDS[kind](**config)


def kind_of(module: nn.Module) -> str:
    """The ``KINDS`` name of a network."""
    for kind, cls in KINDS.items():
        if type(module) is cls:
            return kind
    raise ValueError(f"{type(module).__name__} is not one of the mmdl networks ({', '.join(KINDS)})")
