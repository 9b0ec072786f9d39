"""Training: the S10 (or mock) input pipeline, patch datasets, calibration of the spectral indices,
the WGAN-GP trainer and the three-step recipe of the paper, and calibration of the pipeline's
corrections. Modules import torch only where they train.
"""
