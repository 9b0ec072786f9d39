"""Cutouts of lazy product arrays that read only the chunks they touch.

CAR: an RA/Dec box (RA may wrap through 0), or the box enclosing a disc. HEALPix (RING): the
pixels of a disc or of a box, by ``healpy.query_disc`` / ``query_polygon`` (inclusive).
"""

from __future__ import annotations

import healpy as hp
import numpy as np
import xarray as xr


def _car_box(da, dec0, dec1, ra0, ra1):
    dec = da["dec"].values
    rows = np.flatnonzero((dec >= min(dec0, dec1)) & (dec <= max(dec0, dec1)))
    if not len(rows):
        raise ValueError(f"the box [{dec0}, {dec1}] in dec holds no pixel centre of this map")
    ra = np.mod(da["ra"].values, 360.0)
    lo, hi = np.mod(ra0, 360.0), np.mod(ra1, 360.0)
    inside = (ra >= lo) & (ra <= hi) if lo <= hi else (ra >= lo) | (ra <= hi)
    cols = np.flatnonzero(inside)
    if not len(cols):
        raise ValueError(f"the box [{ra0}, {ra1}] in RA holds no pixel centre of this map")
    sub = da.isel(dec=slice(rows[0], rows[-1] + 1))
    # keep contiguous column runs as slices so dask reads only the chunks in them
    breaks = np.flatnonzero(np.diff(cols) != 1)
    starts = np.r_[cols[0], cols[breaks + 1]]
    stops = np.r_[cols[breaks], cols[-1]] + 1
    parts = [sub.isel(ra=slice(a, b)) for a, b in zip(starts, stops)]
    if len(parts) == 1:
        return parts[0]
    # order the pieces along increasing RA distance from ra0
    order = np.argsort([np.mod(np.mod(p["ra"].values[0], 360) - lo, 360) for p in parts])
    return xr.concat([parts[i] for i in order], dim="ra")


def cutout(da, box=None, disc=None):
    """Cut a lazy product array.

    box: ((dec0, ra0), (dec1, ra1)) in degrees; disc: (ra, dec, radius) in degrees. Returns a lazy
    array: CAR -> a (dec, ra) box (for a disc, its enclosing box); HEALPix -> the selected pixels
    along ``pix`` with a ``pix`` coordinate of their RING indices.
    """
    if (box is None) == (disc is None):
        raise ValueError("give exactly one of box=((dec0, ra0), (dec1, ra1)) or disc=(ra, dec, radius) "
                         "[degrees]")
    geom = da.attrs.get("geometry", {})
    pix = geom.get("pixelization")
    if pix == "car":
        if box is not None:
            (dec0, ra0), (dec1, ra1) = box
        else:
            ra, dec, r = disc
            dec0, dec1 = max(dec - r, -90.0), min(dec + r, 90.0)
            edge = max(abs(dec0), abs(dec1))
            half = 180.0 if edge >= 90 else r / np.cos(np.radians(edge))
            ra0, ra1 = (0.0, 359.999999) if half >= 180 else (ra - half, ra + half)
        return _car_box(da, dec0, dec1, ra0, ra1)
    if pix == "healpix":
        nside = int(geom["nside"])
        if disc is not None:
            ra, dec, r = disc
            ipix = hp.query_disc(nside, hp.ang2vec(ra, dec, lonlat=True), np.radians(r), inclusive=True)
        else:
            (dec0, ra0), (dec1, ra1) = box
            if np.mod(ra1 - ra0, 360) >= 180:
                raise ValueError("HEALPix box cutouts must span less than 180 degrees in RA; use a disc")
            corners = [(ra0, dec0), (ra1, dec0), (ra1, dec1), (ra0, dec1)]
            vec = np.array([hp.ang2vec(a, d, lonlat=True) for a, d in corners])
            ipix = hp.query_polygon(nside, vec, inclusive=True)
        return da.isel(pix=np.sort(ipix)).assign_coords(pix=np.sort(ipix))
    raise ValueError("the array carries no mmdl geometry attributes (open it with mmdl.open_product)")
