"""The normalisation that maps physical maps to network units, and its exact inverse.

Forward, per component c: v -> sign(v) ln(1 + |v| / s_c) if c has a log scale s_c (tsz, cib, radio),
then (v - mu_c) / sigma_c. Inputs are in uK_CMB (kappa dimensionless); defaults are the paper's table.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources

import numpy as np


@dataclass(frozen=True)
class NormParams:
    """log_scale s [map units] or None, mean mu and std sigma of the (logged) map [network units]."""

    log_scale: float | None
    mean: float
    std: float


def _load_default() -> dict[str, NormParams]:
    raw = json.loads(resources.files("mmdl.data").joinpath("normalization.json").read_text())
    return {k: NormParams(**v) for k, v in raw.items() if k != "description"}


NORMALIZATION: dict[str, NormParams] = _load_default()


def _params(component: str, table) -> NormParams:
    table = NORMALIZATION if table is None else table
    try:
        return table[component]
    except KeyError:
        raise ValueError(f"no normalisation for {component!r}; valid: {', '.join(table)}") from None


def normalize(x, component: str, table=None):
    """Physical map -> network units for ``component``. Keeps float32 input float32."""
    p = _params(component, table)
    x = np.asarray(x)
    v = x if p.log_scale is None else np.sign(x) * np.log1p(np.abs(x) / p.log_scale)
    return ((v - p.mean) / p.std).astype(np.result_type(x.dtype, np.float32), copy=False)


def unnormalize(z, component: str, table=None):
    """Network units -> physical map for ``component`` (the exact inverse of :func:`normalize`)."""
    p = _params(component, table)
    z = np.asarray(z)
    v = z * p.std + p.mean
    if p.log_scale is not None:
        v = np.sign(v) * p.log_scale * np.expm1(np.abs(v))
    return v.astype(np.result_type(z.dtype, np.float32), copy=False)


def read_cosmikyu_normalization(path) -> dict[str, NormParams]:
    """Read the reference code's ``281220_logz_normalization_info_validation.npz``.

    That file stores pickled dicts, so it is unpickled: read only a copy you trust. Its component
    names ``ir_pts`` and ``rad_pts`` become ``cib`` and ``radio``.
    """
    names = {"kappa": "kappa", "ksz": "ksz", "tsz": "tsz", "ir_pts": "cib", "rad_pts": "radio"}
    out = {}
    with np.load(path, allow_pickle=True) as f:
        for ref, ours in names.items():
            d = f[ref].item()
            out[ours] = NormParams(
                log_scale=float(d["lognorm_std"]) if "lognorm_std" in d else None,
                mean=float(d["znorm_mean"]),
                std=float(d["znorm_std"]) * float(d.get("znorm_zfact", 1)),
            )
    return out
