"""mmdl: deep-learning simulations of the millimetre-wave sky (after Han, Sehgal & Villaescusa-Navarro 2021).

Importing mmdl is light: it does not import torch. Submodules: ``products`` (the 29-product spec),
``sky`` (units, frequency scaling, normalisation, spectra), ``geometry`` (CAR geometry and the tile
engine), ``nets`` (the networks; imports torch).
"""

__version__ = "0.1.0"
