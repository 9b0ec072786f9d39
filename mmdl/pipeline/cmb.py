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

The first two come from the same lensing calls as the lensed CMB (pixell's "u" and "p" outputs,
or ducc0 syntheses on the same rows), which leaves the lensed maps unchanged.

The lensing backend is the preset's ``lensing_backend`` (``lens_rows_ducc0``: ducc0 directly, in
few large bands; ``lens_rows_pixell``: ``pixell.lensing.lens_map_curved``, the route of the maps
released before issue 18); they agree to float32 rounding (docs/pipeline.md, "Lensing backends").
"""

from __future__ import annotations

import warnings

import ducc0
import numpy as np
from pixell import curvedsky, enmap, lensing

from mmdl.geometry.harmonics import (
    car_legendre,
    car_map2alm_bands,
    car_rings,
    car_row_synthesis,
    legendre_rings,
    mirror_order,
    sht_threads,
)
from mmdl.pipeline.corrections import corrected_kappa_alm
from mmdl.pipeline.seeds import rng_for
from mmdl.sky.spectra import cmb_spectra, white_alm

# Memory of one lensing call (measured at 0.5', lmax 10000: docs/performance.md, "Lensing"): a fixed
# part per full-sky pixel (the T, E, B and phi alm and synthesis_general's grid: pixell 9.4 GB
# measured at 0.5', 11 B per full-sky pixel leaves a margin; ducc0 in single precision 1.6 GB of
# alm and 5.8 GB of grid, 8.5 B) plus bytes per output pixel of the band (ducc0: positions 16,
# rotation 4, Q + iU 8 and ducc0's own copy of the points during its spin-2 call; 37 measured in
# session 13's 3-call stage, 19.4 GB; the optional unlensed maps and phi add 16).
LENS_FIXED_BYTES = {"pixell": 11.0, "ducc0": 8.5}  # [bytes per full-sky pixel]
LENS_BYTES_PER_PIXEL = {"pixell": 75, "ducc0": 37}  # [bytes per band pixel]
LENS_OPTIONAL_BYTES = 16  # [bytes per band pixel] of the unlensed T, Q, U and phi, when asked
# [bytes] for the band part of one call; pixell's gives the bands the maps released before issue 18
# were made in (1234 rows at 0.5'); ducc0's 3 calls at 0.5' (7257 rows; 5 with the optional maps),
# the stage's peak 19.5 GB (session 13; until then 5 calls, 7.6e9, 1.3x the time of 3)
LENS_BUDGET = {"pixell": 4e9, "ducc0": 11.6e9}
# synthesis_general accuracy: pixell's for float64; ducc0 runs in single precision (complex64 alm,
# float32 maps; ducc0 takes epsilon > 1e-6 there), 2.3e-7 rms from double precision in T at 0.5'
LENS_EPSILON = {"pixell": 1e-10, "ducc0": 2e-6}
LENS_PRECISION = {"pixell": "double", "ducc0": "single"}
LENS_OPTIONAL = ("cmb_unlensed", "phi")  # optional products made inside the lensing calls
DEFLECT_ROWS = 2048  # rows per deflection sub-band in a ducc0 band (0.5' stage: 223 s; 256 rows: 238 s)
# rows per multipole from which the deflection of all the rows comes faster from one Legendre
# transform than from syntheses on the rows (the route "legendre"): a spin-1 synthesis costs 3-4x a
# spin-0 one per ring; the two routes take the same time at 4', lmax 2700 (2700 rows), and the
# transform 1.79x less at 0.5' (21600 rows, lmax 10000: 118 s against 211 s; docs/performance.md)
DEFLECT_LEGENDRE_ROWS_PER_L = 1.0


def lens_band_rows(nx: int, backend: str = "ducc0", optional: bool = False) -> int:
    """Rows lensed per call by ``backend``: ``LENS_BUDGET`` over its bytes per band pixel (with the
    unlensed maps and phi when ``optional``). Each call costs about one full-sky transform at lmax
    (~100 CPU-s at lmax 10000) beside the rows' own work, so fewer, larger bands are faster. At
    0.5': pixell 1234 rows (18 calls, its route as the maps released before issue 18 were made),
    ducc0 7257 rows (3 calls; 5066 rows, 5 calls, with the optional maps)."""
    return max(1, int(LENS_BUDGET[backend] // (_band_bytes(backend, optional) * nx)))


def _band_bytes(backend: str, optional: bool) -> int:
    """Bytes per band pixel of a lensing call by ``backend`` (with the optional maps)."""
    return LENS_BYTES_PER_PIXEL[backend] + (LENS_OPTIONAL_BYTES if optional else 0)


def lensing_memory(shape, backend: str = "ducc0", optional: bool = False) -> float:
    """Peak memory [bytes] of lensing a full sky of ``shape`` (ny, nx) by ``backend`` in its bands
    (interpreter not included), with the unlensed maps and phi when ``optional``. At 0.5': pixell
    14.3 GB (13.4 measured), ducc0 19.5 GB (the stage measured 19.4 in session 13)."""
    ny, nx = shape[-2:]
    band = min(lens_band_rows(nx, backend, optional), ny) * nx
    return LENS_FIXED_BYTES[backend] * ny * nx + band * _band_bytes(backend, optional)


def lensing_settings(preset, nx: int, nrows: int | None = None) -> dict:
    """How ``preset`` lenses ``nrows`` rows (default: all, a full sky of ``nx`` columns) of the CMB:
    backend, synthesis accuracy (epsilon) and precision, lmax, rows per call and the route of the
    deflection (the provenance of the lensed maps)."""
    backend = preset.lensing_backend
    optional = bool(set(LENS_OPTIONAL) & set(preset.optional_products))
    return {"backend": backend, "epsilon": LENS_EPSILON[backend], "precision": LENS_PRECISION[backend],
            "lmax": preset.lmax_cmb, "band_rows": lens_band_rows(nx, backend, optional),
            "deflection": deflection_route(backend, nx // 2 if nrows is None else nrows, preset.lmax_cmb)}


def deflection_route(backend: str, nrows: int, lmax: int) -> str:
    """How ``backend`` computes the deflection on ``nrows`` full-sky CAR rows: "legendre" (ducc0, at
    least ``DEFLECT_LEGENDRE_ROWS_PER_L`` x lmax rows: one transform of its Legendre coefficients
    for all the calls, ``deflection_legendre``), "rings" (ducc0: a synthesis on each call's rows)
    or "pixell" (inside ``lens_map_curved``)."""
    if backend == "pixell":
        return "pixell"
    return "legendre" if nrows >= DEFLECT_LEGENDRE_ROWS_PER_L * lmax else "rings"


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
    how = lensing_settings(real.preset, shape[1], ny)
    band = {"band_rows": how["band_rows"], "backend": how["backend"], "spectra": spectra}
    lensed_cmb(real.seed, kalm, shape, wcs, lmax, out=out, rows=rows, **band, **extra,
               deflection=_deflection_work(real, ny, lmax))
    real.workdir.drop("deflection_leg")
    modes = [name for name in ("cmb_e", "cmb_b") if name in asked]
    if modes:
        full = out
        if real.patch:
            full = real.workdir.array("cmb_fullsky", (3,) + tuple(shape))
            leg = _deflection_work(real, shape[0], lmax)
            lensed_cmb(real.seed, kalm, shape, wcs, lmax, out=full, deflection=leg, **band)
            real.workdir.drop("deflection_leg")
        eb = lensed_eb_alm(full, shape, real.stored_wcs, lmax)
        for name in modes:
            alm = eb[("cmb_e", "cmb_b").index(name)][None]
            target = real.workdir.array(name, (ny, shape[1]))
            synthesize = car_row_synthesis(alm, lmax, shape, real.stored_wcs, rows=rows)
            for a in range(rows[0], rows[1], EB_BAND_ROWS):
                b = min(a + EB_BAND_ROWS, rows[1])
                target[a - rows[0]:b - rows[0]] = synthesize(a, b)[0]


EB_BAND_ROWS = 540  # rows per synthesis of the E and B maps


def _deflection_work(real, nrows: int, lmax: int):
    """The work array ``deflection_leg`` (2, nrows, lmax + 1) complex64 for the deflection's Legendre
    coefficients, on disk rather than beside the lensing calls, when its route is "legendre"; else
    None."""
    if deflection_route(real.preset.lensing_backend, nrows, lmax) != "legendre":
        return None
    return real.workdir.array("deflection_leg", (2, nrows, lmax + 1), dtype="complex64")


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
               phi=None, backend: str = "ducc0", deflection=None, route: str | None = None) -> np.ndarray:
    """Lensed T, Q, U [uK_CMB] float32 on a CAR geometry from kappa_alm (up to lmax), the unlensed
    CMB drawn from ``spectra`` (``unlensed_teb``).

    ``rows`` (y0, y1) restricts the output to those rows (a patch); the rows are lensed in bands of
    ``band_rows`` (default: all at once), each a separate call of ``backend`` ("pixell":
    ``pixell.lensing.lens_map_curved``; "ducc0": ``lens_rows_ducc0``) on the band's rows, so memory
    holds one band. ``out`` (3, y1 - y0, nx) receives the maps; ``unlensed`` (3, y1 - y0, nx) the
    unlensed T, Q, U [uK_CMB] and ``phi`` (y1 - y0, nx) the lensing potential (dimensionless),
    when given.

    ``route`` is the deflection's (default :func:`deflection_route`'s for the rows): with
    "legendre" (ducc0, many rows) the deflection of all the rows comes from one transform
    (:func:`deflection_legendre`), held in ``deflection`` (2, y1 - y0, lmax + 1) complex64 when
    given (a work array on disk: 3.46 GB at 0.5'), else in memory; with "rings" each call
    synthesises it on its rows (the route of the maps made before session 14; the two agree to
    2e-7).
    """
    if backend not in LENS_EPSILON:
        raise ValueError(f"unknown lensing backend {backend!r}; valid: {', '.join(LENS_EPSILON)}")
    if route not in (None, "legendre", "rings") or (route and backend != "ducc0"):
        raise ValueError(f"deflection route {route!r} is not one of ducc0's: legendre, rings")
    ell = np.arange(lmax + 1.0)
    to_phi = np.zeros(lmax + 1)
    to_phi[1:] = 2.0 / (ell[1:] * (ell[1:] + 1))
    phi_alm = curvedsky.almxfl(np.asarray(kappa_alm, np.complex128), to_phi)
    teb = unlensed_teb(seed, lmax, spectra)
    if LENS_PRECISION[backend] == "single":  # one copy of the alm, not a double one beside it
        phi_alm, teb = phi_alm.astype(np.complex64), teb.astype(np.complex64)
    y0, y1 = rows if rows is not None else (0, shape[-2])
    if out is None:
        out = np.zeros((3, y1 - y0, shape[-1]), np.float32)
    leg = None
    if (route or deflection_route(backend, y1 - y0, lmax)) == "legendre":
        leg = deflection_legendre(phi_alm, lmax, shape, wcs, (y0, y1), out=deflection)
    for band in lens_bands(y0, y1, shape[-2], band_rows or (y1 - y0), backend):
        if backend == "pixell":
            maps = lens_rows_pixell(phi_alm, teb, lmax, shape, wcs, int(band[0]), int(band[-1]) + 1,
                                    unlensed=unlensed is not None, phi=phi is not None)
        else:
            maps = lens_rows_ducc0(phi_alm, teb, lmax, shape, wcs, band, unlensed=unlensed is not None,
                                   phi=phi is not None, deflection=None if leg is None else (leg, y0))
        done = 0
        for run in np.split(band, np.flatnonzero(np.diff(band) != 1) + 1):
            a, b, part = int(run[0]) - y0, int(run[-1]) + 1 - y0, slice(done, done + len(run))
            out[:, a:b] = maps["l"][:, part]
            if unlensed is not None:
                unlensed[:, a:b] = maps["u"][:, part]
            if phi is not None:
                phi[a:b] = maps["p"][0, part]
            done += len(run)
        del maps  # not held through the next call (a band's output: 2.3 GB at 0.5')
    return out


def lens_bands(y0: int, y1: int, ny: int, step: int, backend: str = "ducc0") -> list[np.ndarray]:
    """The map rows of each lensing call (sorted) for rows [y0, y1) of a ``ny``-row map, ``step`` per
    call: consecutive rows for pixell; for ducc0 rows paired with their mirrors where both are asked
    for (a full sky: all), so its bands on a full sky are two mirrored runs of rows each."""
    if backend == "pixell":
        return [np.arange(a, min(a + step, y1)) for a in range(y0, y1, step)]
    order = mirror_order(np.arange(y0, y1), ny)
    return [np.sort(order[i:i + step]) for i in range(0, len(order), step)]


def lens_rows_pixell(phi_alm, teb, lmax: int, shape, wcs, y0: int, y1: int, unlensed: bool = False,
                     phi: bool = False) -> dict:
    """Rows [y0, y1) lensed by one ``pixell.lensing.lens_map_curved`` call (its default accuracy:
    epsilon 1e-10 for float64 alm): {"l": lensed T, Q, U [uK_CMB], "u": unlensed T, Q, U, "p": phi}
    (the last two when asked), float32 arrays (3 or 1, y1 - y0, nx)."""
    bshape, bwcs = enmap.slice_geometry(tuple(shape[-2:]), wcs, (slice(y0, y1), slice(None)))
    outputs = "l" + ("u" if unlensed else "") + ("p" if phi else "")
    with warnings.catch_warnings():  # pixell announces a future switch of its default backend
        warnings.simplefilter("ignore", UserWarning)
        maps = lensing.lens_map_curved((3,) + tuple(bshape[-2:]), bwcs, phi_alm, teb, dtype=np.float32,
                                       output=outputs, method="pixell")
    res = {k: np.asarray(m) for k, m in zip(outputs, maps if isinstance(maps, tuple) else (maps,))}
    if phi:
        res["p"] = res["p"].reshape(1, y1 - y0, -1)
    return res


def deflection_legendre(phi_alm, lmax: int, shape, wcs, rows, out=None):
    """Legendre coefficients (2, y1 - y0, lmax + 1) complex64 of the deflection grad phi on rows
    ``rows`` (y0, y1) of a full-sky CAR geometry: one ducc0 ``alm2leg`` (mode "DERIV1", through an
    equidistant theta grid: ``harmonics.car_legendre``) for all the lensing calls, which then need
    only Fourier transforms along their rows. At 0.5' (lmax 10000) 3.46 GB and 1.79x faster than
    spin-1 syntheses on the calls' rows; equal to them to 2e-7. Written into ``out`` (an array of
    that shape, e.g. a zarr work array) when given, which is returned."""
    leg = car_legendre(np.asarray(phi_alm, np.complex64)[None], lmax, shape, wcs, spin=1, rows=rows,
                       mode="DERIV1")
    if out is None:
        return leg
    out[...] = leg
    return out


def _leg_rows(leg, rows, first: int) -> np.ndarray:
    """``leg[:, rows - first]`` (rows in any order) of a numpy or zarr array, read in contiguous runs."""
    order = np.argsort(rows, kind="stable")
    srt = np.asarray(rows)[order] - first
    runs = np.split(srt, np.flatnonzero(np.diff(srt) != 1) + 1)
    parts = np.concatenate([np.asarray(leg[:, int(r[0]):int(r[-1]) + 1]) for r in runs], axis=1)
    out = np.empty_like(parts)
    out[:, order] = parts
    return out


def ring_deflection(phi_alm, lmax: int, rings: dict, rows, deflection=None) -> np.ndarray:
    """The deflection grad phi (2, npix) float32 on ``rings`` (``car_rings`` of map rows ``rows``):
    a spin-1 "DERIV1" synthesis of ``phi_alm`` (complex64), or Fourier transforms of its Legendre
    coefficients ``deflection`` = (leg, first row of leg) of :func:`deflection_legendre`."""
    if deflection is None:
        return ducc0.sht.synthesis(alm=phi_alm[None], spin=1, mode="DERIV1", lmax=lmax,
                                   nthreads=sht_threads(), **rings)
    return legendre_rings(_leg_rows(deflection[0], rows, deflection[1]), rings)


def lens_rows_ducc0(phi_alm, teb, lmax: int, shape, wcs, rows, unlensed: bool = False, phi: bool = False,
                    epsilon: float = LENS_EPSILON["ducc0"], deflection=None) -> dict:
    """Rows ``rows`` (sorted indices) lensed with ducc0 directly, as ``pixell.lensing.lens_map_curved``
    does, in single precision (the alm as complex64): the deflection grad phi on the rows (a spin-1
    "DERIV1" synthesis, or from its Legendre coefficients ``deflection`` = (leg, first row of leg)
    of :func:`deflection_legendre`), the deflected positions and the polarization rotation
    (``ducc0.misc.get_deflected_angles``, geodesic, in float64), the T (spin 0) and E, B (spin 2)
    alm evaluated there (``ducc0.sht.synthesis_general``, accuracy ``epsilon`` > 1e-6) and Q + iU
    rotated (``ducc0.misc.lensing_rotate``). The deflection is computed in sub-bands of
    ``DEFLECT_ROWS`` rows, mirrored rows together (half the cost); the band holds
    ``LENS_BYTES_PER_PIXEL`` bytes per pixel. Returns what ``lens_rows_pixell`` does, on the rows in
    the order given."""
    rows = np.asarray(rows)
    phi_alm, teb = np.asarray(phi_alm, np.complex64), np.asarray(teb, np.complex64)
    nx, n, threads = shape[-1], len(rows), sht_threads()
    npix = n * nx
    loc, gamma = np.empty((n, nx, 2)), np.empty((n, nx), np.float32)
    res = {}
    if unlensed:
        res["u"] = np.empty((3, n, nx), np.float32)
    if phi:
        res["p"] = np.empty((1, n, nx), np.float32)
    order = mirror_order(rows, shape[-2])
    for i in range(0, n, DEFLECT_ROWS):
        sub = order[i:i + DEFLECT_ROWS]
        at = np.searchsorted(rows, sub)  # their places in the band
        rings, step = car_rings(shape, wcs, sub)
        kw = {"lmax": lmax, "nthreads": threads, **rings}
        grad = ring_deflection(phi_alm, lmax, rings, sub, deflection)
        ptg = ducc0.misc.get_deflected_angles(deflect=grad.T.astype(np.float64), calc_rotation=True, **rings,
                                              nthreads=threads)
        ptg = ptg.reshape(len(sub), nx, 3)
        loc[at], gamma[at] = ptg[..., :2], ptg[..., 2]
        del grad, ptg
        if unlensed:
            t = ducc0.sht.synthesis(alm=teb[:1], spin=0, **kw)
            qu = ducc0.sht.synthesis(alm=teb[1:], spin=2, **kw)
            res["u"][:, at] = np.concatenate([t, qu]).reshape(3, len(sub), nx)[..., ::step]
        if phi:
            p = ducc0.sht.synthesis(alm=phi_alm[None], spin=0, **kw)
            res["p"][0, at] = p.reshape(len(sub), nx)[:, ::step]
    loc, gamma = loc.reshape(npix, 2), gamma.reshape(npix)
    loc[:, 1] %= 2 * np.pi  # ducc0 wants longitudes in [0, 2 pi)
    general = {"lmax": lmax, "loc": loc, "epsilon": epsilon, "nthreads": threads}
    # E, B first, rotated before T is evaluated: the band never holds T beside the rotation (the
    # peak is the spin-2 call's: positions, rotation, Q + iU and ducc0's 16 B per point)
    qu = np.empty(npix, np.complex64)  # Q + iU, written by ducc0 through a (2, npix) real view
    ducc0.sht.experimental.synthesis_general(alm=teb[1:], spin=2, map=qu.view(np.float32).reshape(npix, 2).T,
                                             **general)
    ducc0.misc.lensing_rotate(qu, gamma, 2, threads)
    del gamma
    t = ducc0.sht.experimental.synthesis_general(alm=teb[:1], spin=0, **general)
    del loc
    lensed = np.empty((3, n, nx), np.float32)
    lensed[0] = t.reshape(n, nx)[:, ::step]
    del t
    qu = qu.reshape(n, nx)[:, ::step]
    lensed[1], lensed[2] = qu.real, qu.imag
    res["l"] = lensed
    return res
