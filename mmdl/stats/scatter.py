"""Realization scatter: the diagonal of the power-spectrum covariance over N realizations against the
Knox (1995) formula Var(C_l) = 2 (C_l + N_l)^2 / ((2l + 1) f_sky Delta_l) (the paper's appendix E: a
mode-collapsed generator would show less scatter than a Gaussian field of the same spectrum)."""

from __future__ import annotations

import itertools

import numpy as np

from mmdl.stats.spectra import bin_spectrum


def knox_variance(cl, fsky: float = 1.0, delta_ell: float = 1.0, noise=0.0) -> np.ndarray:
    """Var(C_l) of a Gaussian field, ell = 0..lmax (per multipole, or for bins of width ``delta_ell``)."""
    cl = np.asarray(cl, dtype=float)
    ell = np.arange(cl.shape[-1])
    return 2 * (cl + noise) ** 2 / ((2 * ell + 1) * fsky * delta_ell)


def knox_binned_variance(cl, edges, fsky: float = 1.0) -> np.ndarray:
    """Var of the (2l+1)-weighted bin mean of C_l for a Gaussian field:
    2 sum (2l+1) C_l^2 / (sum (2l+1))^2 / f_sky."""
    cl = np.asarray(cl, dtype=float)
    ell = np.arange(cl.shape[-1])
    out = []
    for lo, hi in itertools.pairwise(edges):
        sel = (ell >= lo) & (ell < hi)
        w = 2 * ell[sel] + 1.0
        out.append(2 * np.sum(w * cl[sel] ** 2) / np.sum(w) ** 2 / fsky)
    return np.asarray(out)


def spectrum_scatter(cls, ddof: int = 1):
    """(mean, variance) over realizations of spectra ``cls`` with shape (n_realizations, n_ell)."""
    cls = np.asarray(cls, dtype=float)
    if cls.ndim != 2 or cls.shape[0] < 2:
        raise ValueError(f"need spectra of shape (n_realizations >= 2, n_ell); got {cls.shape}")
    return cls.mean(0), cls.var(0, ddof=ddof)


def scatter_ratio(cls, edges, cl_theory=None, fsky: float = 1.0) -> dict:
    """Binned realization variance over the Knox expectation (from ``cl_theory``, default the mean of
    the realizations). Returns {"ell", "var", "knox", "ratio", "ratio_err"} with ratio_err the sampling
    error of a variance estimated from N realizations, sqrt(2 / (N - 1))."""
    cls = np.asarray(cls, dtype=float)
    lc, binned = bin_spectrum(cls, edges)
    _, var = spectrum_scatter(binned)
    ref = cls.mean(0) if cl_theory is None else np.asarray(cl_theory)[: cls.shape[1]]
    knox = knox_binned_variance(ref, edges, fsky)
    return {"ell": lc, "var": var, "knox": knox, "ratio": var / knox,
            "ratio_err": np.full(len(lc), np.sqrt(2 / (cls.shape[0] - 1)))}
