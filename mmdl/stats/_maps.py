"""What every statistic needs to know about its input: the pixelization, pixel sizes and areas.

``as_map`` accepts an ``xarray.DataArray`` from :func:`mmdl.open_product` (or a cutout of one), a
pixell ``ndmap``, a HEALPix RING array, or a plain 2-D array with ``pixel_size`` [arcmin].
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
from pixell import enmap

from mmdl.geometry import is_fullsky, row_dec, row_pixel_area
from mmdl.store import MapGeometry

try:
    import xarray as xr
except ImportError:  # pragma: no cover
    xr = None

ARCMIN = np.pi / 180 / 60


@dataclass
class SkyMap:
    """A map as numpy plus its geometry.

    kind: ``car`` (full-sky CAR), ``patch`` (flat patch: a CAR box or a plain 2-D array) or ``healpix``.
    data: (..., ny, nx) or (..., npix). wcs: CAR WCS (``car``; ``patch`` when known). nside: HEALPix.
    pixel_size: (dy, dx) [arcmin] of a patch (dx measured on the sky: RA step times cos dec).
    """

    data: np.ndarray
    kind: str
    wcs: object = None
    nside: int | None = None
    pixel_size: tuple[float, float] | None = None

    @property
    def shape(self):
        return self.data.shape[-2:] if self.kind != "healpix" else self.data.shape[-1:]

    def pixel_area(self) -> np.ndarray:
        """Solid angle [sr] of each pixel, broadcastable to ``data``: per row for CAR, a scalar otherwise."""
        if self.kind == "car":
            return row_pixel_area(self.shape, self.wcs)[:, None]
        if self.kind == "healpix":
            return np.asarray(4 * np.pi / (12 * self.nside**2))
        dy, dx = self.pixel_size
        return np.asarray(dy * dx * ARCMIN**2)

    def area_sr(self, mask=None) -> float:
        area = np.broadcast_to(self.pixel_area(), self.shape)
        return float(area.sum() if mask is None else (area * (np.asarray(mask) > 0)).sum())

    def enmap(self, data=None):
        """The data (or ``data``) as a pixell ndmap (CAR kinds with a WCS only)."""
        if self.wcs is None:
            raise ValueError("this map has no WCS")
        return enmap.ndmap(np.asarray(self.data if data is None else data), self.wcs)


def patch_pixel_size(shape, wcs) -> tuple[float, float]:
    dec = row_dec(shape, wcs)
    dy = abs(wcs.wcs.cdelt[1]) * 60
    dx = abs(wcs.wcs.cdelt[0]) * 60 * float(np.mean(np.cos(dec)))
    return dy, dx


def as_map(m, wcs=None, pixel_size=None, nside=None) -> SkyMap:
    """Wrap ``m`` with its geometry (see the module docstring). ``pixel_size`` [arcmin] is a scalar
    or (dy, dx) for a plain 2-D array; ``wcs`` a CAR WCS for a plain array; ``nside`` is inferred
    from the length of a 1-D array."""
    if isinstance(m, SkyMap):
        return m
    if xr is not None and isinstance(m, xr.DataArray):
        return _from_dataarray(m)
    data = np.asarray(m, dtype=np.float64)
    wcs = getattr(m, "wcs", None) if wcs is None else wcs
    if pixel_size is not None:
        ps = np.broadcast_to(np.asarray(pixel_size, dtype=float), (2,))
        return SkyMap(data, "patch", wcs=wcs, pixel_size=(float(ps[0]), float(ps[1])))
    if wcs is not None:
        if is_fullsky(data.shape, wcs):
            return SkyMap(data, "car", wcs=wcs)
        return SkyMap(data, "patch", wcs=wcs, pixel_size=patch_pixel_size(data.shape, wcs))
    if data.ndim >= 1:
        npix = data.shape[-1]
        ns = nside or round(np.sqrt(npix / 12))
        if 12 * ns * ns == npix and (data.ndim == 1 or nside is not None):
            return SkyMap(data, "healpix", nside=ns)
    raise ValueError("cannot tell the geometry of this map: pass an xarray product, a pixell ndmap, "
                     "a HEALPix RING array, or pixel_size= [arcmin] for a flat 2-D patch")


def _from_dataarray(da) -> SkyMap:
    geom = da.attrs.get("geometry")
    if isinstance(geom, str):  # a cutout holds its geometry as JSON text (mmdl.cutouts)
        geom = json.loads(geom)
    data = np.asarray(da.values, dtype=np.float64)
    if geom is None:
        if "dec" in da.coords and "ra" in da.coords:
            dy = abs(float(np.diff(da["dec"].values[:2])[0])) * 60
            dx = (abs(float(np.diff(da["ra"].values[:2])[0])) * 60
                  * float(np.cos(np.radians(da["dec"].values)).mean()))
            return SkyMap(data, "patch", pixel_size=(dy, dx))
        raise ValueError("the array carries no mmdl geometry attributes (open it with mmdl.open_product)")
    g = MapGeometry.from_attrs(geom)
    if g.pixelization == "healpix":
        if data.shape[-1] != g.shape[0]:
            raise ValueError("a HEALPix cutout is not a full map; statistics need the whole sphere or a "
                             "CAR patch")
        return SkyMap(data, "healpix", nside=g.nside)
    wcs = g.wcs
    if tuple(data.shape[-2:]) == tuple(g.shape):
        if is_fullsky(g.shape, wcs) and g.shape[0] * abs(wcs.wcs.cdelt[1]) > 180 - 1e-6:
            return SkyMap(data, "car", wcs=wcs)
        return SkyMap(data, "patch", wcs=wcs, pixel_size=patch_pixel_size(data.shape[-2:], wcs))
    # a cutout: rebuild its WCS from the full-sky one and the first pixel's position
    dec0, ra0 = float(da["dec"].values[0]), float(da["ra"].values[0])
    full_shape = tuple(g.shape)
    y, x = enmap.sky2pix(full_shape, wcs, np.radians([dec0, ra0]))
    sub = wcs.deepcopy()
    sub.wcs.crpix -= [round(x), round(y)]
    return SkyMap(data, "patch", wcs=sub, pixel_size=patch_pixel_size(data.shape[-2:], sub))


def default_lmax(sm: SkyMap) -> int:
    """The harmonic band limit used by default: 10000 at 0.5 arcmin scaled with resolution (1250 at 4'),
    as for conversion; for HEALPix 3 nside - 1 capped likewise."""
    if sm.kind == "healpix":
        res = np.degrees(np.sqrt(4 * np.pi / (12 * sm.nside**2))) * 60
        return int(min(3 * sm.nside - 1, 10000 * 0.5 / res))
    if sm.kind == "car":
        return round(10000 * 0.5 / (abs(sm.wcs.wcs.cdelt[1]) * 60))
    return int(np.pi / (max(sm.pixel_size) * ARCMIN))
