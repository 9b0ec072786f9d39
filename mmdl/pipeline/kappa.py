"""The input kappa: a Gaussian draw from C_L^kk, or a user map (CAR or HEALPix, array or FITS),
checked against the preset's grid."""

from __future__ import annotations

from pathlib import Path

import healpy as hp
import numpy as np
from astropy.io import fits
from pixell import curvedsky, enmap, wcsutils

from mmdl.geometry import check_map
from mmdl.geometry.harmonics import car_row_synthesis
from mmdl.pipeline.seeds import rng_for
from mmdl.sky.spectra import cmb_spectra, kappa_spectrum, white_alm


def write_kappa(real, opts=None) -> None:
    """The stage: the input kappa of ``real`` (its user map, else a Gaussian draw) -> the work's
    kappa (in a work directory ``kappa.npy``, a memory map of which band tasks read only their
    rows). The preset's CMB spectra are read here too, so that a file short of lmax_cmb fails
    before the networks run."""
    p = real.preset
    cmb_spectra(p.cmb_spectra, p.lmax_cmb)

    def fill(out):
        if real.kappa_input is not None:
            out[:] = real.kappa_input
        else:
            cl = kappa_spectrum(p.kappa_spectrum, p.lmax)
            gaussian_kappa(real.seed, real.shape, real.wcs, p.lmax, out=out, cl=cl)

    real.workdir.new_kappa(real.shape, fill)


KAPPA_BAND_ROWS = 2160
"""Map rows written at a time of the Gaussian kappa: pixell's whole-map call held 10.2-10.6 GB at
0.5' (copies of the 3.7 GB map); band by band from the rows' Legendre coefficients
(:func:`mmdl.geometry.harmonics.car_row_synthesis`) it holds those (1.7 GB) and one band."""


def gaussian_kappa(seed: int, shape, wcs, lmax: int, out=None, cl=None) -> np.ndarray:
    """Gaussian kappa (ny, nx) float32 on a CAR geometry from ``cl`` (C_L^kk on L = 0..lmax; default
    the shipped "mmdl" spectrum), band-limited at lmax; synthesised into ``out`` (e.g. a memory map)
    when given, ``KAPPA_BAND_ROWS`` rows at a time."""
    cl = kappa_spectrum("mmdl", lmax) if cl is None else np.asarray(cl)[: lmax + 1]
    alm = curvedsky.almxfl(white_alm(rng_for(seed, "kappa"), lmax), np.sqrt(cl)).astype(np.complex64)
    target = np.zeros(shape, np.float32) if out is None else out
    synthesize = car_row_synthesis(alm[None], lmax, shape, wcs)
    for y0 in range(0, shape[0], KAPPA_BAND_ROWS):
        y1 = min(y0 + KAPPA_BAND_ROWS, shape[0])
        target[y0:y1] = synthesize(y0, y1)[0]
    return np.asarray(target)


FITS_START = b"SIMPLE  ="  # the first card of every FITS file
EQUATORIAL = (None, "C", "Q")  # HEALPix COORDSYS of an equatorial map (absent: assumed equatorial)


def read_kappa(source, shape, wcs, lmax: int) -> np.ndarray:
    """A user kappa (dimensionless) on the preset's CAR geometry (``shape``, ``wcs``), float32.

    Accepted: a FITS file holding a CAR map on the preset's grid (pixell ``enmap.write_map`` of a
    map on ``mmdl.geometry.fullsky_geometry(res_arcmin)``; its WCS is compared with the preset's)
    or a full-sky equatorial HEALPix map (healpy ``write_map``, RING or NEST, any nside;
    reprojected through alm at ``lmax``); or an array: (ny, nx), taken to be on the preset's grid
    (a pixell ``ndmap``'s own WCS is compared), or 1-D HEALPix in RING order. Anything else (a
    ``.npy`` file, another grid, flipped, shifted or Galactic; NaN, inf, unseen pixels) is refused
    before any work, saying what is wrong."""
    if isinstance(source, str | Path):
        data, map_wcs = _read_kappa_file(Path(source))
    else:
        data, map_wcs = np.asarray(source, dtype=np.float64), getattr(source, "wcs", None)
    if data.ndim == 1:
        npix = data.size
        if not hp.isnpixok(npix):
            raise ValueError(f"a 1-D kappa must be a full HEALPix map; {npix} pixels is not 12 nside^2")
        if not np.isfinite(data).all():
            raise ValueError("kappa map holds NaN or infinite values")
        if (data == hp.UNSEEN).any():
            raise ValueError(f"the HEALPix kappa has {int((data == hp.UNSEEN).sum())} unseen pixels; "
                             "a full-sky map is needed")
        alm = hp.map2alm(data, lmax=min(lmax, 3 * hp.npix2nside(npix) - 1), iter=3)
        return np.asarray(curvedsky.alm2map(alm, enmap.zeros(shape, wcs, dtype=np.float32)))
    while data.ndim > 2 and data.shape[0] == 1:  # (1, ny, nx) as FITS cubes often are
        data = data[0]
    if data.ndim != 2:
        raise ValueError(f"kappa map has shape {data.shape}; one (ny, nx) map is needed")
    check_map(data, shape, name="kappa map")
    if map_wcs is not None:
        check_car_geometry(map_wcs, shape, wcs, "kappa map")
    return data.astype(np.float32)


def _read_kappa_file(path: Path) -> tuple[np.ndarray, object]:
    """(map, its WCS or None for HEALPix) from a FITS file; other files are refused."""
    if not path.is_file():
        raise FileNotFoundError(f"kappa file not found: {path}")
    with open(path, "rb") as fh:
        head = fh.read(len(FITS_START))
    if head != FITS_START:
        npy = head.startswith(b"\x93NUMPY")
        kind = "a NumPy .npy array, which carries no geometry" if npy else "not FITS"
        raise ValueError(f"kappa file {path} is {kind}. A kappa file is FITS: a CAR map on the preset's grid "
                         "(pixell enmap.write_map of a map on mmdl.geometry.fullsky_geometry(res_arcmin)) "
                         "or a full-sky HEALPix map (healpy.write_map)")
    with fits.open(path) as hdul:
        healpix = [h.header for h in hdul if h.header.get("PIXTYPE") == "HEALPIX"]
    if not healpix:
        m = enmap.read_map(str(path))
        return np.asarray(m, dtype=np.float64), m.wcs
    coordsys = healpix[0].get("COORDSYS")
    if coordsys not in EQUATORIAL:
        raise ValueError(f"kappa file {path} is a HEALPix map in COORDSYS {coordsys!r}; the pipeline's "
                         "maps are equatorial (C): rotate it first (healpy.Rotator(coord=[...,'C'])"
                         ".rotate_map_alms)")
    return hp.read_map(str(path), nest=False, dtype=np.float64), None


def check_car_geometry(map_wcs, shape, wcs, name: str = "map") -> None:
    """Refuse (``ValueError`` saying what differs) a CAR map whose WCS puts its pixels anywhere but
    on the (``shape``, ``wcs``) grid: a compatible pixelization (pixell ``wcsutils.is_compatible``:
    same projection, frame and pixel size and direction) whose pixel (0, 0) is the grid's."""
    if wcsutils.is_compatible(map_wcs, wcs):
        dy, dx = enmap.sky2pix(shape, wcs, enmap.pix2sky(shape, map_wcs, [0.0, 0.0]))
        turn = 360.0 / abs(wcs.wcs.cdelt[0])  # pixels per 360 deg of RA: a whole turn is no shift
        dx = (dx + turn / 2) % turn - turn / 2
        if abs(dy) < 1e-6 and abs(dx) < 1e-6:
            return
        what = [f"its pixels are shifted by {round(dy, 4) + 0:g} (dec) and {round(dx, 4) + 0:g} (RA) pixels"]
    else:
        cards = (("CTYPE", list(map_wcs.wcs.ctype), list(wcs.wcs.ctype)),
                 ("CDELT", list(map_wcs.wcs.cdelt), list(wcs.wcs.cdelt)),
                 ("CRVAL", list(map_wcs.wcs.crval), list(wcs.wcs.crval)),
                 ("CRPIX", list(map_wcs.wcs.crpix), list(wcs.wcs.crpix)))
        what = [f"{key} {_fmt(got)} where the preset has {_fmt(want)}" for key, got, want in cards
                if (got != want if key == "CTYPE" else not np.allclose(got, want, rtol=1e-9, atol=0))]
        flipped = [axis for axis, a, b in zip(("RA", "dec"), map_wcs.wcs.cdelt, wcs.wcs.cdelt) if a * b < 0]
        if flipped:
            what.append(f"flipped in {' and '.join(flipped)}")
    raise ValueError(f"{name} is not on the preset's grid ({wcsutils.describe(wcs)}): {'; '.join(what)}. "
                     "Give it on the preset's equatorial CAR grid (mmdl.geometry.fullsky_geometry)")


def _fmt(values) -> str:
    return "[" + ", ".join(v if isinstance(v, str) else f"{v:.6g}" for v in values) + "]"
