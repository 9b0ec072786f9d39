"""The realization pipeline: from a kappa map to the 29 products of one seed.

``mmdl.pipeline.run.generate`` runs it (see docs/pipeline.md); modules: ``presets``, ``seeds``,
``model`` (model directories), ``kappa``, ``bands`` (inference and stitching), ``corrections``,
``cmb``, ``frequencies``, ``run`` (stages, resume, commit).
"""

from mmdl.pipeline.presets import PRESETS, Preset, load_preset
from mmdl.pipeline.seeds import SEED_LAYOUT, rng_for

__all__ = ["PRESETS", "SEED_LAYOUT", "Preset", "load_preset", "rng_for"]
