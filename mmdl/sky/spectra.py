"""Theory spectra: the shipped CAMB spectra, the reference code's spectrum files, and the choice
between them that a preset names (``kappa_spectrum``, ``cmb_spectra``: "mmdl" or "reference").

Every spectrum is a C_ell array indexed by ell = 0..lmax: CMB in uK_CMB^2, kappa dimensionless.
Keys: ``unlensed_{tt,ee,bb,te}``, ``lensed_{tt,ee,bb,te}``, ``kk``.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np

from mmdl.sky.units import T_CMB_K

_KEYS = ("unlensed_tt", "unlensed_ee", "unlensed_bb", "unlensed_te",
         "lensed_tt", "lensed_ee", "lensed_bb", "lensed_te", "kk")


# the file each choice reads, by its name under mmdl/data ("reference/": the reference code's files)
KAPPA_SPECTRUM_FILES = {"mmdl": "theory_spectra.npz", "reference": "reference/clkk_sim.npy"}
CMB_SPECTRA_FILES = {"mmdl": "theory_spectra.npz",
                     "reference": "reference/bode_almost_wmap5_lmax_1e4_scalCls.dat"}
UNLENSED_KEYS = ("unlensed_tt", "unlensed_ee", "unlensed_bb", "unlensed_te")


def data_file(name: str) -> Path:
    """A shipped data file by its name under ``mmdl/data`` (e.g. ``reference/clkk_sim.npy``)."""
    return Path(str(resources.files("mmdl.data"))) / name


def _file_for(files: dict, key: str, choice: str) -> Path:
    if choice not in files:
        raise ValueError(f"{key} = {choice!r}; valid: {', '.join(files)}")
    return data_file(files[choice])


def kappa_spectrum(choice: str, lmax: int) -> np.ndarray:
    """C_L^kk on L = 0..lmax that the Gaussian kappa is drawn from: "mmdl" (the shipped CAMB ``kk``) or
    "reference" (``clkk_sim.npy``, the spectrum of the reference code's Gaussian kappa, L <= 10000)."""
    path = _file_for(KAPPA_SPECTRUM_FILES, "kappa_spectrum", choice)
    if choice == "mmdl":
        return theory_spectra(lmax)["kk"]
    cl = read_cosmikyu_clkk(path)
    if lmax > len(cl) - 1:
        raise ValueError(f"kappa_spectrum = 'reference': {path.name} reaches L = {len(cl) - 1}; "
                         f"asked for lmax = {lmax}")
    return cl[: lmax + 1]


def cmb_spectra(choice: str, lmax: int) -> dict[str, np.ndarray]:
    """Unlensed ``unlensed_{tt,ee,bb,te}`` [uK_CMB^2] on ell = 0..lmax that the CMB is drawn from:
    "mmdl" (the shipped CAMB spectra) or "reference" (the S10 CAMB file
    ``bode_almost_wmap5_lmax_1e4_scalCls.dat``, ell <= 10000, BB = 0).

    The S10 file's EE turns negative at ell >= 6272 (CAMB round-off); there EE is set to 0, and TE is
    clipped to |TE| <= sqrt(TT EE) everywhere so that each ell's T/E covariance is positive semi-definite.
    """
    path = _file_for(CMB_SPECTRA_FILES, "cmb_spectra", choice)
    if choice == "mmdl":
        s = theory_spectra(lmax)
        return {k: s[k] for k in UNLENSED_KEYS}
    try:
        s = read_camb_scalcls(path, lmax)
    except ValueError as err:
        raise ValueError(f"cmb_spectra = 'reference': {err}") from None
    ee = np.maximum(s["unlensed_ee"], 0.0)
    bound = np.sqrt(s["unlensed_tt"] * ee)
    return {"unlensed_tt": s["unlensed_tt"], "unlensed_ee": ee, "unlensed_bb": s["unlensed_bb"],
            "unlensed_te": np.clip(s["unlensed_te"], -bound, bound)}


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
