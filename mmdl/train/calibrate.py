"""Calibration of the pipeline's corrections for a trained model (paper section 3.5).

For several seeds the pipeline runs the model up to the raw stitched maps; fresh training skies
(mock) at the same resolution are the reference. Then, for kappa, ksz and tsz:

- the 2-D transfer function: a separable filter outer(py, px) for the *anisotropy* of the tiling
  only: the full-map 2-D Fourier ratio sqrt(P_ref / P_net) divided by its mean in each |k| annulus,
  fitted separably, gains bounded to [1 / TF2D_BOUND, TF2D_BOUND]; dropped (the identity) when it
  would leave more power on the grid axes than both the raw maps and the reference have;
- the 1-D transfer function: sqrt(C_ref / C_net) of the 2-D-corrected maps, averaged over
  realizations and Gaussian-smoothed with sigma_l = 10;

and for cib and radio the source-count correction: the monotone map of network pixel fluxes (or of
the network's collapsed peaks) onto the reference's at equal quantiles (mJy at 148 GHz), applied
before the flux cut. Beyond the paper, for ksz and tsz only, the kappa mixing (:func:`kappa_mixing`,
its gain on the network map bounded: 0 <= beta <= MIX_BETA_BOUND) gives
the reference's cross spectrum with kappa and, within the bound, its auto spectrum, and a pixel table
(:func:`pixel_table`), fitted and applied last, maps the tSZ values onto the reference's at equal
quantiles, so that a reference with Compton-y >= 0 gives a tSZ decrement everywhere. Source maps
get no additive correction: they stay non-negative and as sparse as the network made them. Beyond
the paper too, their *source modulation* (:func:`fit_source_modulation`) is the same mixing fitted
to their density contrast and applied as a positive factor exp(h), followed by a second quantile
table: it gives the contrast the reference's spectrum and cross spectrum with kappa, and every pixel
keeps its sign and its zero.
Everything is returned as a :class:`mmdl.pipeline.calibration.Calibration`, the record a model
directory's ``calibration.npz`` holds, with a report of the fitted gains and their bounds.
"""

from __future__ import annotations

import numpy as np
from pixell import curvedsky, enmap
from scipy.ndimage import gaussian_filter1d

from mmdl.geometry import fullsky_geometry, row_pixel_area
from mmdl.geometry.harmonics import car_alm
from mmdl.mock import mock_sky
from mmdl.pipeline.calibration import (
    SMOOTH_FOREGROUNDS,
    Calibration,
    CellSplit,
    SourceModulation,
    SourceTable,
)
from mmdl.pipeline.corrections import (
    MODULATION_BOUND,
    apply_kappa_mixing,
    apply_pixel_table,
    apply_transfer_1d,
    apply_transfer_2d,
    modulate,
    modulation_alm,
    source_contrast_alm,
    table_and_cut,
    table_area,
)
from mmdl.pipeline.model import load_model
from mmdl.pipeline.presets import load_preset
from mmdl.pipeline.run import Realization
from mmdl.products import NETWORK_CHANNELS, REFERENCE_FREQUENCY_GHZ, SOURCE_MAPS
from mmdl.s10_layout import S10Inputs
from mmdl.sky import mjy_to_uk, uk_to_mjy
from mmdl.sky.sources import cell_half_widths, collapse_peaks, fit_cell_splits, gather_cells, map_fluxes
from mmdl.stats.anisotropy import DEFAULT_PATCH, grid_axis_power
from mmdl.stats.spectra import bin_spectrum
from mmdl.store import MapGeometry
from mmdl.train.s10 import rotated_sky

SIGMA_L = 10.0
TF2D_BOUND = 2.0  # 2-D transfer-function gains within [1 / bound, bound]
MIX_BETA_BOUND = 2.0  # kappa-mixing beta within [0, bound]
MODULATION_PASSES = 3  # fits of a source modulation, each on the previous passes' maps
TABLE_POINTS = 400  # a source modulation's quantile tables, resampled to a common length
MODULATION_SHRINK = (0.75, 0.5, 0.35, 0.25)  # a guarded modulation's trial scales before it is dropped
AXIS_TOLERANCE = 1.05  # a 2-D transfer function may leave 5 % more grid-axis power than it found


def separable_fit(ratio: np.ndarray, weight: np.ndarray, iterations: int = 20
                  ) -> tuple[np.ndarray, np.ndarray]:
    """outer(a, b) ~ ratio by weighted least squares in log space, on (ny, nx//2+1) rfft2 bins
    (weights: e.g. the reference power, so empty bins do not count); returns (py (ny,), px_half)."""
    w = np.where(np.isfinite(ratio) & (ratio > 0), weight, 0.0)
    lr = np.log(np.where(w > 0, ratio, 1.0))
    a = np.zeros(ratio.shape[0])
    b = np.zeros(ratio.shape[1])
    for _ in range(iterations):  # alternating weighted means converge to the least-squares fit
        a = (w * (lr - b[None])).sum(1) / np.maximum(w.sum(1), 1e-300)
        b = (w * (lr - a[:, None])).sum(0) / np.maximum(w.sum(0), 1e-300)
    return np.exp(a), np.exp(b)


def full_px(px_half: np.ndarray, nx: int) -> np.ndarray:
    """A full numpy-FFT-order filter (nx,) from its non-negative-frequency half (nx//2+1,)."""
    out = np.empty(nx)
    out[: nx // 2 + 1] = px_half
    k = np.arange(nx // 2 + 1, nx)
    out[k] = px_half[nx - k]
    return out


def transfer_1d(cl_ref: np.ndarray, cl_net: np.ndarray, sigma_l: float = SIGMA_L) -> np.ndarray:
    """sqrt(C_ref / C_net), Gaussian-smoothed in ell for ell >= 2; the monopole and dipole are the
    unsmoothed ratios (so a network offset the reference lacks is removed: kappa and kSZ average
    to zero, tSZ keeps its decrement); 1 where either spectrum vanishes."""
    tf = np.ones(len(cl_ref))
    ok = (cl_net > 0) & (cl_ref >= 0)
    tf[ok] = np.sqrt(cl_ref[ok] / cl_net[ok])
    tf[2:] = gaussian_filter1d(tf[2:], sigma_l, mode="nearest")
    return tf


def kappa_mixing(cl_net, cl_ref, sigma_l: float = SIGMA_L, beta_bound: float | None = None):
    """Harmonic mixing X' = alpha_l kappa + beta_l X that gives the network pair (kappa, X) the
    reference's auto and cross spectra: the 2-point generalisation of :func:`transfer_1d`.

    ``cl_net``, ``cl_ref``: (C^kk, C^kX, C^XX), each (lmax + 1,), averaged over realizations. With the
    Cholesky factors L = [[a, 0], [b, c]] of [[C^kk, C^kX], [C^kX, C^XX]] (a = sqrt C^kk,
    b = C^kX / a, c = sqrt(C^XX - b^2)), the mixing is the second row of L_ref L_net^-1:
    alpha = (b_ref - c_ref b_net / c_net) / a_net, beta = c_ref / c_net. Then
    C^X'X' = C^XX_ref and C^kX' = (a_net / a_ref) C^kX_ref (kappa is left alone; it is already
    calibrated, a_net = a_ref). Spectra are Gaussian-smoothed with sigma_l for ell >= 2; the
    monopole and dipole get beta = sqrt(C^XX_ref / C^XX_net), alpha = 0. With ``beta_bound``, beta
    (the gain on the network's own map, which would amplify its anisotropies) is clipped to
    [0, beta_bound] and alpha follows from the clipped beta, alpha = (b_ref - beta b_net) / a_net:
    the cross spectrum is still the reference's, the auto spectrum falls short where beta is
    clipped.
    Returns (alpha, beta), each (lmax + 1,)."""
    def factors(cl):
        kk, kx, xx = (np.asarray(v, np.float64).copy() for v in cl)
        for v in (kk, kx, xx):
            v[2:] = gaussian_filter1d(v[2:], sigma_l, mode="nearest")
        a = np.sqrt(np.maximum(kk, 0.0))
        b = np.divide(kx, a, out=np.zeros_like(kx), where=a > 0)
        c = np.sqrt(np.maximum(xx - b * b, 0.0))
        return a, b, c, xx

    an, bn, cn, xn = factors(cl_net)
    _, br, cr, xr = factors(cl_ref)
    ok = (an > 0) & (cn > 0)
    alpha = np.zeros(len(an))
    beta = np.ones(len(an))
    alpha[ok] = (br[ok] - cr[ok] * bn[ok] / cn[ok]) / an[ok]
    beta[ok] = cr[ok] / cn[ok]
    for ell in (0, 1):
        alpha[ell] = 0.0
        beta[ell] = np.sqrt(xr[ell] / xn[ell]) if xn[ell] > 0 and xr[ell] >= 0 else 1.0
    if beta_bound is not None:
        beta = np.clip(beta, 0.0, beta_bound)
        alpha[ok] = (br[ok] - beta[ok] * bn[ok]) / an[ok]
        alpha[:2] = 0.0
    return alpha, beta


def pixel_table(net: np.ndarray, ref: np.ndarray, n_tail: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """(value_in, value_out) at common quantile levels of two signed pixel samples, levels dense in
    both tails; value_in strictly increasing. The smooth-field analogue of :func:`quantile_table`."""
    n = min(net.size, ref.size)
    tail = np.geomspace(3.0 / n, 0.05, n_tail)
    levels = np.unique(np.concatenate([tail, np.linspace(0.05, 0.95, 91), 1 - tail]))
    qin, qout = np.quantile(net, levels), np.quantile(ref, levels)
    keep = np.r_[True, np.diff(qin) > 0]
    return qin[keep], np.maximum.accumulate(qout[keep])


def quantile_table(net: np.ndarray, ref: np.ndarray, n_tail: int = 160) -> tuple[np.ndarray, np.ndarray]:
    """(flux_in, flux_out) at common quantile levels of two positive pixel-flux samples (zeros
    included), strictly increasing in flux_in; levels dense in the bright tail.

    The levels include each sample's zero fraction and the rank one pixel above it. A reference
    whose sources start at a flux s_min (the mock's radio: 0.1 mJy) has no pixel in (0, s_min), and
    its quantile function jumps there; with those levels the table jumps within one pixel's rank
    (out 0, then ~s_min), so the linear interpolation of :func:`mmdl.sky.sources.map_fluxes` does
    not put network pixels into the gap, and the first entry is the network's faintest non-zero
    flux, so no fluxes fall below it to be scaled down into the gap."""
    n = min(net.size, ref.size)
    edges = [f + d for f in (np.mean(net <= 0), np.mean(ref <= 0)) for d in (0.0, 1.0 / n)]
    levels = np.unique(np.clip(np.concatenate([np.linspace(0.0, 0.9, 46),
                                               1 - np.geomspace(0.1, 3.0 / n, n_tail), edges]), 0, 1))
    qin = np.quantile(net, levels, method="inverted_cdf")  # sample values, none between two of them
    qout = np.quantile(ref, levels, method="inverted_cdf")
    keep = np.r_[True, np.diff(qin) > 0] & (qin > 0)
    return qin[keep], np.maximum.accumulate(qout[keep])


def radial_k(shape) -> np.ndarray:
    """|k| [cycles per pixel] on the rfft2 grid (ny, nx//2+1) of a map of ``shape``."""
    ky = np.fft.fftfreq(shape[0])[:, None]
    kx = np.fft.rfftfreq(shape[1])[None, :]
    return np.hypot(ky, kx)


def fullsky_axis_ratio(power: np.ndarray, shape, k_max: float = 0.5) -> float:
    """Power on the rfft2 grid axes (|kx| <= 1 or |ky| <= 1 bins, k != 0) over the power off them in
    the same |k| annuli (mean of the annulus ratios weighted by the off-axis power), on a whole CAR
    map's FFT. Stripes and tile seams raise it; the CAR projection alone puts it near 2 for an
    isotropic full sky, so it serves as a relative guard (corrected against raw and reference),
    not as the patch statistic ``mmdl.stats.grid_axis_power``. ``k_max``: the largest |k| counted
    [cycles per pixel] (0.5: all; :func:`band_k_max` for a band limit)."""
    ny, nx = shape
    iy = np.abs(np.fft.fftfreq(ny) * ny)[:, None]
    ix = (np.fft.rfftfreq(nx) * nx)[None, :]
    on = ((iy <= 1) | (ix <= 1)) & ~((iy == 0) & (ix == 0))
    k = radial_k(shape)
    edges = np.geomspace(3.0 / min(ny, nx), k_max, 25)
    ring = np.digitize(k, edges)
    num = den = 0.0
    for r in range(1, len(edges)):
        sel = ring == r
        a, b = power[sel & on], power[sel & ~on]
        if a.size and b.size and b.mean() > 0:
            num += a.mean() / b.mean() * b.sum()
            den += b.sum()
    return float(num / den) if den else 1.0


def band_k_max(lmax: int, wcs) -> float:
    """The |k| [cycles per pixel] of multipole ``lmax`` on a CAR grid of pixel side |cdelt|."""
    return float(lmax * np.radians(abs(wcs.wcs.cdelt[0])) / (2 * np.pi))


def patch_axis_ratio(maps, wcs) -> float:
    """Mean grid-axis power ratio R (:func:`mmdl.stats.grid_axis_power`, the validation's statistic)
    of full-sky CAR maps (ny, nx) on the pixel grid ``wcs``, over square patches within 30 deg of
    the equator: 256 px at 4' (17 deg), the same size in degrees at other resolutions."""
    patch = max(32, round(DEFAULT_PATCH * 4.0 / abs(wcs.wcs.cdelt[0] * 60)))
    return float(np.mean([grid_axis_power(enmap.ndmap(np.asarray(m, np.float32), wcs), patch=patch)["ratio"]
                          for m in maps]))


def isotropic_part(ratio: np.ndarray, weight: np.ndarray, shape) -> np.ndarray:
    """The weighted mean of ``ratio`` (rfft2 grid) in |k| annuli, spread back onto the grid."""
    k = radial_k(shape)
    edges = np.concatenate([[0.0], np.geomspace(1.0 / max(shape), 0.75, 200)])
    ring = np.clip(np.digitize(k, edges) - 1, 0, len(edges) - 2)
    ok = np.isfinite(ratio) & (weight > 0)
    w = np.where(ok, weight, 0.0)
    num = np.bincount(ring.ravel(), (w * np.where(ok, ratio, 0.0)).ravel(), minlength=len(edges) - 1)
    den = np.bincount(ring.ravel(), w.ravel(), minlength=len(edges) - 1)
    mean = np.divide(num, den, out=np.ones_like(num), where=den > 0)
    return mean[ring]


def two_d_power(maps) -> np.ndarray:
    """Mean |rfft2|^2 of a list of CAR maps (ny, nx)."""
    return sum(np.abs(np.fft.rfft2(np.asarray(m, np.float64))) ** 2 for m in maps) / len(maps)


def fit_transfer_2d(nets, refs, bound: float = TF2D_BOUND, report: dict | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Separable 2-D transfer function (py, px), numpy FFT order, for the anisotropy of the maps
    ``nets`` against ``refs`` (lists of CAR maps (ny, nx), one per realization): the ratio
    sqrt(P_ref / P_net) over its isotropic part, fitted separably (mean log gain zero), gains
    clipped to [1 / bound, bound]. The identity when it would raise the grid-axis power of the
    maps above both theirs and the reference's (:func:`fullsky_axis_ratio`). ``report`` (a dict)
    receives the fitted gain range, the bound and the axis ratios."""
    shape = np.shape(nets[0])[-2:]
    p_net, p_ref = two_d_power(nets), two_d_power(refs)
    floor = 1e-8 * p_net.max()
    ratio = np.where(p_net > floor, np.sqrt(p_ref / np.maximum(p_net, floor)), np.nan)
    aniso = ratio / isotropic_part(ratio, p_ref, shape)
    py, pxh = separable_fit(aniso, p_ref)
    w = np.where(np.isfinite(aniso), p_ref, 0.0)
    mean_log = float((w * (np.log(py)[:, None] + np.log(pxh)[None, :])).sum() / max(w.sum(), 1e-300))
    py, pxh = py * np.exp(-mean_log / 2), pxh * np.exp(-mean_log / 2)
    fitted = (float(min(py.min(), pxh.min())), float(max(py.max(), pxh.max())))
    py, pxh = np.clip(py, 1 / bound, bound), np.clip(pxh, 1 / bound, bound)
    axis = {"reference": fullsky_axis_ratio(p_ref, shape), "network": fullsky_axis_ratio(p_net, shape),
            "corrected": fullsky_axis_ratio(p_net * (py[:, None] * pxh[None, :]) ** 2, shape)}
    kept = axis["corrected"] <= AXIS_TOLERANCE * max(axis["reference"], axis["network"])
    if report is not None:
        report["tf2d"] = {"fitted_gain_range": fitted, "bound": [1 / bound, bound], "kept": bool(kept),
                          "axis_power_ratio": axis}
    if not kept:
        return np.ones(shape[0]), np.ones(shape[1])
    return py, full_px(pxh, shape[1])


def fit_smooth_transfer(nets, refs, wcs, lmax: int, sigma_l: float = SIGMA_L, report: dict | None = None
                        ) -> dict:
    """2-D then 1-D transfer functions taking maps ``nets`` to the power of ``refs`` (lists of
    full-sky CAR maps (ny, nx), one per realization): {"py", "px", "tf1d"}."""
    py, px = fit_transfer_2d(nets, refs, report=report)

    def cl(m):
        return curvedsky.alm2cl(curvedsky.map2alm(enmap.ndmap(np.asarray(m, np.float64), wcs), lmax=lmax))

    cl_net = sum(cl(apply_transfer_2d(np.asarray(m, np.float32), py, px)) for m in nets) / len(nets)
    cl_ref = sum(cl(m) for m in refs) / len(refs)
    return {"py": py, "px": px, "tf1d": transfer_1d(cl_ref, cl_net, sigma_l)}


def pair_spectra(kappa_alms, x_alms) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(C^kk, C^kX, C^XX) averaged over realizations (lists of alm of equal lmax)."""
    n = len(kappa_alms)
    kk = sum(curvedsky.alm2cl(k) for k in kappa_alms) / n
    kx = sum(curvedsky.alm2cl(k, x) for k, x in zip(kappa_alms, x_alms, strict=True)) / n
    xx = sum(curvedsky.alm2cl(x) for x in x_alms) / n
    return kk, kx, xx


def power_over_reference(alms, ref_alms) -> dict:
    """The mean power of corrected calibration maps over the reference skies', from their alm
    (lists of equal lmax), in 12 logarithmic multipole bins from lmax / 30 to lmax: what the
    corrections leave on the skies they were fitted to (``docs/validation.md``: the tSZ keeps
    1.19x at low l)."""
    def mean_cl(a):
        return sum(curvedsky.alm2cl(x) for x in a) / len(a)

    cl, cl_ref = mean_cl(alms), mean_cl(ref_alms)
    edges = np.unique(np.geomspace(max(2, (len(cl) - 1) // 30), len(cl), 13).astype(int))
    ratio = bin_spectrum(cl, edges)[1] / bin_spectrum(cl_ref, edges)[1]
    return {"ell_edges": edges.tolist(), "ratio": np.round(ratio, 4).tolist(),
            "max_abs_dev": round(float(np.max(np.abs(ratio - 1))), 4)}


def source_table(nets_mjy, refs_mjy) -> tuple[np.ndarray, np.ndarray]:
    """Quantile table from lists of network and reference 148 GHz pixel-flux maps [mJy]."""
    return quantile_table(np.concatenate([np.ravel(m) for m in nets_mjy]),
                          np.concatenate([np.ravel(m) for m in refs_mjy]))


def modulation_taper(lmax: int, ell_max: int) -> np.ndarray:
    """Weights (lmax + 1,) of a source modulation's multipoles: 1 up to ell_max / 2, a cosine down to 0
    at ``ell_max``, 0 above. A modulation is a smooth factor: at multipoles near the pixel scale the
    contrast is the sources' own shot noise, and a factor made of it would rescale each source by
    its own flux."""
    ell = np.arange(lmax + 1)
    lo = ell_max / 2
    x = np.clip((ell - lo) / max(ell_max - lo, 1e-9), 0.0, 1.0)
    return 0.5 * (1 + np.cos(np.pi * x))


def fit_source_modulation(net_uk, ref_uk, k_net, k_ref, shape, wcs, lmax: int, area_of_rows,
                          flux_cut_mjy: float, sigma_l: float = SIGMA_L, beta_bound: float = MIX_BETA_BOUND,
                          ell_max: int | None = None, passes: int = MODULATION_PASSES,
                          guard: bool = False, report: dict | None = None) -> SourceModulation | None:
    """The source modulation of one positive field from network maps ``net_uk`` (a source map
    quantile-mapped and not cut, or -tSZ after its pixel table with ``flux_cut_mjy`` = inf) and
    reference maps ``ref_uk`` (cut), each (ny, nx) [uK_CMB at 148 GHz], and the alm of their kappa
    (``k_net``: the corrected network kappa; ``k_ref``).

    The contrasts delta = S / mean(S) - 1 of the cut maps play the part of X in :func:`kappa_mixing`
    (beta bounded to [0, ``beta_bound``]): the log-modulation h = (beta_l - 1) delta_lm +
    alpha_l kappa_lm gives, to first order in h, the contrast the reference's auto spectrum and its
    cross spectrum with kappa. The factor exp(h) is positive (held within [1 / MODULATION_BOUND,
    MODULATION_BOUND]), so no pixel changes sign and zeros stay zero. The factor spreads the
    fluxes, so a quantile table (:func:`source_table`) then maps them onto the reference's, and the
    flux cut follows. A sparse map is far from first order (its contrast is mostly shot noise, and
    the factor multiplies it), and the table changes the contrast too, so the fit is repeated
    ``passes`` times, each on the maps the previous passes made, table and cut included.
    The modulation acts up to ``ell_max`` (default lmax), tapered (:func:`modulation_taper`).
    With ``guard`` (a smooth field: tsz) a modulation that would leave more power on the Fourier grid
    axes than both the network maps and the reference have (the patch statistic R of
    :func:`patch_axis_ratio`, ``AXIS_TOLERANCE``) is shrunk towards the identity (alpha and beta - 1
    of every pass times the first of ``MODULATION_SHRINK`` that passes, the tables refitted), and
    dropped (None) when none does. The full-sky ratio (:func:`fullsky_axis_ratio`), which the CAR
    projection's RA-stretched polar rows dominate, is reported beside it. Both are reported for
    source maps too, unguarded: on them the full-sky ratio follows the networks' RA-stretched polar
    blobs, which the modulation brightens where the networks thinned them out
    (``docs/validation.md``)."""
    d_ref = [source_contrast_alm(m, shape, wcs, lmax, area_of_rows, flux_cut_mjy) for m in ref_uk]
    cl_ref = pair_spectra(k_ref, d_ref)
    ell_max = lmax if ell_max is None else ell_max
    taper = modulation_taper(lmax, ell_max)
    area = area_of_rows(0, shape[0])
    ref_mjy = [uk_to_mjy(r, REFERENCE_FREQUENCY_GHZ, area) for r in ref_uk]
    fits = []

    def run_passes(fitted=None, scale: float = 1.0):
        """The passes on the network maps: fitted afresh (``fitted`` None) or ``fitted``'s
        (alpha, beta) rows with alpha and beta - 1 times ``scale``; each pass's table refitted."""
        current = [np.asarray(m, np.float32) for m in net_uk]
        rows = {"alpha": [], "beta": [], "in": [], "out": []}
        for p in range(passes):
            d_net = [source_contrast_alm(m, shape, wcs, lmax, area_of_rows, flux_cut_mjy) for m in current]
            if fitted is None:
                cl_net = pair_spectra(k_net, d_net)
                free = kappa_mixing(cl_net, cl_ref, sigma_l)
                alpha, beta = kappa_mixing(cl_net, cl_ref, sigma_l, beta_bound=beta_bound)
                alpha, beta = alpha * taper, 1 + (beta - 1) * taper
                fits.append({"fitted_beta_range": [float(free[1][2:].min()), float(free[1][2:].max())],
                             "fitted_abs_alpha_max": float(np.abs(free[0]).max()),
                             "clipped_fraction": float(np.mean((free[1] > beta_bound) | (free[1] < 0))),
                             "abs_alpha_max": float(np.abs(alpha).max()),
                             "median_beta_l50+": float(np.median(beta[50:]))})
            else:
                alpha, beta = scale * fitted["alpha"][p], 1 + scale * (fitted["beta"][p] - 1)
            modulated = [modulate(m, modulation_alm(d, k, alpha, beta, lmax), lmax, shape, wcs)
                         for m, d, k in zip(current, d_net, k_net, strict=True)]
            flux_in, flux_out = resample_table(*source_table(
                [uk_to_mjy(m, REFERENCE_FREQUENCY_GHZ, area) for m in modulated], ref_mjy))
            current = [table_and_cut(m, flux_in, flux_out, area, flux_cut_mjy).astype(np.float32)
                       for m in modulated]
            for key, value in zip(rows, (alpha, beta, flux_in, flux_out), strict=True):
                rows[key].append(value)
        return rows, current

    k_max = band_k_max(lmax, wcs)
    full_sky = {"reference": fullsky_axis_ratio(two_d_power(ref_uk), shape, k_max),
                "network": fullsky_axis_ratio(two_d_power(net_uk), shape, k_max)}
    axis = {"reference": patch_axis_ratio(ref_uk, wcs), "network": patch_axis_ratio(net_uk, wcs)}
    limit = AXIS_TOLERANCE * max(axis["reference"], axis["network"])
    rows, current = run_passes()
    full_sky["modulated"] = fullsky_axis_ratio(two_d_power(current), shape, k_max)
    axis["modulated"] = patch_axis_ratio(current, wcs)
    tried = {1.0: axis["modulated"]}
    scale = 1.0
    final = current
    if guard and axis["modulated"] > limit:  # shrink it towards the identity until it passes
        scale = 0.0
        axis["unshrunk"], full_sky["unshrunk"] = axis["modulated"], full_sky["modulated"]
        for s in MODULATION_SHRINK:
            rows_s, shrunk = run_passes(rows, s)
            tried[s] = patch_axis_ratio(shrunk, wcs)
            if tried[s] <= limit:
                rows, scale, final = rows_s, s, shrunk
                axis["modulated"] = tried[s]
                full_sky["modulated"] = fullsky_axis_ratio(two_d_power(shrunk), shape, k_max)
                break
    kept = scale > 0
    if report is not None:
        report["modulation"] = {"ell_max": int(ell_max), "passes": fits, "beta_bound": [0.0, beta_bound],
                                "factor_bound_per_pass": [1 / MODULATION_BOUND, MODULATION_BOUND],
                                "patch_axis_ratio": axis, "axis_limit": limit,
                                "axis_power_ratio_to_lmax": full_sky, "guarded": guard, "scale": scale,
                                "patch_axis_ratio_by_scale": {str(k): v for k, v in tried.items()},
                                "kept": bool(kept)}
        report["power_over_reference"] = power_over_reference(
            [car_alm(m, shape, wcs, lmax) for m in (final if kept else net_uk)],
            [car_alm(m, shape, wcs, lmax) for m in ref_uk])
    return SourceModulation(*(np.array(rows[k]) for k in ("alpha", "beta", "in", "out"))) if kept else None


def resample_table(table_in: np.ndarray, table_out: np.ndarray, points: int = TABLE_POINTS):
    """A quantile table (increasing ``table_in``, at most ``points`` entries) brought to ``points``
    entries, the common length a record row needs: its own entries kept and points added along its
    segments, so the piecewise-linear map is unchanged (a jump of :func:`quantile_table` too)."""
    n = len(table_in)
    if n > points:
        raise ValueError(f"a quantile table of {n} entries does not fit {points} points")
    extra = np.linspace(0, n - 1, points - n + 2)[1:-1]
    extra[extra == np.round(extra)] += 0.25  # on a segment, not on an entry
    at = np.sort(np.concatenate([np.arange(n), extra]))
    index = np.arange(n)
    return np.interp(at, index, table_in), np.interp(at, index, table_out)


def calibrate_model(model_dir, work, res_arcmin: float, lmax: int, seeds=(300, 301, 302),
                    mock_seeds=None, preset="demo", mixing: bool | tuple = True, references=None,
                    sigma_l: float = SIGMA_L, pixel_tables=("tsz",), progress: bool = False,
                    mix_beta_bound: float = MIX_BETA_BOUND, modulation: bool | tuple = True,
                    modulation_ell_max: int | None = None, modulation_passes: int = MODULATION_PASSES,
                    source_cells: bool = True) -> tuple[Calibration, dict]:
    """Corrections for the model in ``model_dir`` from full-sky pipeline runs of ``seeds`` at the
    preset's resolution against reference skies; returns (the calibration, a report).

    ``references``: the reference skies, each (5, ny, nx) in the network channel order at 148 GHz
    (uK_CMB, kappa dimensionless; sources cut at the preset's flux cut) on the preset's full-sky
    geometry, e.g. the S10 sky from :func:`s10_reference`; any number, spectra are averaged.
    Default: fresh mock skies, ``mock_seeds`` (10000 + each seed). ``sigma_l``: the Gaussian
    smoothing in ell of the 1-D transfer functions and of the spectra behind the mixing.
    ``pixel_tables``: smooth foregrounds whose corrected pixel values are finally mapped onto the
    reference's at equal quantiles (:func:`pixel_table`). ``mix_beta_bound``: the mixing's bound on
    beta (:func:`kappa_mixing`), also the source modulation's. ``modulation``: the components given a
    source modulation (:func:`fit_source_modulation`): cib, radio and, after its pixel table, the
    decrement -tSZ (True: all three, or the first two without a tSZ pixel table; False: none),
    acting up to ``modulation_ell_max`` (default lmax), fitted in ``modulation_passes`` passes.
    ``source_cells``: the source tables (and the modulation's) are fitted to, and applied to, fluxes
    gathered into one pixel per tile pixel (:func:`mmdl.sky.sources.gather_cells`), in the network's
    maps and the reference's alike, so that one table serves every declination, and the tSZ
    modulation's tables are of a surface brightness (per steradian); the cells are shared back
    among their pixels last, as the reference's pixels hold flux (:func:`mmdl.sky.sources.fit_cell_splits`),
    so that the counts per CAR pixel follow the reference's at every declination. False: both per
    CAR pixel, as before session 9, which thins the sources and the decrement toward the poles.

    kappa: 2-D and 1-D transfer functions. ksz, tsz: the 2-D transfer function, then the bounded
    kappa mixing in place of the 1-D one for the components ``mixing`` names (True: both, False:
    neither), then the pixel table. cib, radio: the
    quantile tables, fitted to the network's collapsed peaks where the network has at least as
    many peaks as the reference has occupied pixels (else to its pixels); negative network fluxes
    count as zero. Without ``mixing`` ksz and tsz get 1-D transfer functions, as in the paper.
    The report gives, per component, the fitted gains, their bounds, the grid-axis power and
    ``power_over_reference``, what the corrections leave of the spectrum on these skies
    (:func:`power_over_reference`; for cib and radio as the modulation leaves them, before the
    cell splits). The calibration records the preset's ``tile_extraction``; runs with another
    one are refused."""
    shape, wcs = fullsky_geometry(res_arcmin)
    geom = MapGeometry.car(shape, wcs)
    area = row_pixel_area(shape, wcs)[:, None]
    mixed = SMOOTH_FOREGROUNDS if mixing is True else tuple(mixing or ())
    modulated = ((*SOURCE_MAPS, *(c for c in ("tsz",) if c in pixel_tables)) if modulation is True
                 else tuple(modulation or ()))
    if modulated and modulation_passes < 1:
        raise ValueError(f"a source modulation needs at least one pass; got {modulation_passes}")
    if set(pixel_tables) - set(SMOOTH_FOREGROUNDS) or set(mixed) - set(SMOOTH_FOREGROUNDS):
        raise ValueError(f"pixel tables and the mixing are for ksz and tsz (kappa is the networks' input); "
                         f"got pixel_tables={list(pixel_tables)}, mixing={list(mixed)}")
    if set(modulated) - {*SOURCE_MAPS, "tsz"} or ("tsz" in modulated and "tsz" not in pixel_tables):
        raise ValueError(f"the source modulation is for {', '.join(SOURCE_MAPS)} and, after its pixel table, "
                         f"tsz; got modulation={list(modulated)}, pixel_tables={list(pixel_tables)}")
    spec = load_preset(preset)
    cut = spec.flux_cut_mjy
    if references is None:
        mock_seeds = mock_seeds or tuple(10_000 + s for s in seeds)
        references = [mock_sky(m, shape, wcs, lmax).network_maps(cut) for m in mock_seeds]
    refs = [np.array(r, np.float32) for r in references]  # copies: the source maps are gathered in place
    if not refs or any(r.shape != (5,) + tuple(shape) for r in refs):
        raise ValueError(f"reference skies must be (5, {shape[0]}, {shape[1]}) at {res_arcmin}'; got "
                         f"{[r.shape for r in refs]}")
    model = load_model(str(model_dir), calibration=False)  # the raw networks; any old calibration is replaced
    nets = []
    for seed in seeds:
        real = Realization(seed, preset=preset, root=work, model=model)
        nets.append(real.raw_maps(progress=progress))
    tf2d, tf1d, pix, src, mixes, mods, splits, report = {}, {}, {}, {}, {}, {}, {}, {}
    ik = NETWORK_CHANNELS.index("kappa")
    report["kappa"] = {}
    fit = fit_smooth_transfer([n[ik] for n in nets], [r[ik] for r in refs], wcs, lmax, sigma_l,
                              report=report["kappa"])
    tf1d["kappa"] = fit["tf1d"]
    if report["kappa"]["tf2d"]["kept"]:
        tf2d["kappa"] = (fit["py"], fit["px"])
    report["kappa"]["median_tf1d_l50+"] = float(np.median(fit["tf1d"][50:]))
    kappa = [apply_transfer_1d(apply_transfer_2d(n[ik], fit["py"], fit["px"]), geom.shape, geom.wcs,
                               fit["tf1d"], lmax) for n in nets]
    k_net = [car_alm(k, geom.shape, geom.wcs, lmax) for k in kappa]
    k_ref = [car_alm(r[ik], geom.shape, geom.wcs, lmax) for r in refs]
    report["kappa"]["power_over_reference"] = power_over_reference(k_net, k_ref)
    ref_alms = {}  # {component: the reference skies' alm}, for the mixing and the report alike

    def ref_alm(c):
        if c not in ref_alms:
            ref_alms[c] = [car_alm(r[NETWORK_CHANNELS.index(c)], geom.shape, geom.wcs, lmax) for r in refs]
        return ref_alms[c]

    def mix(c, corrected):
        x_net = [car_alm(m, geom.shape, geom.wcs, lmax) for m in corrected]
        x_ref = ref_alm(c)
        cl_net, cl_ref = pair_spectra(k_net, x_net), pair_spectra(k_ref, x_ref)
        free = kappa_mixing(cl_net, cl_ref, sigma_l)
        alpha, beta = kappa_mixing(cl_net, cl_ref, sigma_l, beta_bound=mix_beta_bound)
        mixes[c] = (alpha, beta)
        report[c]["mix"] = {"fitted_beta_range": [float(free[1].min()), float(free[1].max())],
                            "fitted_abs_alpha_max": float(np.abs(free[0]).max()),
                            "beta_bound": [0.0, mix_beta_bound],
                            "abs_alpha_max": float(np.abs(alpha).max()),
                            "clipped_fraction": float(np.mean((free[1] > mix_beta_bound) | (free[1] < 0))),
                            "median_beta_l50+": float(np.median(beta[50:])),
                            "median_alpha_l50+": float(np.median(alpha[50:]))}
        return [apply_kappa_mixing(m, k, geom.shape, geom.wcs, alpha, beta, lmax)
                for m, k in zip(corrected, k_net, strict=True)]

    for c in SMOOTH_FOREGROUNDS:
        i = NETWORK_CHANNELS.index(c)
        maps = [n[i] for n in nets]
        report[c] = {}
        if c in mixed:
            py, px = fit_transfer_2d(maps, [r[i] for r in refs], report=report[c])
            if report[c]["tf2d"]["kept"]:
                tf2d[c] = (py, px)
                maps = [apply_transfer_2d(m, py, px) for m in maps]
            maps = mix(c, maps)
        else:
            fit = fit_smooth_transfer(maps, [r[i] for r in refs], wcs, lmax, sigma_l, report=report[c])
            tf1d[c] = fit["tf1d"]
            if report[c]["tf2d"]["kept"]:
                tf2d[c] = (fit["py"], fit["px"])
            report[c]["median_tf1d_l50+"] = float(np.median(fit["tf1d"][50:]))
            maps = [apply_transfer_1d(apply_transfer_2d(m, fit["py"], fit["px"]), geom.shape, geom.wcs,
                                      fit["tf1d"], lmax) for m in maps]
        if c in pixel_tables:  # the values end on the reference's (a tSZ decrement stays one)
            pix[c] = pixel_table(np.concatenate([np.ravel(m) for m in maps]),
                                 np.concatenate([r[i].ravel() for r in refs]))
        if c not in modulated:  # a modulated field's is the modulation's (its final maps)
            final = [apply_pixel_table(m, *pix[c]) for m in maps] if c in pix else maps
            report[c]["power_over_reference"] = power_over_reference(
                [car_alm(m, shape, wcs, lmax) for m in final], ref_alm(c))
        if c in modulated:  # last, on the decrement -tSZ as a positive field; no flux cut
            maps = [-apply_pixel_table(m, *pix[c]) for m in maps]
            unit = table_area(c, shape, wcs, "steradian" if source_cells else "pixel")
            fitted = fit_source_modulation(maps, [-r[i] for r in refs], k_net, k_ref, shape, wcs, lmax,
                                           unit, np.inf, sigma_l, mix_beta_bound,
                                           ell_max=modulation_ell_max, passes=modulation_passes,
                                           guard=True, report=report[c])
            if fitted is not None:
                mods[c] = fitted
    stretch = real.tiling.stretch
    for c in SOURCE_MAPS:
        i = NETWORK_CHANNELS.index(c)
        net = [np.maximum(uk_to_mjy(n[i], REFERENCE_FREQUENCY_GHZ, area), 0.0) for n in nets]
        ref = [uk_to_mjy(r[i], REFERENCE_FREQUENCY_GHZ, area) for r in refs]
        widths = None
        if source_cells:  # both skies as one flux per tile pixel (the reference's total is kept)
            splits[c] = CellSplit(*fit_cell_splits(ref, stretch))  # shared back last, as the reference does
            net = [gather_cells(m, stretch) for m in net]
            ref = [gather_cells(m, stretch) for m in ref]
            widths = cell_half_widths(stretch)
            for r, m in zip(refs, ref, strict=True):
                r[i] = mjy_to_uk(m, REFERENCE_FREQUENCY_GHZ, area)
        peaks = [collapse_peaks(m, half_widths=widths) for m in net]
        ref_occupied = float(np.mean([np.mean(m > 0) for m in ref]))
        net_peaks = float(np.mean([np.mean(m > 0) for m in peaks]))
        collapse = net_peaks >= ref_occupied
        src[c] = SourceTable(*source_table(peaks if collapse else net, ref), peaks=bool(collapse))
        report[c] = {"net_nonzero_fraction": float(np.mean([np.mean(m > 0) for m in net])),
                     "net_peak_fraction": net_peaks, "ref_nonzero_fraction": ref_occupied,
                     "collapse_peaks": bool(collapse),
                     "net_p99_mjy": float(np.quantile(net[0], 0.99)),
                     "ref_p99_mjy": float(np.quantile(ref[0], 0.99))}
        if c in splits:
            sizes = np.flatnonzero(np.isfinite(splits[c].flux[:, 0])) + 2
            span = [int(sizes.min()), int(sizes.max())] if sizes.size else []
            report[c]["cell_split"] = {"quantile_levels": int(splits[c].levels.size), "cell_sizes": span}
        if c in modulated:
            table = src[c]
            tabled = [mjy_to_uk(map_fluxes(p if collapse else n, table.flux_in, table.flux_out),
                                REFERENCE_FREQUENCY_GHZ, area) for p, n in zip(peaks, net, strict=True)]
            # cells split into pixels afterwards are cut per pixel there, as the reference's pixels were
            fitted = fit_source_modulation(tabled, [r[i] for r in refs], k_net, k_ref, shape, wcs, lmax,
                                           lambda a, b: area[a:b], np.inf if c in splits else cut, sigma_l,
                                           mix_beta_bound,
                                           ell_max=modulation_ell_max, passes=modulation_passes,
                                           report=report[c])
            if fitted is not None:
                mods[c] = fitted
    # the tiling's losses they undo are this mode's
    cal = Calibration(transfer_2d=tf2d, transfer_1d=tf1d, pixel_tables=pix, source_tables=src, mixing=mixes,
                      modulation=mods, cell_splits=splits, tile_extraction=spec.tile_extraction,
                      source_cells=bool(source_cells and src),
                      tsz_table_area="steradian" if source_cells and "tsz" in mods else "pixel")
    return cal, report


def s10_reference(directory, res_arcmin: float, lmax: int, flux_cut_mjy: float = 7.0) -> np.ndarray:
    """The S10 sky of an S10-layout directory (:mod:`mmdl.s10_layout`) as a calibration reference:
    (5, ny, nx) float32 on the full-sky CAR geometry at ``res_arcmin``, unrotated, band-limited at
    ``lmax`` for the smooth fields, sources binned into their pixels and cut at ``flux_cut_mjy``."""
    shape, wcs = fullsky_geometry(res_arcmin)
    return rotated_sky(S10Inputs.open(directory), 0.0, 0.0, shape, wcs, lmax, flux_cut_mjy=flux_cut_mjy)
