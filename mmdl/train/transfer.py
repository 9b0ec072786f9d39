"""Calibration of the pipeline's corrections for a trained model (paper section 3.5).

For several seeds the pipeline runs the model up to the raw stitched maps; fresh training skies
(mock) at the same resolution are the reference. Then, for kappa, ksz and tsz:

- the 2-D transfer function: the separable fit outer(py, px) of sqrt(P_ref / P_net) over the
  full-map 2-D Fourier power (averaged over realizations), which absorbs the tiling's anisotropy;
- the 1-D transfer function: sqrt(C_ref / C_net) of the 2-D-corrected maps, averaged over
  realizations and Gaussian-smoothed with sigma_l = 10;

and for cib and radio the source-count correction: the monotone map of network pixel fluxes onto
the reference's at equal quantiles (mJy at 148 GHz), applied before the flux cut. Everything is saved
as the arrays ``mmdl.pipeline.model`` reads (``calibration.npz``).
"""

from __future__ import annotations

import numpy as np

from mmdl.products import NETWORK_CHANNELS

SMOOTH = ("kappa", "ksz", "tsz")
SOURCES = ("cib", "radio")
SIGMA_L = 10.0


def separable_fit(ratio: np.ndarray, weight: np.ndarray, iterations: int = 20) -> tuple[np.ndarray, np.ndarray]:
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
    from scipy.ndimage import gaussian_filter1d

    tf = np.ones(len(cl_ref))
    ok = (cl_net > 0) & (cl_ref >= 0)
    tf[ok] = np.sqrt(cl_ref[ok] / cl_net[ok])
    tf[2:] = gaussian_filter1d(tf[2:], sigma_l, mode="nearest")
    return tf


def quantile_table(net: np.ndarray, ref: np.ndarray, n_tail: int = 160) -> tuple[np.ndarray, np.ndarray]:
    """(flux_in, flux_out) at common quantile levels of two positive pixel-flux samples (zeros
    included), strictly increasing in flux_in; levels dense in the bright tail."""
    n = min(net.size, ref.size)
    levels = np.unique(np.concatenate([np.linspace(0.0, 0.9, 46), 1 - np.geomspace(0.1, 3.0 / n, n_tail)]))
    qin = np.quantile(net, levels)
    qout = np.quantile(ref, levels)
    keep = np.r_[True, np.diff(qin) > 0] & (qin > 0)
    return qin[keep], np.maximum.accumulate(qout[keep])


def fit_smooth_transfer(nets, refs, wcs, lmax: int) -> dict:
    """2-D then 1-D transfer functions taking maps ``nets`` to the power of ``refs`` (lists of
    full-sky CAR maps (ny, nx), one per realization): {"py", "px", "tf1d"}."""
    from pixell import curvedsky, enmap

    from mmdl.pipeline.corrections import apply_transfer_2d

    p_net = sum(np.abs(np.fft.rfft2(np.asarray(m, np.float64))) ** 2 for m in nets)
    p_ref = sum(np.abs(np.fft.rfft2(np.asarray(m, np.float64))) ** 2 for m in refs)
    floor = 1e-8 * p_net.max()
    ratio = np.where(p_net > floor, np.sqrt(p_ref / np.maximum(p_net, floor)), np.nan)
    py, pxh = separable_fit(ratio, p_ref)
    px = full_px(pxh, nets[0].shape[-1])

    def cl(m):
        return curvedsky.alm2cl(curvedsky.map2alm(enmap.ndmap(np.asarray(m, np.float64), wcs), lmax=lmax))

    cl_net = sum(cl(apply_transfer_2d(np.asarray(m, np.float32), py, px)) for m in nets)
    cl_ref = sum(cl(m) for m in refs)
    return {"py": py, "px": px, "tf1d": transfer_1d(cl_ref, cl_net)}


def source_table(nets_mjy, refs_mjy) -> tuple[np.ndarray, np.ndarray]:
    """Quantile table from lists of network and reference 148 GHz pixel-flux maps [mJy]."""
    return quantile_table(np.concatenate([np.ravel(m) for m in nets_mjy]),
                          np.concatenate([np.ravel(m) for m in refs_mjy]))


def calibrate_model(model_dir, work, res_arcmin: float, lmax: int, seeds=(300, 301, 302),
                    mock_seeds=None, preset: str = "demo", progress: bool = False) -> tuple[dict, dict]:
    """Transfer functions and source tables for the model in ``model_dir`` from full-sky pipeline
    runs at the preset's resolution against mock skies. Returns (calibration arrays, a report)."""
    from mmdl.geometry import fullsky_geometry, row_pixel_area
    from mmdl.mock import mock_sky
    from mmdl.pipeline.run import Realization
    from mmdl.sky import uk_to_mjy

    shape, wcs = fullsky_geometry(res_arcmin)
    area = row_pixel_area(shape, wcs)[:, None]
    mock_seeds = mock_seeds or tuple(10_000 + s for s in seeds)
    nets, refs = [], []
    for seed, mseed in zip(seeds, mock_seeds, strict=True):
        real = Realization(seed, preset=preset, root=work, model=str(model_dir))
        real.run(stop_after="stitch", progress=progress)
        nets.append(np.stack([np.asarray(a[:]) for a in real._channels("raw")]))
        refs.append(mock_sky(mseed, shape, wcs, lmax).network_maps())
    cal, report = {}, {}
    for c in SMOOTH:
        i = NETWORK_CHANNELS.index(c)
        fit = fit_smooth_transfer([n[i] for n in nets], [r[i] for r in refs], wcs, lmax)
        cal[f"tf2d_{c}_py"], cal[f"tf2d_{c}_px"], cal[f"tf1d_{c}"] = fit["py"], fit["px"], fit["tf1d"]
        report[c] = {"median_tf1d_l50+": float(np.median(fit["tf1d"][50:])),
                     "median_tf2d_py": float(np.median(fit["py"])), "median_tf2d_px": float(np.median(fit["px"]))}
    for c in SOURCES:
        i = NETWORK_CHANNELS.index(c)
        net = [uk_to_mjy(n[i], 148, area) for n in nets]
        ref = [uk_to_mjy(r[i], 148, area) for r in refs]
        cal[f"src_{c}_in"], cal[f"src_{c}_out"] = source_table(net, ref)
        report[c] = {"net_nonzero_fraction": float(np.mean([np.mean(m > 0) for m in net])),
                     "ref_nonzero_fraction": float(np.mean([np.mean(m > 0) for m in ref])),
                     "net_p99_mjy": float(np.quantile(net[0], 0.99)), "ref_p99_mjy": float(np.quantile(ref[0], 0.99))}
    return cal, report
