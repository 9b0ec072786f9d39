"""The realization pipeline: from a kappa map to the 29 products of one seed.

``mmdl.pipeline.run.generate`` runs it (docs/pipeline.md, docs/architecture.md). ``run`` is the
conductor (the stage table, ``Realization``); the stages are ``kappa``, ``bands`` (inference and
stitching), ``corrections``, ``cmb`` (lensing) and ``products`` (frequencies and totals); beside
them ``presets``, ``seeds``, ``model`` (model directories), ``calibration`` (a model's corrections),
``workdir`` (the work directory's state), ``lease`` (per-seed leases: one run at a time per
seed, bulk or single) and ``process`` (threads, allocator, peak RSS).
"""

from mmdl.pipeline.presets import PRESETS, Preset, load_preset
from mmdl.pipeline.seeds import SEED_LAYOUT, rng_for

__all__ = ["PRESETS", "SEED_LAYOUT", "Preset", "load_preset", "rng_for"]
