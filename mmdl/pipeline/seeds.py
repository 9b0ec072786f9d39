"""The seed layout: every random draw of a realization comes from SeedSequence([seed, code]), or,
for the spectral indices, drawn per index block of the map, SeedSequence([seed, code, *block])
(``mmdl.sky.spectral_index.block_rng``, which a reader computing one block alone uses too), or,
for the cell splits of the source maps, per map row, SeedSequence([seed, code, component, row])
(:func:`row_rngs`)."""

from __future__ import annotations

import numpy as np

from mmdl.sky.spectral_index import INDEX_SEED_CODES

SEED_LAYOUT = {"kappa": 1, "cmb": 2, **{f"{c}_index": code for c, code in INDEX_SEED_CODES.items()},
               "network": 5, "cell_split": 6}
"""purpose -> second entry of the SeedSequence entropy (seed, code)."""


def _entropy(seed: int, purpose: str) -> list[int]:
    """[seed, code] of ``purpose`` (``SEED_LAYOUT``), both checked."""
    if purpose not in SEED_LAYOUT:
        raise ValueError(f"unknown random purpose {purpose!r}; valid: {', '.join(SEED_LAYOUT)}")
    if int(seed) < 0:
        raise ValueError(f"seeds are non-negative integers; got {seed}")
    return [int(seed), SEED_LAYOUT[purpose]]


def rng_for(seed: int, purpose: str) -> np.random.Generator:
    """The generator of ``purpose`` (``SEED_LAYOUT``) for realization ``seed``."""
    return np.random.default_rng(np.random.SeedSequence(_entropy(seed, purpose)))


PER_ROW = ("cell_split",)


def row_rngs(seed: int, purpose: str, component: int):
    """``row -> Generator`` of a per-row ``purpose`` (``PER_ROW``) of realization ``seed`` for the
    network channel index ``component``: any block of rows draws what the whole map would."""
    if purpose not in PER_ROW:
        raise ValueError(f"{purpose!r} is not drawn per row; per-row purposes: {', '.join(PER_ROW)}")
    base = [*_entropy(seed, purpose), int(component)]
    return lambda row: np.random.default_rng(np.random.SeedSequence([*base, int(row)]))


PER_CHUNK = tuple(f"{c}_index" for c in INDEX_SEED_CODES)


def layout_record() -> dict:
    """The layout as recorded in every store's attributes."""
    return {"scheme": "numpy.random.SeedSequence([seed, code])",
            "per_chunk": {"scheme": "numpy.random.SeedSequence([seed, code, *chunk])",
                          "chunk": "the store chunk's indices in the chunk grid: (row block, column "
                                   "block) for CAR, (pixel block,) for HEALPix; its sources in C order",
                          "codes": list(PER_CHUNK)},
            "per_row": {"scheme": "numpy.random.SeedSequence([seed, code, component, row])",
                        "component": "the network channel's index (mmdl.products.NETWORK_CHANNELS)",
                        "codes": list(PER_ROW)},
            "codes": dict(SEED_LAYOUT)}
