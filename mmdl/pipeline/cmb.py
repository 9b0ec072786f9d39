"""The lensed CMB: unlensed T, E, B drawn from the preset's spectra (``cmb_spectra``: the shipped CAMB
spectra or the S10 file), lensed by the network kappa."""

from __future__ import annotations

import warnings

import numpy as np
from pixell import curvedsky, enmap, lensing

from mmdl.geometry.harmonics import car_alm
from mmdl.pipeline.seeds import rng_for
from mmdl.sky.spectra import cmb_spectra, white_alm

LENS_BUDGET = 8e9  # [bytes] memory for one lensing band (``lens_band_rows``)


def lens_band_rows(nx: int, budget_bytes: float = LENS_BUDGET) -> int:
    """Rows lensed per call: pixell's lensing holds ~150 bytes per output pixel (measured: 17.0 GB
    peak for 2480 rows at 0.5'), kept within ``budget_bytes``. Each call also costs about one
    full-sky transform at lmax, so fewer, larger bands are faster."""
    return max(1, int(budget_bytes // (150 * nx)))


def write_lensed_cmb(real, opts=None) -> None:
    """The stage: lensed T, Q, U of ``real`` on its output rows (the patch's, or the full sky in
    bands of ``lens_band_rows``), lensed by the corrected kappa -> the work array ``cmb``."""
    shape, wcs, lmax = real.shape, real.wcs, real.preset.lmax_cmb
    spectra = cmb_spectra(real.preset.cmb_spectra, lmax)
    kalm = car_alm(real.workdir.channel("corrected", "kappa"), shape, real.stored_wcs, lmax)
    rows = (real.cut[0], real.cut[1]) if real.patch else (0, shape[0])
    out = real.workdir.array("cmb", (3, rows[1] - rows[0], shape[1]))
    lensed_cmb(real.seed, kalm, shape, wcs, lmax, out=out, rows=rows, band_rows=lens_band_rows(shape[1]),
               spectra=spectra)


def unlensed_teb(seed: int, lmax: int, spectra: dict | None = None) -> np.ndarray:
    """(3, nalm) T, E, B alm [uK_CMB] with the unlensed TT/EE/TE/BB of ``spectra``
    (``mmdl.sky.spectra.cmb_spectra``; default its "mmdl" choice)."""
    s = cmb_spectra("mmdl", lmax) if spectra is None else spectra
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
               band_rows: int | None = None, spectra: dict | None = None) -> np.ndarray:
    """Lensed T, Q, U [uK_CMB] float32 on a CAR geometry from kappa_alm (up to lmax), the unlensed
    CMB drawn from ``spectra`` (``unlensed_teb``).

    ``rows`` (y0, y1) restricts the output to those rows (a patch); the rows are lensed in bands of
    ``band_rows`` (default: all at once), each a separate ``pixell.lensing.lens_map_curved`` call on
    the band's geometry, so memory holds one band. ``out`` (3, y1 - y0, nx) receives the maps.
    """
    ell = np.arange(lmax + 1.0)
    to_phi = np.zeros(lmax + 1)
    to_phi[1:] = 2.0 / (ell[1:] * (ell[1:] + 1))
    phi = curvedsky.almxfl(np.asarray(kappa_alm, np.complex128), to_phi)
    teb = unlensed_teb(seed, lmax, spectra)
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
