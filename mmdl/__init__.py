"""mmdl: deep-learning simulations of the millimetre-wave sky (after Han, Sehgal & Villaescusa-Navarro 2021).

``mmdl.open_catalog(root)`` and ``mmdl.open_product(seed, component, ...)`` look up and lazily load
stored realizations; ``mmdl.cutout`` cuts a lazy product, ``mmdl.to_enmap`` / ``mmdl.to_healpy`` hand
one to pixell / healpy; ``mmdl.observe`` applies a beam and the pixel window (lazily);
``mmdl.pysm.Component`` serves a realization to PySM 3 (needs the ``pysm`` extra);
``mmdl.open_ensemble`` stacks the realizations of many seeds (lazily, along ``seed``);
``mmdl.simulate`` / ``mmdl.simulate_many`` make realizations in memory (``xarray.Dataset``; torch).
Importing mmdl is light and never imports torch: submodules load on first use. Modules: ``products`` (the
29-product spec), ``sky`` (units, frequency scaling, normalisation, spectra), ``geometry`` (CAR
geometry, tile engine), ``nets`` (the networks; torch), ``store``, ``catalog`` (the index),
``readers`` (opening products), ``convert``, ``cutouts``, ``beams``, ``pysm``, ``simulation``.
"""

__version__ = "0.1.0"

_LAZY = {"open_catalog": "mmdl.catalog", "open_product": "mmdl.readers.api", "cutout": "mmdl.cutouts",
         "to_enmap": "mmdl.cutouts", "to_healpy": "mmdl.cutouts", "observe": "mmdl.beams",
         "open_ensemble": "mmdl.readers.api", "simulate": "mmdl.simulation",
         "simulate_many": "mmdl.simulation"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'mmdl' has no attribute {name!r}")


__all__ = ["__version__", "cutout", "observe", "open_catalog", "open_ensemble", "open_product", "simulate",
           "simulate_many", "to_enmap", "to_healpy"]
