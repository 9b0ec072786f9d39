"""Self-describing checkpoints, and safe loading of untrusted checkpoint files.

Our checkpoint is a plain dict: ``{"format": "mmdl-checkpoint", "version": 1, "kind": ...,
"config": {...}, "state_dict": {...}, "metadata": {...}}``, saved with ``torch.save``. Every file is
read with ``torch.load(weights_only=True)``: tensors and plain containers only, never arbitrary
pickled objects.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import torch
from torch import nn

from mmdl.nets.cosmikyu import from_cosmikyu_state_dict
from mmdl.nets.kinds import KINDS, build, kind_of

FORMAT = "mmdl-checkpoint"
VERSION = 1


class UnsafeCheckpointError(ValueError):
    """The file would need arbitrary unpickling to load; refused."""


def read_checkpoint_file(path) -> object:
    """``torch.load(path, weights_only=True)`` on CPU; refuses files that need arbitrary unpickling."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint file not found: {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        raise UnsafeCheckpointError(
            f"refused to load {path}: it needs arbitrary unpickling (objects beyond plain tensors and "
            f"containers), which could run code. Re-save it as a plain state dict. ({err.__class__.__name__})"
        ) from None


def save(path, module: nn.Module, metadata: dict | None = None) -> Path:
    """Write ``module`` with its architecture configuration; ``metadata`` must hold plain values."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "kind": kind_of(module),
        "config": dict(module.config),
        "state_dict": module.state_dict(),
        "metadata": dict(metadata or {}),
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    return path


def load(path, kind: str | None = None) -> nn.Module:
    """Rebuild the network stored at ``path`` (ours, or a bare reference state dict when ``kind`` is
    given) in eval mode. A checkpoint of another kind than ``kind`` raises ``ValueError``."""
    obj = read_checkpoint_file(path)
    if isinstance(obj, dict) and obj.get("format") == FORMAT:
        if obj.get("version") != VERSION:
            raise ValueError(f"{path}: checkpoint version {obj.get('version')} is not supported "
                             f"(need {VERSION})")
        found = obj["kind"]
        if found not in KINDS:
            raise ValueError(f"{path}: unknown network kind {found!r}")
        if kind is not None and found != kind:
            raise ValueError(f"{path} holds a {found} network, not a {kind}")
        module = build(found, **obj["config"])
        module.load_state_dict(obj["state_dict"], strict=True)
        return module.eval()
    if kind is None:
        raise ValueError(
            f"{path} is not an mmdl checkpoint; if it is a reference-code state dict, pass kind= one of "
            f"{', '.join(KINDS)}"
        )
    return from_cosmikyu_state_dict(obj, kind)


def read_metadata(path) -> dict:
    """The ``metadata`` dict of an mmdl checkpoint (empty for bare state dicts)."""
    obj = read_checkpoint_file(path)
    return dict(obj.get("metadata", {})) if isinstance(obj, dict) and obj.get("format") == FORMAT else {}
