"""Plate-carree (CAR) geometries: full sky (pixell ``fejer1`` variant), patches, and map checks."""

from __future__ import annotations

import numpy as np
from pixell import enmap, utils


def fullsky_geometry(res_arcmin: float = 0.5):
    """(shape, wcs) of the full-sky CAR geometry at ``res_arcmin`` [arcmin], pixell ``fejer1`` variant.

    Pixel centres are offset half a pixel from both poles; 0.5 arcmin gives (21600, 43200).
    """
    if not res_arcmin > 0:
        raise ValueError(f"resolution must be positive [arcmin]; got {res_arcmin!r}")
    n = 180 * 60 / res_arcmin
    if abs(n - round(n)) > 1e-6:
        raise ValueError(f"180 degrees must be a whole number of {res_arcmin}' pixels")
    shape, wcs = enmap.fullsky_geometry(res=res_arcmin * utils.arcmin, variant="fejer1")
    return tuple(int(s) for s in shape[-2:]), wcs


def patch_geometry(box_deg, res_arcmin: float = 0.5):
    """(shape, wcs) of the CAR patch ``box_deg`` = [[dec0, ra0], [dec1, ra1]] [degrees] on the full-sky grid.

    The patch pixels coincide with pixels of :func:`fullsky_geometry` at the same resolution.
    """
    box = np.asarray(box_deg, dtype=float)
    if box.shape != (2, 2):
        raise ValueError(f"box must be [[dec0, ra0], [dec1, ra1]] in degrees; got shape {box.shape}")
    if np.any(np.abs(box[:, 0]) > 90):
        raise ValueError(f"declinations must lie in [-90, 90] degrees; got {box[:, 0].tolist()}")
    shape, wcs = fullsky_geometry(res_arcmin)
    pshape, pwcs = enmap.subgeo(shape, wcs, box=box * utils.degree)
    return tuple(int(s) for s in pshape[-2:]), pwcs


def is_fullsky(shape, wcs) -> bool:
    """True if the geometry wraps the whole 360 degrees of right ascension."""
    return bool(abs(shape[-1] * abs(wcs.wcs.cdelt[0]) - 360.0) < 1e-6)


def row_dec(shape, wcs, rows=None) -> np.ndarray:
    """Declination [rad] of the pixel centres of CAR rows ``rows`` (default: all rows)."""
    rows = np.arange(shape[-2]) if rows is None else np.asarray(rows)
    return enmap.pix2sky(tuple(shape[-2:]), wcs, [rows, np.zeros(len(rows))])[0]


def col_ra(shape, wcs) -> np.ndarray:
    """Right ascension [rad] of the pixel centres of every CAR column (pixell's full sky: decreasing)."""
    nx = shape[-1]
    return enmap.pix2sky(tuple(shape[-2:]), wcs, [np.zeros(nx), np.arange(nx)])[1]


def row_pixel_area(shape, wcs, rows=None) -> np.ndarray:
    """Solid angle [sr] of one pixel in each CAR row ``rows`` (default: all):
    |dRA| (sin dec_hi - sin dec_lo)."""
    dec = row_dec(shape, wcs, rows)
    dra, ddec = np.radians(abs(wcs.wcs.cdelt[0])), np.radians(abs(wcs.wcs.cdelt[1]))
    hi, lo = np.minimum(dec + ddec / 2, np.pi / 2), np.maximum(dec - ddec / 2, -np.pi / 2)
    return dra * (np.sin(hi) - np.sin(lo))


def row_stretch(shape, wcs, cap: float | None = None) -> np.ndarray:
    """Per CAR row, the x-step [pixels] between samples of a square-pixel tile: |dDec| / (|dRA| cos dec).

    Equals 1/cos(dec) for the full-sky grid. ``cap`` bounds it (near the poles a tile row would
    otherwise wrap the ring many times).
    """
    cosdec = np.maximum(np.cos(row_dec(shape, wcs)), 1e-12)
    s = abs(wcs.wcs.cdelt[1]) / (abs(wcs.wcs.cdelt[0]) * cosdec)
    return np.minimum(s, cap) if cap is not None else s


def check_map(m, shape, name: str = "map") -> np.ndarray:
    """Return ``m`` as an array after checking its last two axes equal ``shape`` and it is all finite."""
    m = np.asarray(m)
    if m.ndim < 2 or tuple(m.shape[-2:]) != tuple(shape[-2:]):
        raise ValueError(f"{name} has shape {m.shape}, "
                         f"but its geometry needs (..., {shape[-2]}, {shape[-1]})")
    if not np.isfinite(m).all():
        bad = int(np.size(m) - np.count_nonzero(np.isfinite(m)))
        raise ValueError(f"{name} holds {bad} NaN or infinite pixel(s)")
    return m
