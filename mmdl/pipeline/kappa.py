"""The input kappa: a Gaussian draw from C_L^kk, or a user map (CAR or HEALPix, array or FITS)."""

from __future__ import annotations

from pathlib import Path

import healpy as hp
import numpy as np
from astropy.io import fits
from pixell import curvedsky, enmap

from mmdl.geometry import check_map
from mmdl.pipeline.seeds import rng_for
from mmdl.sky.spectra import cmb_spectra, kappa_spectrum, white_alm


def write_kappa(real, opts=None) -> None:
    """The stage: the input kappa of ``real`` (its user map, else a Gaussian draw) -> the work
    directory's ``kappa.npy``, a memory map of which band tasks read only their rows. The preset's
    CMB spectra are read here too, so that a file short of lmax_cmb fails before the networks run."""
    p = real.preset
    cmb_spectra(p.cmb_spectra, p.lmax_cmb)
    out = np.lib.format.open_memmap(real.workdir.kappa_path, mode="w+", dtype=np.float32, shape=real.shape)
    if real.kappa_input is not None:
        out[:] = real.kappa_input
    else:
        cl = kappa_spectrum(p.kappa_spectrum, p.lmax)
        gaussian_kappa(real.seed, real.shape, real.wcs, p.lmax, out=out, cl=cl)
    out.flush()


def gaussian_kappa(seed: int, shape, wcs, lmax: int, out=None, cl=None) -> np.ndarray:
    """Gaussian kappa (ny, nx) float32 on a CAR geometry from ``cl`` (C_L^kk on L = 0..lmax; default
    the shipped "mmdl" spectrum), band-limited at lmax; synthesised into ``out`` (e.g. a memory map)
    when given."""
    cl = kappa_spectrum("mmdl", lmax) if cl is None else np.asarray(cl)[: lmax + 1]
    alm = curvedsky.almxfl(white_alm(rng_for(seed, "kappa"), lmax), np.sqrt(cl))
    target = enmap.zeros(shape, wcs, dtype=np.float32) if out is None else enmap.ndmap(out, wcs)
    return np.asarray(curvedsky.alm2map(alm.astype(np.complex64), target))


def read_kappa(source, shape, wcs, lmax: int) -> np.ndarray:
    """A user kappa on the preset's CAR geometry: a CAR map (array or FITS, same geometry) or a
    HEALPix map (array or FITS, any nside; reprojected through alm at ``lmax``). Refuses NaN/inf
    and mismatched shapes before any work."""
    if isinstance(source, str | Path):
        path = Path(source)
        if not path.is_file():
            raise FileNotFoundError(f"kappa file not found: {path}")
        with fits.open(path) as hdul:
            healpix = any(h.header.get("PIXTYPE") == "HEALPIX" for h in hdul)
        if healpix:
            data = hp.read_map(str(path), nest=False, dtype=np.float64)
        else:
            data = np.asarray(enmap.read_map(str(path)), dtype=np.float64)
    else:
        data = np.asarray(source, dtype=np.float64)
    if data.ndim == 1:
        npix = data.size
        nside = hp.npix2nside(npix) if hp.isnpixok(npix) else None
        if nside is None:
            raise ValueError(f"a 1-D kappa must be a full HEALPix map; {npix} pixels is not 12 nside^2")
        if not np.isfinite(data).all():
            raise ValueError("kappa map holds NaN or infinite values")
        alm = hp.map2alm(data, lmax=min(lmax, 3 * nside - 1), iter=3)
        return np.asarray(curvedsky.alm2map(alm, enmap.zeros(shape, wcs, dtype=np.float32)))
    return check_map(data, shape, name="kappa map").astype(np.float32)
