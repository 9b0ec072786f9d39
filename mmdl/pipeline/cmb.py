"""The lensed CMB: unlensed T, E, B drawn from the shipped spectra, lensed by the network kappa."""

from __future__ import annotations

import warnings

import numpy as np

from mmdl.pipeline.seeds import rng_for


def white_alm(rng: np.random.Generator, lmax: int) -> np.ndarray:
    """Unit-variance complex alm (healpy layout; m = 0 real)."""
    n = (lmax + 1) * (lmax + 2) // 2
    a = (rng.standard_normal(n) + 1j * rng.standard_normal(n)) / np.sqrt(2)
    a[: lmax + 1] = rng.standard_normal(lmax + 1)
    return a


def unlensed_teb(seed: int, lmax: int) -> np.ndarray:
    """(3, nalm) T, E, B alm [uK_CMB] with the TT/EE/TE/BB spectra of ``mmdl.sky.theory_spectra``."""
    from pixell import curvedsky

    from mmdl.sky import theory_spectra

    s = theory_spectra(lmax)
    rng = rng_for(seed, "cmb")
    g = [white_alm(rng, lmax) for _ in range(3)]
    tt, ee, te, bb = s["unlensed_tt"], s["unlensed_ee"], s["unlensed_te"], s["unlensed_bb"]
    l00 = np.sqrt(tt)
    l10 = np.divide(te, l00, out=np.zeros_like(te), where=l00 > 0)
    l11 = np.sqrt(np.maximum(ee - l10**2, 0))
    t = curvedsky.almxfl(g[0], l00)
    e = curvedsky.almxfl(g[0], l10) + curvedsky.almxfl(g[1], l11)
    b = curvedsky.almxfl(g[2], np.sqrt(bb))
    return np.array([t, e, b])


def lensed_cmb(seed: int, kappa_alm: np.ndarray, shape, wcs, lmax: int, out=None, rows=None,
               band_rows: int | None = None) -> np.ndarray:
    """Lensed T, Q, U [uK_CMB] float32 on a CAR geometry from kappa_alm (up to lmax).

    ``rows`` (y0, y1) restricts the output to those rows (a patch); the rows are lensed in bands of
    ``band_rows`` (default: all at once), each a separate ``pixell.lensing.lens_map_curved`` call on
    the band's geometry, so memory holds one band. ``out`` (3, y1 - y0, nx) receives the maps.
    """
    from pixell import curvedsky, enmap, lensing

    ell = np.arange(lmax + 1.0)
    to_phi = np.zeros(lmax + 1)
    to_phi[1:] = 2.0 / (ell[1:] * (ell[1:] + 1))
    phi = curvedsky.almxfl(np.asarray(kappa_alm, np.complex128), to_phi)
    teb = unlensed_teb(seed, lmax)
    y0, y1 = rows if rows is not None else (0, shape[-2])
    if out is None:
        out = np.zeros((3, y1 - y0, shape[-1]), np.float32)
    step = band_rows or (y1 - y0)
    for a in range(y0, y1, step):
        b = min(a + step, y1)
        bshape, bwcs = enmap.slice_geometry(tuple(shape[-2:]), wcs, (slice(a, b), slice(None)))
        with warnings.catch_warnings():  # pixell announces a future switch of its default backend
            warnings.simplefilter("ignore", UserWarning)
            lensed = lensing.lens_map_curved((3,) + tuple(bshape[-2:]), bwcs, phi, teb, dtype=np.float32,
                                             output="l", method="pixell")
        out[:, a - y0:b - y0] = np.asarray(lensed[0] if isinstance(lensed, tuple) else lensed)
    return out
