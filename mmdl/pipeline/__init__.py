"""The realization pipeline: from a kappa map to the 29 products of one seed (work in progress:
presets and the seed layout so far)."""

from mmdl.pipeline.presets import PRESETS, Preset, load_preset
from mmdl.pipeline.seeds import SEED_LAYOUT, rng_for

__all__ = ["PRESETS", "Preset", "load_preset", "SEED_LAYOUT", "rng_for"]
