"""The seed layout: every random draw of a realization comes from SeedSequence((seed, purpose))."""

from __future__ import annotations

import numpy as np

SEED_LAYOUT = {"kappa": 1, "cmb": 2, "cib_index": 3, "radio_index": 4, "network": 5}
"""purpose -> second entry of the SeedSequence entropy (seed, code)."""


def rng_for(seed: int, purpose: str) -> np.random.Generator:
    """The generator of ``purpose`` (``SEED_LAYOUT``) for realization ``seed``."""
    if purpose not in SEED_LAYOUT:
        raise ValueError(f"unknown random purpose {purpose!r}; valid: {', '.join(SEED_LAYOUT)}")
    if int(seed) < 0:
        raise ValueError(f"seeds are non-negative integers; got {seed}")
    return np.random.default_rng(np.random.SeedSequence([int(seed), SEED_LAYOUT[purpose]]))


def layout_record() -> dict:
    return {"scheme": "numpy.random.SeedSequence([seed, code])", "codes": dict(SEED_LAYOUT)}
