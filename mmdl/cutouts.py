"""Cutouts of lazy product arrays that read only the chunks they touch, and their hand-over to pixell
and healpy.

Coordinates (the one order of mmdl, ``mmdl generate --patch RA0 RA1 DEC0 DEC1`` included): RA before
Dec, in degrees. A box is ``(ra0, ra1, dec0, dec1)``: RA runs east (increasing) from ra0 to ra1,
through 360 when ra1 < ra0 (``(350, 10, ...)`` is 20 degrees wide); ra1 - ra0 = 360 is the whole
ring; -90 <= dec0 < dec1 <= 90. A disc is ``(ra, dec, radius)``, 0 < radius <= 180.

A cutout holds exactly the pixels whose centres lie in the box or disc (edges included):

- CAR: the box's rows and columns (a box is separable on a CAR grid); a disc is its bounding box
  with the pixels whose centres lie beyond the radius set to NaN.
- HEALPix (RING): the selected pixels along ``pix``, with a ``pix`` coordinate of their indices; a
  box is computed ring by ring from the ring geometry (``healpy.ringinfo``), a disc by
  ``healpy.query_disc`` (non-inclusive: pixel centres).

The result is ready to save (``.to_netcdf()``, ``.to_zarr()``): uniform dask chunks, no storage
encodings inherited from the store, attributes that are strings or numbers (anything else, e.g.
``geometry``, ``model``, ``inputs``, is JSON text), and a ``geometry`` of the cutout itself (CAR: its
shape and WCS; HEALPix: nside with ``OBJECT = PARTIAL``). ``to_enmap`` and ``to_healpy`` hand a
product or cutout to pixell and healpy.
"""

from __future__ import annotations

import json
from numbers import Number

import healpy as hp
import numpy as np
import xarray as xr
from pixell import enmap

from mmdl.geometry import is_fullsky
from mmdl.store import MapGeometry

BOX_FORM = "box=(ra0, ra1, dec0, dec1) [degrees]"
DISC_FORM = "disc=(ra, dec, radius) [degrees]"


def geometry_attrs(da) -> dict:
    """The ``geometry`` attribute of a product or cutout as a dict (a cutout holds it as JSON text)."""
    geom = da.attrs.get("geometry")
    if isinstance(geom, str):
        geom = json.loads(geom)
    if not isinstance(geom, dict) or "pixelization" not in geom:
        raise ValueError("the array carries no mmdl geometry attributes (open it with mmdl.open_product)")
    return geom


def parse_box(box) -> tuple[float, float, float, float]:
    """(ra0, span, dec0, dec1) [deg] of ``box`` = (ra0, ra1, dec0, dec1): span is the RA width,
    eastward from ra0 (0 < span <= 360). Anything else raises ``ValueError``."""
    try:
        values = [float(v) for v in box]
    except (TypeError, ValueError):
        raise ValueError(f"{BOX_FORM}; got {box!r}") from None
    if len(values) != 4 or not np.isfinite(values).all():
        raise ValueError(f"{BOX_FORM}, four finite numbers; got {box!r}")
    ra0, ra1, dec0, dec1 = values
    if not -90 <= dec0 < dec1 <= 90:
        raise ValueError(f"box declinations must satisfy -90 <= dec0 < dec1 <= 90; got {dec0}, {dec1}")
    width = ra1 - ra0
    span = 360.0 if width >= 360 else float(np.mod(width, 360.0))
    if span == 0:
        raise ValueError(f"box RA range {ra0} -> {ra1} is empty; ra1 - ra0 = 360 takes the whole ring")
    return ra0, span, dec0, dec1


def parse_disc(disc) -> tuple[float, float, float]:
    """(ra, dec, radius) [deg] of ``disc``; ``ValueError`` for a bad centre or radius."""
    try:
        ra, dec, radius = (float(v) for v in disc)
    except (TypeError, ValueError):
        raise ValueError(f"{DISC_FORM}; got {disc!r}") from None
    if not (np.isfinite([ra, dec, radius]).all() and -90 <= dec <= 90):
        raise ValueError(f"disc centre must be finite with -90 <= dec <= 90; got {disc!r}")
    if not 0 < radius <= 180:
        raise ValueError(f"disc radius must satisfy 0 < radius <= 180 degrees; got {radius}")
    return ra, dec, radius


def in_ra_range(ra, ra0: float, span: float) -> np.ndarray:
    """Whether RA ``ra`` [deg] lies in the eastward range [ra0, ra0 + span]."""
    return np.mod(np.asarray(ra, dtype=float) - ra0, 360.0) <= span


def disc_bounding_box(ra: float, dec: float, radius: float) -> tuple[float, float, float, float]:
    """(ra0, ra1, dec0, dec1) [deg] of the smallest RA/Dec box holding the spherical cap: full RA when
    the cap holds a pole, else RA within asin(sin r / cos dec) of the centre."""
    dec0, dec1 = max(dec - radius, -90.0), min(dec + radius, 90.0)
    if dec + radius >= 90 or dec - radius <= -90:
        return ra, ra + 360.0, dec0, dec1
    half = float(np.degrees(np.arcsin(np.sin(np.radians(radius)) / np.cos(np.radians(dec)))))
    return ra - half, ra + half, dec0, dec1


def angular_distance(ra, dec, ra_c: float, dec_c: float) -> np.ndarray:
    """Great-circle distance [deg] of (ra, dec) from (ra_c, dec_c), all in degrees (haversine)."""
    ra, dec = np.radians(ra), np.radians(dec)
    ra_c, dec_c = np.radians(ra_c), np.radians(dec_c)
    h = np.sin((dec - dec_c) / 2) ** 2 + np.cos(dec) * np.cos(dec_c) * np.sin((ra - ra_c) / 2) ** 2
    return np.degrees(2 * np.arcsin(np.sqrt(np.clip(h, 0.0, 1.0))))


# ----------------------------------------------------------------------------- CAR

def _car_box(da, geom: MapGeometry, ra0: float, span: float, dec0: float, dec1: float):
    """The rows and columns of a CAR array whose centres lie in the box, and its geometry."""
    dec = da["dec"].values
    rows = np.flatnonzero((dec >= dec0) & (dec <= dec1))
    if not len(rows):
        raise ValueError(f"the box [{dec0}, {dec1}] in dec holds no pixel centre of this map")
    cols = np.flatnonzero(in_ra_range(da["ra"].values, ra0, span))
    if not len(cols):
        raise ValueError(f"the box {ra0} -> {ra0 + span} in RA holds no pixel centre of this map")
    nx = da.sizes["ra"]
    breaks = np.flatnonzero(np.diff(cols) != 1)
    if len(breaks) == 0:
        x_start, order = int(cols[0]), [slice(cols[0], cols[-1] + 1)]
    elif len(breaks) == 1 and cols[0] == 0 and cols[-1] == nx - 1 and is_fullsky(geom.shape, geom.wcs):
        # the box crosses the map's RA seam: the columns after it, then those from column 0
        cut = int(cols[breaks[0] + 1])
        x_start, order = cut, [slice(cut, nx), slice(0, int(cols[breaks[0]]) + 1)]
    else:
        raise ValueError("the box covers disjoint column ranges of this map (it is not full-sky in RA)")
    # one isel per part, both axes at once: dask hands the whole box to a lazily computed map
    parts = [da.isel(dec=slice(rows[0], rows[-1] + 1), ra=s) for s in order]
    out = parts[0] if len(parts) == 1 else xr.concat(parts, dim="ra", combine_attrs="override")
    wcs = geom.wcs.deepcopy()
    wcs.wcs.crpix[0] -= x_start
    wcs.wcs.crpix[1] -= rows[0]
    return out, MapGeometry.car((len(rows), out.sizes["ra"]), wcs)


def _car_cutout(da, box, disc):
    geom = MapGeometry.from_attrs(geometry_attrs(da))
    if disc is not None:
        ra_c, dec_c, radius = disc
        box = disc_bounding_box(ra_c, dec_c, radius)
    out, sub = _car_box(da, geom, *parse_box(box))
    if disc is not None:
        dist = angular_distance(out["ra"].values[None, :], out["dec"].values[:, None], ra_c, dec_c)
        out = out.where(xr.DataArray(dist <= radius, dims=("dec", "ra")))
    return out, sub.attrs()


# ----------------------------------------------------------------------------- HEALPix

def healpix_box_pixels(nside: int, box) -> np.ndarray:
    """RING indices (sorted) of the HEALPix pixels whose centres lie in ``box`` = (ra0, ra1, dec0, dec1)
    [deg], ring by ring: the rings whose centre Dec is in [dec0, dec1], and in each the run of pixels
    from the ring geometry (first centre, spacing 360 / n), each end checked on healpy's centres."""
    ra0, span, dec0, dec1 = parse_box(box)
    rings = np.arange(1, 4 * nside)
    start, npix_ring, _, _, shifted = hp.ringinfo(nside, rings)
    ring_dec = hp.pix2ang(nside, start, lonlat=True)[1]
    keep = (ring_dec >= dec0) & (ring_dec <= dec1)
    start, n, shift = start[keep].astype(np.int64), npix_ring[keep].astype(np.int64), shifted[keep] * 0.5
    step = 360.0 / n
    first = np.ceil(ra0 / step - shift).astype(np.int64) - 1  # one candidate of margin at each end
    last = np.floor((ra0 + span) / step - shift).astype(np.int64) + 1
    count = np.minimum(last - first + 1, n)
    offsets = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
    j = np.mod(np.repeat(first, count) + offsets, np.repeat(n, count))
    ipix = np.repeat(start, count) + j
    ra = hp.pix2ang(nside, ipix, lonlat=True)[0]
    return np.unique(ipix[in_ra_range(ra, ra0, span)])


def healpix_disc_pixels(nside: int, disc) -> np.ndarray:
    """RING indices (sorted) of the HEALPix pixels whose centres lie in ``disc`` = (ra, dec, radius)
    [deg] (``healpy.query_disc``, non-inclusive)."""
    ra, dec, radius = parse_disc(disc)
    vec = hp.ang2vec(ra, dec, lonlat=True)
    return np.sort(hp.query_disc(nside, vec, np.radians(radius), inclusive=False))


def _healpix_cutout(da, box, disc):
    attrs = geometry_attrs(da)
    nside = int(attrs["nside"])
    ipix = healpix_box_pixels(nside, box) if box is not None else healpix_disc_pixels(nside, disc)
    if not len(ipix):
        raise ValueError(f"the {'box' if box is not None else 'disc'} holds no pixel centre at nside {nside}")
    if "pix" in da.coords:  # a cutout of a cutout: keep the pixels it still holds
        ipix = np.intersect1d(ipix, da["pix"].values)
        out = da.sel(pix=ipix)
    else:
        out = da.isel(pix=ipix).assign_coords(pix=("pix", ipix))
    sub = MapGeometry.healpix(nside).attrs()
    sub["fits"].update({"OBJECT": "PARTIAL", "INDXSCHM": "EXPLICIT"})
    sub["npix_selected"] = len(ipix)
    return out, sub


# ----------------------------------------------------------------------------- the cutout

def serialisable_attrs(attrs: dict) -> dict:
    """``attrs`` as netCDF/Zarr-safe attributes: strings and numbers kept, anything else (dicts,
    lists, None, booleans) as JSON text."""
    out = {}
    for key, value in attrs.items():
        if isinstance(value, np.generic):
            value = value.item()
        if isinstance(value, str) or (isinstance(value, Number) and not isinstance(value, bool)):
            out[key] = value
        else:
            out[key] = json.dumps(value, sort_keys=True, default=str)
    return out


def _ready_to_save(out: xr.DataArray, geometry: dict, selection: dict) -> xr.DataArray:
    """Uniform chunks along the map axes, no inherited encodings, serialisable attributes."""
    if out.chunks is not None:
        sizes = dict(zip(out.dims, out.data.chunksize))
        out = out.chunk({d: min(sizes[d], out.sizes[d]) for d in out.dims if d in ("dec", "ra", "pix")})
    out.encoding = {}
    for coord in out.coords.values():
        coord.encoding = {}
    attrs = {k: v for k, v in out.attrs.items() if k != "geometry"}
    attrs.update(geometry=geometry, cutout=selection)
    out.attrs = serialisable_attrs(attrs)
    return out


def cutout(da: xr.DataArray, box=None, disc=None) -> xr.DataArray:
    """Cut a lazy product array (from :func:`mmdl.open_product`, or a cutout of one).

    box: (ra0, ra1, dec0, dec1) [deg]; disc: (ra, dec, radius) [deg] (see the module docstring for
    the conventions). Returns a lazy array of exactly the pixels whose centres lie inside: CAR ->
    (..., dec, ra), a disc as its bounding box with NaN beyond the radius; HEALPix -> (..., pix) with
    a ``pix`` coordinate of RING indices. Its attributes are serialisable and its ``geometry`` is
    its own.
    """
    if (box is None) == (disc is None):
        raise ValueError(f"give exactly one of {BOX_FORM} or {DISC_FORM}")
    if box is not None:
        if np.ndim(box) != 1:
            raise ValueError(f"{BOX_FORM} (the order of --patch); got {box!r}")
        parse_box(box)
        selection = {"box": [float(v) for v in box]}
    else:
        disc = parse_disc(disc)
        selection = {"disc": list(disc)}
    pix = geometry_attrs(da)["pixelization"]
    if pix == "car":
        out, geometry = _car_cutout(da, box, disc)
    elif pix == "healpix":
        out, geometry = _healpix_cutout(da, box, disc)
    else:
        raise ValueError(f"unknown pixelization {pix!r} in the array's geometry")
    return _ready_to_save(out, geometry, selection)


# ----------------------------------------------------------------------------- hand-over

def to_enmap(da: xr.DataArray) -> enmap.ndmap:
    """A CAR product or cutout as a pixell ``ndmap`` (reads the data) with its own WCS."""
    attrs = geometry_attrs(da)
    if attrs["pixelization"] != "car":
        raise ValueError("to_enmap needs a CAR array; use to_healpy for HEALPix")
    geom = MapGeometry.from_attrs(attrs)
    if tuple(da.shape[-2:]) != tuple(geom.shape) or da.dims[-2:] != ("dec", "ra"):
        raise ValueError(f"array of dims {da.dims} and shape {da.shape} does not match its geometry "
                         f"{geom.shape} (dec, ra)")
    return enmap.ndmap(np.asarray(da.values), geom.wcs)


def to_healpy(da: xr.DataArray, fill: float = hp.UNSEEN) -> np.ndarray:
    """A HEALPix product or cutout as a full-sky RING array for healpy (reads the data): a cutout's
    unselected pixels hold ``fill`` (default ``healpy.UNSEEN``)."""
    attrs = geometry_attrs(da)
    if attrs["pixelization"] != "healpix":
        raise ValueError("to_healpy needs a HEALPix array; use to_enmap for CAR")
    npix = 12 * int(attrs["nside"]) ** 2
    values = np.asarray(da.values)
    if "pix" not in da.coords:
        if values.shape[-1] != npix:
            raise ValueError(f"array of {values.shape[-1]} pixels is not a full map of {npix}")
        return values
    full = np.full(values.shape[:-1] + (npix,), fill, dtype=values.dtype)
    full[..., da["pix"].values] = values
    return full
