"""The seed layout: every random draw of a realization comes from SeedSequence([seed, code]), or,
for draws made per product shard (the spectral indices), SeedSequence([seed, code, shard])."""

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


def shard_rng(seed: int, purpose: str, shard: int) -> np.random.Generator:
    """The generator of ``purpose`` for product shard ``shard`` (row block) of realization ``seed``."""
    if purpose not in SEED_LAYOUT:
        raise ValueError(f"unknown random purpose {purpose!r}; valid: {', '.join(SEED_LAYOUT)}")
    return np.random.default_rng(np.random.SeedSequence([int(seed), SEED_LAYOUT[purpose], int(shard)]))


PER_SHARD = ("cib_index", "radio_index")


def layout_record() -> dict:
    """The layout as recorded in every store's attributes."""
    return {"scheme": "numpy.random.SeedSequence([seed, code])",
            "per_shard": {"scheme": "numpy.random.SeedSequence([seed, code, shard])",
                          "shard": "the product shard's index along the rows (store chunking)",
                          "codes": list(PER_SHARD)},
            "codes": dict(SEED_LAYOUT)}
