"""The lensed CMB: unlensed T, E, B drawn from the preset's spectra (``cmb_spectra``: the shipped CAMB
spectra or the S10 file), lensed by the network kappa.

The optional products a preset asks for (``optional_products``) are by-products of this stage, on
the same output rows as the lensed CMB (work arrays named as the products):

- ``cmb_unlensed``: the unlensed T, Q, U [uK_CMB] (the T, E, B alm before lensing);
- ``phi``: the lensing potential (dimensionless) the CMB was lensed with, phi_lm = 2 kappa_lm / (l(l+1))
  from the corrected kappa up to ``lmax_cmb`` (kappa = -1/2 nabla^2 phi);
- ``cmb_e``, ``cmb_b``: the E and B alm of the lensed Q, U (a full-sky spin-2 analysis up to
  ``lmax_cmb``) as spin-0 maps [uK_CMB]. They need the full sky's lensed Q, U: on a patch the full
  sky is lensed once more for them.

The first two come from the same ``pixell.lensing.lens_map_curved`` calls as the lensed CMB (its
"u" and "p" outputs), which leaves the lensed maps unchanged.
"""

from __future__ import annotations

import warnings

import numpy as np
from pixell import curvedsky, enmap, lensing

from mmdl.geometry.harmonics import car_map2alm_bands, synthesize_car_rows
from mmdl.pipeline.corrections import corrected_kappa_alm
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
    bands of ``lens_band_rows``), lensed by the corrected kappa -> the work array ``cmb``, and the
    optional products the preset asks for (see the module doc) -> work arrays of their names."""
    shape, wcs, lmax = real.shape, real.wcs, real.preset.lmax_cmb
    asked = real.preset.optional_products
    spectra = cmb_spectra(real.preset.cmb_spectra, lmax)
    kalm = corrected_kappa_alm(real, lmax)
    rows = (real.cut[0], real.cut[1]) if real.patch else (0, shape[0])
    ny = rows[1] - rows[0]
    out = real.workdir.array("cmb", (3, ny, shape[1]))
    extra = {}
    if "cmb_unlensed" in asked:
        extra["unlensed"] = real.workdir.array("cmb_unlensed", (3, ny, shape[1]))
    if "phi" in asked:
        extra["phi"] = real.workdir.array("phi", (ny, shape[1]))
    band_rows = lens_band_rows(shape[1])
    lensed_cmb(real.seed, kalm, shape, wcs, lmax, out=out, rows=rows, band_rows=band_rows, spectra=spectra,
               **extra)
    modes = [name for name in ("cmb_e", "cmb_b") if name in asked]
    if modes:
        full = out
        if real.patch:
            full = real.workdir.array("cmb_fullsky", (3,) + tuple(shape))
            lensed_cmb(real.seed, kalm, shape, wcs, lmax, out=full, band_rows=band_rows, spectra=spectra)
        eb = lensed_eb_alm(full, shape, real.stored_wcs, lmax)
        for name in modes:
            alm = eb[("cmb_e", "cmb_b").index(name)][None]
            target = real.workdir.array(name, (ny, shape[1]))
            for a in range(rows[0], rows[1], EB_BAND_ROWS):
                b = min(a + EB_BAND_ROWS, rows[1])
                band = synthesize_car_rows(alm, lmax, shape, real.stored_wcs, a, b)[0]
                target[a - rows[0]:b - rows[0]] = band


EB_BAND_ROWS = 540  # rows per synthesis of the E and B maps


def lensed_eb_alm(cmb, shape, wcs, lmax: int) -> np.ndarray:
    """(2, nalm) complex64 E and B alm [uK_CMB] of a full-sky lensed CMB ``cmb`` (3, ny, nx) T, Q, U
    (array or zarr array; read in row bands), up to ``lmax``."""
    return car_map2alm_bands(lambda a, b: np.asarray(cmb[1:3, a:b]), shape, wcs, lmax, spin=2)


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
               band_rows: int | None = None, spectra: dict | None = None, unlensed=None,
               phi=None) -> np.ndarray:
    """Lensed T, Q, U [uK_CMB] float32 on a CAR geometry from kappa_alm (up to lmax), the unlensed
    CMB drawn from ``spectra`` (``unlensed_teb``).

    ``rows`` (y0, y1) restricts the output to those rows (a patch); the rows are lensed in bands of
    ``band_rows`` (default: all at once), each a separate ``pixell.lensing.lens_map_curved`` call on
    the band's geometry, so memory holds one band. ``out`` (3, y1 - y0, nx) receives the maps;
    ``unlensed`` (3, y1 - y0, nx) the unlensed T, Q, U [uK_CMB] and ``phi`` (y1 - y0, nx) the
    lensing potential (dimensionless), when given.
    """
    ell = np.arange(lmax + 1.0)
    to_phi = np.zeros(lmax + 1)
    to_phi[1:] = 2.0 / (ell[1:] * (ell[1:] + 1))
    phi_alm = curvedsky.almxfl(np.asarray(kappa_alm, np.complex128), to_phi)
    teb = unlensed_teb(seed, lmax, spectra)
    y0, y1 = rows if rows is not None else (0, shape[-2])
    if out is None:
        out = np.zeros((3, y1 - y0, shape[-1]), np.float32)
    step = band_rows or (y1 - y0)
    for a in range(y0, y1, step):
        b = min(a + step, y1)
        bshape, bwcs = enmap.slice_geometry(tuple(shape[-2:]), wcs, (slice(a, b), slice(None)))
        outputs = "l" + ("u" if unlensed is not None else "") + ("p" if phi is not None else "")
        with warnings.catch_warnings():  # pixell announces a future switch of its default backend
            warnings.simplefilter("ignore", UserWarning)
            maps = lensing.lens_map_curved((3,) + tuple(bshape[-2:]), bwcs, phi_alm, teb, dtype=np.float32,
                                           output=outputs, method="pixell")
        maps = dict(zip(outputs, maps if isinstance(maps, tuple) else (maps,)))
        out[:, a - y0:b - y0] = np.asarray(maps["l"])
        if unlensed is not None:
            unlensed[:, a - y0:b - y0] = np.asarray(maps["u"])
        if phi is not None:
            phi[a - y0:b - y0] = np.asarray(maps["p"])
    return out
