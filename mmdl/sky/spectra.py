"""Theory spectra: the shipped CAMB spectra and readers for the reference code's spectrum files.

Every spectrum is a C_ell array indexed by ell = 0..lmax: CMB in uK_CMB^2, kappa dimensionless.
Keys: ``unlensed_{tt,ee,bb,te}``, ``lensed_{tt,ee,bb,te}``, ``kk``.
"""

from __future__ import annotations

from importlib import resources

import numpy as np

from mmdl.sky.units import T_CMB_K

_KEYS = ("unlensed_tt", "unlensed_ee", "unlensed_bb", "unlensed_te",
         "lensed_tt", "lensed_ee", "lensed_bb", "lensed_te", "kk")


def theory_spectra(lmax: int | None = None) -> dict[str, np.ndarray]:
    """The shipped spectra (``scripts/make_spectra.py``; WMAP5-like S10 cosmology), cut at ``lmax``."""
    with resources.files("mmdl.data").joinpath("theory_spectra.npz").open("rb") as fh, \
            np.load(fh, allow_pickle=False) as f:
        out = {k: np.array(f[k]) for k in _KEYS}
    if lmax is not None:
        have = len(out["kk"]) - 1
        if lmax > have:
            raise ValueError(f"shipped spectra reach lmax={have}; asked for {lmax}")
        out = {k: v[: lmax + 1] for k, v in out.items()}
    return out


def read_camb_scalcls(path, lmax: int | None = None) -> dict[str, np.ndarray]:
    """Read an old-format CAMB ``scalCls`` file (columns L, D_TT, D_EE, D_TE [uK^2], L^4 C_phiphi T^2, ...).

    Returns ``unlensed_{tt,ee,bb,te}`` and ``kk`` as C_ell on ell = 0..lmax (rows the file skips, e.g.
    its 100-step tail above ell = 10000, are left out: lmax defaults to the last consecutive ell).
    """
    data = np.loadtxt(path)
    ell = data[:, 0].astype(int)
    consecutive = np.flatnonzero(np.diff(ell) != 1)
    last = ell[consecutive[0]] if len(consecutive) else ell[-1]
    lmax = last if lmax is None else lmax
    if lmax > last:
        raise ValueError(f"{path}: consecutive multipoles reach only {last}; asked for lmax={lmax}")
    rows = (ell >= 2) & (ell <= lmax)
    ell, data = ell[rows], data[rows]
    d2c = 2 * np.pi / (ell * (ell + 1.0))
    out = {k: np.zeros(lmax + 1) for k in ("unlensed_tt", "unlensed_ee", "unlensed_bb", "unlensed_te", "kk")}
    out["unlensed_tt"][ell] = data[:, 1] * d2c
    out["unlensed_ee"][ell] = data[:, 2] * d2c
    out["unlensed_te"][ell] = data[:, 3] * d2c
    clpp = data[:, 4] / ell.astype(float) ** 4 / (T_CMB_K * 1e6) ** 2
    out["kk"][ell] = (ell * (ell + 1.0)) ** 2 * clpp / 4.0
    return out


def read_cosmikyu_clkk(path) -> np.ndarray:
    """Read the reference ``clkk_sim.npy`` ((N, 2): L, C_L^kk) -> C_L^kk indexed by L = 0..N-1."""
    arr = np.load(path, allow_pickle=False)
    if arr.ndim != 2 or arr.shape[1] != 2 or not np.array_equal(arr[:, 0], np.arange(len(arr))):
        raise ValueError(f"{path}: expected columns (L, C_L) with L = 0, 1, 2, ...; got shape {arr.shape}")
    return arr[:, 1].copy()


def white_alm(rng: np.random.Generator, lmax: int) -> np.ndarray:
    """Unit-variance complex128 alm up to lmax (healpy/pixell order), m = 0 real; multiply by
    sqrt(C_l) (``curvedsky.almxfl``) for a Gaussian draw with spectrum C_l."""
    n = (lmax + 1) * (lmax + 2) // 2
    alm = (rng.standard_normal(n) + 1j * rng.standard_normal(n)) / np.sqrt(2)
    alm[: lmax + 1] = rng.standard_normal(lmax + 1)
    return alm
