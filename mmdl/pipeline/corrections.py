"""Post-network corrections: transfer functions (kappa, ksz, tsz) and point-source recalibration.

Transfer functions come from the model's calibration (``mmdl.pipeline.model``): a separable 2-D
Fourier filter outer(py, px) and a 1-D harmonic filter on C_ell scale (applied as almxfl). Each is
the identity when absent. Point sources (cib, radio) at 148 GHz are corrected in mJy per pixel
(``mmdl.sky.sources``, or the model's own quantile tables) and cut at the preset's flux cut.
"""

from __future__ import annotations

import numpy as np

from mmdl.sky import apply_flux_cut, cib_flux_correction, mjy_to_uk, radio_flux_correction, uk_to_mjy
from mmdl.sky.sources import map_fluxes

REFERENCE_GHZ = 148


def apply_transfer_2d(m: np.ndarray, py: np.ndarray, px: np.ndarray) -> np.ndarray:
    """Filter a CAR map (ny, nx) by outer(py, px) in 2-D Fourier space (numpy FFT order, symmetric)."""
    ny, nx = m.shape
    if py.shape != (ny,) or px.shape != (nx,):
        raise ValueError(f"2-D transfer function of shape ({py.size}, {px.size}) does not fit a ({ny}, {nx}) map")
    f = np.fft.rfft2(m.astype(np.float32))
    f *= (py[:, None] * px[None, : nx // 2 + 1]).astype(np.float32)
    return np.fft.irfft2(f, s=m.shape).astype(np.float32)


def apply_transfer_1d(m, geometry, fl: np.ndarray, lmax: int, out=None) -> np.ndarray:
    """Filter a full-sky CAR map (array or memmap) by the harmonic transfer function fl (ell = 0..)
    up to lmax; analysis and synthesis go band by band, writing into ``out`` (default: new array)."""
    from pixell import curvedsky

    from mmdl.convert import car_map2alm_bands, synthesize_car_rows

    lmax = min(lmax, len(fl) - 1)
    alm = car_map2alm_bands(lambda a, b: np.asarray(m[a:b])[None], geometry, lmax)
    alm = curvedsky.almxfl(alm[0], fl[: lmax + 1])[None]
    out = np.empty(m.shape, np.float32) if out is None else out
    band = 540
    for y0 in range(0, m.shape[0], band):
        y1 = min(y0 + band, m.shape[0])
        out[y0:y1] = synthesize_car_rows(alm, lmax, geometry, y0, y1)[0]
    return out


def correct_sources(cib_uk: np.ndarray, radio_uk: np.ndarray, pixel_area_sr: np.ndarray, flux_cut_mjy: float,
                    calibration: dict | None = None):
    """148 GHz source maps [uK_CMB] -> corrected and cut [uK_CMB]; ``pixel_area_sr`` broadcasts (rows, 1).

    A model calibrated by ``mmdl.train.transfer`` carries quantile tables ``src_<comp>_in/_out``
    [mJy], used instead of the paper's fixed corrections (which were fitted to the paper's networks)."""
    cal = calibration or {}
    fixed = {"cib": cib_flux_correction, "radio": radio_flux_correction}
    out = []
    for comp, m in (("cib", cib_uk), ("radio", radio_uk)):
        mjy = uk_to_mjy(m, REFERENCE_GHZ, pixel_area_sr)
        if f"src_{comp}_in" in cal:
            mjy = map_fluxes(mjy, cal[f"src_{comp}_in"], cal[f"src_{comp}_out"])
        else:
            mjy = fixed[comp](mjy)
        out.append(apply_flux_cut(mjy, flux_cut_mjy))
    cib, radio = out
    return (mjy_to_uk(cib, REFERENCE_GHZ, pixel_area_sr).astype(np.float32),
            mjy_to_uk(radio, REFERENCE_GHZ, pixel_area_sr).astype(np.float32))
