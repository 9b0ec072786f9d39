"""Reader of products registered by reference: FITS files of the reference layout, read in place.

CAR files are image HDUs with a CAR WCS; HEALPix files are binary tables (``PIXTYPE = HEALPIX``,
RING order). Reads are memory-mapped and touch only the rows asked for.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import dask.array as dsa
import healpy as hp
import numpy as np
import pandas as pd
import xarray as xr
from astropy.io import fits
from astropy.wcs import WCS

from mmdl import products
from mmdl.catalog import NONE
from mmdl.store import MapGeometry


def find_map_hdu(hdul, path):
    """(hdu, pixelization) of the map in an open FITS file: the first HEALPix table or CAR image."""
    for hdu in hdul:
        h = hdu.header
        if h.get("PIXTYPE") == "HEALPIX":
            return hdu, "healpix"
        if hdu.data is not None and getattr(hdu.data, "ndim", 0) >= 2 and "CTYPE1" in h:
            if not (str(h["CTYPE1"]).endswith("CAR") and str(h.get("CTYPE2", "")).endswith("CAR")):
                raise ValueError(f"{path}: projection {h['CTYPE1']}/{h.get('CTYPE2')} is not CAR")
            return hdu, "car"
    raise ValueError(f"{path}: no CAR image with a WCS header and no HEALPix table found")


def geometry_of(header: dict, pix: str, path) -> MapGeometry:
    """The map geometry of a FITS header: HEALPix from ``NSIDE``, CAR from the WCS and ``NAXIS1/2``."""
    if pix == "healpix":
        return MapGeometry.healpix(int(header["NSIDE"]))
    wcs = WCS({k: v for k, v in header.items() if k not in ("COMMENT", "HISTORY", "")}, naxis=2)
    shape = (int(header["NAXIS2"]), int(header["NAXIS1"]))
    return MapGeometry.car(shape, wcs)


class FitsMapArray:
    """Array-like view of the map in a FITS file that reads only the rows asked for (memmap);
    wrap it with ``dask.array.from_array`` for lazy loading."""

    def __init__(self, path, pix: str, shape):
        self.path, self.pix, self.shape = str(path), pix, tuple(shape)
        self.dtype, self.ndim = np.dtype(np.float32), len(shape)

    def __getitem__(self, item):
        with fits.open(self.path, memmap=True) as hdul:
            hdu, _ = find_map_hdu(hdul, self.path)
            if self.pix == "car":
                data = hdu.data.reshape(hdu.data.shape[-2:])
                return np.asarray(data[item], dtype=np.float32)
            col = hdu.data.field(0)
            flat = col.reshape(-1)
            if hdu.header.get("ORDERING", "RING").upper().startswith("NEST"):
                raise ValueError(f"{self.path}: NESTED HEALPix files are read by copy (ingest --copy)")
            return np.asarray(flat[item], dtype=np.float32)


def read_fits_map(path, pix: str) -> np.ndarray:
    """The whole map of a reference FITS file as float32: (ny, nx) CAR, or (npix,) HEALPix in RING order."""
    if pix == "healpix":
        return np.asarray(hp.read_map(str(path), nest=False, dtype=np.float32))
    with fits.open(path, memmap=True) as hdul:
        hdu, _ = find_map_hdu(hdul, path)
        data = np.asarray(hdu.data, dtype=np.float32)
    return data.reshape(data.shape[-2:])


def file_digest(path) -> str:
    """Content key of a FITS file read in place: sha256 (16 hex digits) of its path, size and
    modification time (rewriting the file changes it; hashing gigabytes on every open would not pay)."""
    st = os.stat(path)
    return hashlib.sha256(f"{Path(path).resolve()}|{st.st_size}|{st.st_mtime_ns}".encode()).hexdigest()[:16]


def can_open(rows: pd.DataFrame, pixelization: str) -> bool:
    """Whether ``rows`` hold ``pixelization`` as FITS files by reference."""
    stored = rows[rows.pixelization == pixelization]
    return bool(len(stored)) and isinstance(stored.iloc[0]["file"], str)


def open_array(root: Path, rows: pd.DataFrame, component: str, frequency, stokes,
               pixelization: str) -> xr.DataArray:
    """Lazy (dask) map of one product from its FITS file, chunked as the store would be; attrs carry
    the recorded ``geometry``, ``seed``, ``release`` and the ``file``."""
    rows = rows[rows.pixelization == pixelization]
    freq = NONE if frequency is None else int(frequency)
    row = rows[(rows.frequency == freq) & (rows.stokes == (stokes or NONE))].iloc[0]
    geom_attrs = json.loads(row["geometry"])
    geom = MapGeometry.from_attrs(geom_attrs)
    data = dsa.from_array(FitsMapArray(row["file"], geom.pixelization, geom.shape), chunks=geom.chunks())
    coords = geom.coords()
    spec = products.component(component)
    attrs = {"units": spec.units, "long_name": spec.description, "component": component,
             "geometry": geom_attrs, "seed": int(row["seed"]), "release": row["release"], "file": row["file"],
             "content_digest": file_digest(row["file"])}
    return xr.DataArray(data, dims=geom.dims, coords=coords, attrs=attrs, name=component)
