"""Load state dicts saved by the reference code (dwhan89/cosmikyu) into our modules, strictly.

The reference files (``generator_6.pt`` = PIXGAN, ``generator_13.pt`` = VAEGAN, ``discriminator_6.pt``
= critic) are plain state dicts. Their key layout is described here as a list of (reference prefix,
our prefix) pairs in the reference's order; modules the reference builds but never calls (PIXGAN's
extra up-convolution, VAEGAN's likewise) are listed with their shapes, checked, and dropped.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
from torch import nn

from mmdl.nets.kinds import KINDS, build


def _bn_shapes(prefix: str, n: int) -> list[tuple[str, tuple[int, ...]]]:
    return [(f"{prefix}.{s}", (n,)) for s in ("weight", "bias", "running_mean", "running_var")] + [
        (f"{prefix}.num_batches_tracked", ())
    ]


def _unused_upconv(prefix: str, cin: int, cout: int) -> list[tuple[str, tuple[int, ...]]]:
    conv = [(f"{prefix}.model.0.weight", (cin, cout, 4, 4)), (f"{prefix}.model.0.bias", (cout,))]
    return conv + _bn_shapes(f"{prefix}.model.1", cout)


def _prefix_map(kind: str, module: nn.Module) -> list[tuple[str, str | list]]:
    """Reference order of (reference prefix, our prefix) or (None, [(key, shape), ...]) for unused modules."""
    cfg = module.config
    if kind in ("pixgan", "vaegan"):
        d = cfg["depth"]
        pairs = []
        for i in range(d):
            pairs += [(f"model_dict.down{i}.model.0", f"down.{i}.conv"),
                      (f"model_dict.down{i}.model.1", f"down.{i}.norm")]
        for i in range(d - 1):
            pairs += [(f"model_dict.up{i}.model.0", f"up.{i}.conv"),
                      (f"model_dict.up{i}.model.1", f"up.{i}.norm")]
        pairs.append((f"model_dict.up{d - 1}.model.0", "output.conv"))
        if kind == "pixgan":
            pairs.append((None, _unused_upconv(f"model_dict.up{d}", cfg["base"], cfg["base"] // 4)))
            pairs.append(("model_dict.final.0", "head"))
        else:
            pairs.append((None, _unused_upconv(f"model_dict.up{d}", cfg["base"] // 2, cfg["base"] // 4)))
            pairs.append(("model_dict.LF", "head"))
        return pairs
    if kind == "dcgan":
        d = cfg["depth"]
        pairs = [("model.0", "project"), ("model.2", "project_norm")]
        for i in range(d - 1):
            pairs += [(f"model.{4 + 3 * i}", f"decoder.{i}.conv"),
                      (f"model.{5 + 3 * i}", f"decoder.{i}.norm")]
        pairs += [(f"model.{4 + 3 * (d - 1)}", "output.conv"), (f"model.{5 + 3 * (d - 1)}", "head")]
        return pairs
    if kind == "critic":
        d = cfg["depth"]
        return [(f"model.{2 * i}", f"features.{i}.conv") for i in range(d)] + [(f"model.{2 * d + 1}", "head")]
    raise ValueError(f"unknown network kind {kind!r}; valid: {', '.join(KINDS)}")


def _key_map(kind: str, module: nn.Module) -> list[tuple[str, str | None, tuple[int, ...]]]:
    """[(reference key, our key or None if unused, shape)] in the reference's order."""
    ours = module.state_dict()
    out = []
    for ref, mine in _prefix_map(kind, module):
        if ref is None:
            out += [(k, None, shape) for k, shape in mine]
            continue
        for key, tensor in ours.items():
            if key.startswith(mine + "."):
                out.append((ref + key[len(mine):], key, tuple(tensor.shape)))
    return out


def cosmikyu_layout(kind: str, **config) -> list[tuple[str, tuple[int, ...]]]:
    """Keys and shapes, in order, of a reference-code state dict of network ``kind`` (``KINDS``)."""
    module = build(kind, **config)
    return [(ref, shape) for ref, _, shape in _key_map(kind, module)]


def from_cosmikyu_state_dict(state_dict, kind: str, **config) -> nn.Module:
    """Build our module of ``kind`` (paper configuration unless ``config`` overrides) and load a
    reference-code state dict into it strictly; returns the module in eval mode.

    Every reference key must be present with its shape, unused modules included; a missing,
    unexpected or mis-shaped key raises ``KeyError``/``ValueError`` naming it.
    """
    module = build(kind, **config)
    keymap = _key_map(kind, module)
    state = OrderedDict(state_dict)
    if state and all(k.startswith("module.") for k in state):
        state = OrderedDict((k[len("module."):], v) for k, v in state.items())
    expected = {ref for ref, _, _ in keymap}
    missing = [ref for ref, _, _ in keymap if ref not in state]
    unexpected = [k for k in state if k not in expected]
    if missing or unexpected:
        detail = []
        if missing:
            more = f" (+{len(missing) - 1} more)" if len(missing) > 1 else ""
            detail.append(f"missing key {missing[0]!r}{more}")
        if unexpected:
            more = f" (+{len(unexpected) - 1} more)" if len(unexpected) > 1 else ""
            detail.append(f"unexpected key {unexpected[0]!r}{more}")
        raise KeyError(f"not a cosmikyu {kind} state dict: {'; '.join(detail)}")
    ours = OrderedDict()
    for ref, mine, shape in keymap:
        tensor = state[ref]
        if not isinstance(tensor, torch.Tensor):
            raise ValueError(f"key {ref!r} holds a {type(tensor).__name__}, not a tensor")  # noqa: TRY004 -- bad file content
        if tuple(tensor.shape) != shape:
            raise ValueError(f"key {ref!r} has shape {tuple(tensor.shape)}; a {kind} needs {shape}")
        if mine is not None:
            ours[mine] = tensor
    module.load_state_dict(ours, strict=True)
    return module.eval()


def to_cosmikyu_state_dict(module: nn.Module, kind: str) -> OrderedDict:
    """Our module's weights in the reference layout (unused modules zero-filled): the inverse of
    :func:`from_cosmikyu_state_dict`, for interchange with tools that expect the reference files."""
    ours = module.state_dict()
    out = OrderedDict()
    for ref, mine, shape in _key_map(kind, module):
        if mine is not None:
            out[ref] = ours[mine].clone()
        else:
            out[ref] = torch.zeros(shape, dtype=torch.long if shape == () else torch.float32)
    return out
