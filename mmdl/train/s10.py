"""The Sehgal et al. 2010 (S10) input pipeline: an S10-layout directory (:mod:`mmdl.s10_layout`)
-> rotated CAR skies.

What the paper (and its code) did, done here per rotation and per component:

- tsz and CIB fluxes are rescaled by 0.75 (the S10 convention); maps are converted Jy/sr -> uK_CMB
  (both on reading, :class:`mmdl.s10_layout.S10Inputs`);
- kappa, ksz, tsz at 148 GHz: HEALPix -> alm (lmax 10000 at 0.5') -> rotated (the three at once,
  ``ducc0.sht.rotate_alm``) -> CAR rows;
- sources: catalogue positions rotated by the same Euler angles and summed into the nearest CAR
  pixel (no harmonic step, so no ringing), then the per-pixel 7 mJy cut at 148 GHz;
- 25 rotations: psi in {0, 15, ..., 75} deg x theta in {0, 20, ..., 80} deg, dropping (psi != 0,
  theta = 0), each the active rotation R = Rz(0) Ry(theta) Rz(psi) of ``healpy.rotate_alm``
  (``ducc0.sht.rotate_alm`` takes the same Euler angles in the same sense, ~10x faster).

The S10 catalogues hold one octant, copied to the 8 octants on reading
(:func:`mmdl.s10_layout.replicate_octants`). The mock sky (``mmdl.mock.write_s10``) is full-sky.
"""

from __future__ import annotations

import ducc0
import numpy as np
from pixell import curvedsky, enmap

from mmdl.geometry import row_pixel_area
from mmdl.products import NETWORK_CHANNELS, SMOOTH_FIELDS, SOURCE_MAPS
from mmdl.sky import mjy_to_uk
from mmdl.sky.sources import FLUX_CUT_MJY, bin_sources


def rotations() -> list[tuple[int, int]]:
    """The 25 (psi, theta) Euler-angle pairs [deg] of the training skies."""
    return [(psi, theta) for psi in range(0, 90, 15) for theta in range(0, 100, 20)
            if not (psi != 0 and theta == 0)]


# ----------------------------------------------------------------------------- rotations

def rotation_matrix(psi_deg: float, theta_deg: float, phi_deg: float = 0.0) -> np.ndarray:
    """The active rotation Rz(phi) Ry(theta) Rz(psi) that ``healpy.rotate_alm(alm, psi, theta, phi)``
    applies to a map (a feature at unit vector v moves to R v)."""
    def rz(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])

    def ry(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])

    psi, theta, phi = np.radians([psi_deg, theta_deg, phi_deg])
    return rz(phi) @ ry(theta) @ rz(psi)


def rotate_positions(ra_deg, dec_deg, psi_deg: float, theta_deg: float):
    """Positions [deg] moved by :func:`rotation_matrix`; returns (ra in [0, 360), dec)."""
    ra, dec = np.radians(ra_deg), np.radians(dec_deg)
    v = np.array([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)])
    x, y, z = rotation_matrix(psi_deg, theta_deg) @ v
    return np.mod(np.degrees(np.arctan2(y, x)), 360.0), np.degrees(np.arcsin(np.clip(z, -1, 1)))


def rotate_alm(alm: np.ndarray, psi_deg: float, theta_deg: float, nthreads: int = 0) -> np.ndarray:
    """A rotated copy of ``alm`` (healpy/pixell order; one set (nalm,) or a stack (ncomp, nalm) of the
    same lmax, all turned alike), as :func:`rotation_matrix` says.

    ``ducc0.sht.rotate_alm`` with the Euler angles of ``healpy.rotate_alm(alm, psi, theta, 0)``; a
    stack shares the Wigner work, so three components cost about one. ``nthreads`` 0: all cores.
    """
    out = np.array(alm, dtype=np.complex128, copy=True)
    lmax = curvedsky.nalm2lmax(out.shape[-1]) if out.ndim in (1, 2) else -1
    if lmax < 0 or (lmax + 1) * (lmax + 2) // 2 != out.shape[-1]:
        raise ValueError(f"alm must be (nalm,) or (ncomp, nalm) with nalm = (lmax+1)(lmax+2)/2; "
                         f"got shape {out.shape}")
    if psi_deg or theta_deg:
        ducc0.sht.rotate_alm(out, lmax, np.radians(psi_deg), np.radians(theta_deg), 0.0, nthreads, out=out)
    return out


# ----------------------------------------------------------------------------- CAR skies

def place_sources(ra_deg, dec_deg, flux_mjy, shape, wcs, flux_cut_mjy: float | None = FLUX_CUT_MJY
                  ) -> np.ndarray:
    """Sources summed into their nearest CAR pixel, pixels above ``flux_cut_mjy`` zeroed, in uK_CMB
    at 148 GHz (ny, nx) float32."""
    mjy = bin_sources(ra_deg, dec_deg, flux_mjy, shape, wcs)
    if flux_cut_mjy is not None:
        mjy[mjy > flux_cut_mjy] = 0.0
    return mjy_to_uk(mjy, 148, row_pixel_area(shape, wcs)[:, None]).astype(np.float32)


def synthesize_rows(alm: np.ndarray, shape, wcs) -> np.ndarray:
    """alm -> CAR map on ``shape, wcs`` (full sky or a band of rows) float32."""
    return np.asarray(curvedsky.alm2map(alm, enmap.zeros(shape, wcs, np.float32)))


def rotated_sky(inputs, psi: float, theta: float, shape, wcs, lmax: int, alms: dict | None = None,
                flux_cut_mjy: float | None = FLUX_CUT_MJY) -> np.ndarray:
    """The 5-channel training sky [kappa, ksz, tsz, cib, radio] at 148 GHz (uK_CMB; kappa
    dimensionless) for one rotation, on ``shape, wcs`` (e.g. the |dec| < 10 deg band).

    ``inputs`` is an :class:`mmdl.s10_layout.S10Inputs` (or anything with its ``alm`` and
    ``sources``); ``alms`` caches the unrotated alm per component across rotations. The smooth
    components rotate together (:func:`rotate_alm` on their stack), so besides the cache their three
    rotated alm are in memory (2.4 GB at lmax 10000; for a mock, also its repainted tSZ and kSZ).
    A mock sky (:class:`mmdl.mock.MockSky`, which has ``paint_haloes``) rotates only the
    band-limited parts of its smooth maps in harmonic space and repaints its haloes at their rotated
    positions in pixel space, as sources are placed, so that its tSZ stays a decrement (no
    band-limited ringing)."""
    alms = {} if alms is None else alms
    out = np.empty((len(NETWORK_CHANNELS),) + tuple(shape[-2:]), np.float32)
    painted = {}
    if hasattr(inputs, "paint_haloes"):
        ra, dec = rotate_positions(inputs.haloes["ra"], inputs.haloes["dec"], psi, theta)
        painted = inputs.paint_haloes(ra, dec, shape, wcs)
    for comp in SMOOTH_FIELDS:
        if comp not in alms:
            alms[comp] = inputs.harmonic_alm(comp, lmax) if painted else inputs.alm(comp, lmax)
    harmonic = [comp for comp in SMOOTH_FIELDS if alms[comp] is not None]
    rotated = rotate_alm([alms[comp] for comp in harmonic], psi, theta) if harmonic else []
    for comp in SMOOTH_FIELDS:
        m = np.zeros(tuple(shape[-2:]), np.float32)
        if comp in harmonic:
            m += synthesize_rows(rotated[harmonic.index(comp)], shape, wcs)
        if comp in painted:
            m += painted[comp]
        out[NETWORK_CHANNELS.index(comp)] = m
    del rotated
    for comp in SOURCE_MAPS:
        ra, dec, s148 = inputs.sources(comp)
        ra, dec = rotate_positions(ra, dec, psi, theta)
        out[NETWORK_CHANNELS.index(comp)] = place_sources(ra, dec, s148, shape, wcs, flux_cut_mjy)
    return out
