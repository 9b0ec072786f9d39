"""The Sehgal et al. 2010 (S10) file layout: file names, units, catalogue columns, its reader and writers.

S10 layout (a directory; LAMBDA names, after orphics' ``SehgalSky2010``)::

    {nu:03d}_{tsz|ksz|ir_pts|rad_pts}_healpix.fits   Jy/sr, RING, nside 8192 (any nside here)
    kappa_healpix.fits                               dimensionless
    radio.cat, IRBlastPop.dat, IRgal_S_{1..10}.dat   text catalogues, one source per line:
                                                     id, ra [deg], dec [deg], z, S at 30, 90, 148,
                                                     219, 277, 350 GHz [mJy] (``CATALOG_COLUMNS``)

tsz and CIB fluxes are rescaled by 0.75 on reading (the S10 convention; the writers undo it). The
S10 catalogues hold one octant; :func:`replicate_octants` copies it to the 8 octants (4 RA quadrants
x the equator flip) as the reference code did. :class:`S10Inputs` reads a directory (used by
``mmdl.train.s10``); :func:`write_map` and :func:`write_catalogs` write one (used by
``mmdl.mock.write_s10``).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import healpy
import numpy as np

from mmdl.products import (
    FREQUENCIES_GHZ,
    NETWORK_CHANNELS,
    REFERENCE_FREQUENCY_GHZ,
    SMOOTH_FIELDS,
    SOURCE_MAPS,
)
from mmdl.sky import jysr_to_uk, uk_to_jysr

S10_RESCALE = {"tsz": 0.75, "cib": 0.75}
S10_NAMES = {"tsz": "tsz", "ksz": "ksz", "cib": "ir_pts", "radio": "rad_pts"}
KAPPA_FILE = "kappa_healpix.fits"
RADIO_FILES = ("radio.cat",)
CIB_FILES = ("IRBlastPop.dat",) + tuple(f"IRgal_S_{i}.dat" for i in range(1, 11))
CATALOG_COLUMNS = {"ra": 1, "dec": 2, "flux": (4, 5, 6, 7, 8, 9)}  # flux columns: 30 ... 350 GHz
CATALOG_FREQUENCIES = FREQUENCIES_GHZ  # the six flux columns, GHz
CIB_SPLIT_MJY = (1e-2, 3e2)  # LAMBDA's CIB files by 350 GHz flux: IRgal_S_1 brightest ... _10 faintest


def map_file(component: str, nu_ghz: int = REFERENCE_FREQUENCY_GHZ) -> str:
    """S10 file name of a component map ('kappa', 'tsz', 'ksz', 'cib', 'radio')."""
    if component == "kappa":
        return KAPPA_FILE
    return f"{int(nu_ghz):03d}_{S10_NAMES[component]}_healpix.fits"


def catalog_files(component: str) -> tuple[str, ...]:
    return {"cib": CIB_FILES, "radio": RADIO_FILES}[component]


def replicate_octants(ra_deg, dec_deg, *columns):
    """Copy first-octant sources to all 8 octants: RA + 0/90/180/270 deg, dec and -dec."""
    ra, dec = np.asarray(ra_deg), np.asarray(dec_deg)
    ras = np.concatenate([np.mod(ra + q, 360.0) for q in (0, 90, 180, 270) for _ in (1, -1)])
    decs = np.concatenate([dec * s for _ in (0, 90, 180, 270) for s in (1, -1)])
    return (ras, decs) + tuple(np.concatenate([np.asarray(c)] * 8) for c in columns)


# ----------------------------------------------------------------------------- reading

def read_catalog(path, columns=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ra, dec [deg], flux (n, 6) [mJy] at ``CATALOG_FREQUENCIES``) from an S10 text catalogue.

    ``#`` comments and blank lines are skipped; a malformed row raises ``ValueError`` naming the file
    and line."""
    cols = columns or CATALOG_COLUMNS
    use = (cols["ra"], cols["dec"]) + tuple(cols["flux"])
    try:
        with warnings.catch_warnings():  # an empty catalogue file (no sources in its flux range) is fine
            warnings.filterwarnings("ignore", message="loadtxt: input contained no data")
            table = np.loadtxt(path, usecols=use, comments="#", ndmin=2, dtype=np.float64)
        if table.size == 0:
            table = np.zeros((0, len(use)))
        ok = np.isfinite(table).all(axis=1) & (np.abs(table[:, 1]) <= 90)
    except ValueError:
        ok = None
    if ok is None or not ok.all():
        _raise_bad_row(path, use, cols)
    return table[:, 0], table[:, 1], table[:, 2:]


def _raise_bad_row(path, use, cols) -> None:
    need = max(use) + 1
    with open(path) as fh:
        for lineno, line in enumerate(fh, 1):
            text = line.split("#", 1)[0].strip()
            if not text:
                continue
            parts = text.split()
            try:
                if len(parts) < need:
                    raise ValueError(f"{len(parts)} columns, expected at least {need}")
                vals = [float(parts[c]) for c in use]
                if not np.all(np.isfinite(vals)) or abs(vals[1]) > 90:
                    raise ValueError("non-finite value or |dec| > 90")
            except ValueError as err:
                raise ValueError(f"{path}: malformed catalogue row at line {lineno} ({err}): "
                                 f"{line.strip()[:80]!r}") from None
    raise ValueError(f"{path}: unreadable catalogue")


@dataclass
class S10Inputs:
    """An S10-layout directory, checked up front: every file present, consistent nside and units."""

    directory: Path
    nside: int
    replicate: bool
    _sources: dict = field(default_factory=dict, repr=False)

    @classmethod
    def open(cls, directory, nside: int | None = None, replicate_octants: bool = True,
             components=NETWORK_CHANNELS) -> S10Inputs:
        d = Path(directory)
        if not d.is_dir():
            raise FileNotFoundError(f"S10 directory {d} does not exist")
        missing = [map_file(c) for c in components if c in SMOOTH_FIELDS and not (d / map_file(c)).is_file()]
        missing += [f for c in components if c in SOURCE_MAPS for f in catalog_files(c)
                    if not (d / f).is_file()]
        if missing:
            raise FileNotFoundError(f"S10 directory {d} lacks {', '.join(missing)} "
                                    f"(expected the LAMBDA layout; see mmdl.s10_layout)")
        found = set()
        for c in components:
            if c not in SMOOTH_FIELDS:
                continue
            header = dict(healpy.read_map(d / map_file(c), h=True, dtype=np.float32, memmap=True)[1])
            ns = int(header.get("NSIDE", -1))
            order = str(header.get("ORDERING", "RING")).upper()
            unit = str(header.get("TUNIT1", "")).strip()
            want = "" if c == "kappa" else "Jy/sr"
            if unit and c != "kappa" and unit.replace(" ", "").lower() not in ("jy/sr", "jy/steradian"):
                raise ValueError(f"{d / map_file(c)}: units {unit!r}, expected {want} "
                                 f"(S10 HEALPix maps are Jy/sr)")
            if order != "RING":
                raise ValueError(f"{d / map_file(c)}: ordering {order}, expected RING")
            if nside is not None and ns != nside:
                raise ValueError(f"{d / map_file(c)}: nside {ns}, expected {nside}")
            found.add(ns)
        if len(found) > 1:
            raise ValueError(f"S10 maps in {d} have different nside: {sorted(found)}")
        return cls(directory=d, nside=found.pop() if found else int(nside or 0), replicate=replicate_octants)

    def alm(self, component: str, lmax: int) -> np.ndarray:
        """alm (complex128) of a 148 GHz map in uK_CMB (kappa dimensionless), S10 rescaling applied."""
        m = healpy.read_map(self.directory / map_file(component), dtype=np.float64)
        if component != "kappa":
            m *= S10_RESCALE.get(component, 1.0) * jysr_to_uk(REFERENCE_FREQUENCY_GHZ)
        return healpy.map2alm(m, lmax=lmax, iter=3)

    def sources(self, component: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ra, dec [deg], S_148 [mJy]) of 'cib' or 'radio', S10 rescaling and octant copies applied
        (parsed once, then kept)."""
        if component in self._sources:
            return self._sources[component]
        parts = [read_catalog(self.directory / f) for f in catalog_files(component)]
        ra = np.concatenate([p[0] for p in parts])
        dec = np.concatenate([p[1] for p in parts])
        s148 = np.concatenate([p[2][:, CATALOG_FREQUENCIES.index(REFERENCE_FREQUENCY_GHZ)] for p in parts])
        s148 = s148 * S10_RESCALE.get(component, 1.0)
        if self.replicate:
            ra, dec, s148 = replicate_octants(ra, dec, s148)
        self._sources[component] = (ra, dec, s148)
        return ra, dec, s148


# ----------------------------------------------------------------------------- writing

def write_map(directory, component: str, m: np.ndarray) -> Path:
    """Write a 148 GHz HEALPix RING map (npix,) in uK_CMB (kappa dimensionless) as the layout holds
    it: Jy/sr with the S10 rescaling undone, float32, so :meth:`S10Inputs.alm` gives back ``m``."""
    unit = ""
    if component != "kappa":
        m = m * uk_to_jysr(REFERENCE_FREQUENCY_GHZ) / S10_RESCALE.get(component, 1.0)
        unit = "Jy/sr"
    path = Path(directory) / map_file(component)
    healpy.write_map(path, m.astype(np.float32), nest=False, column_units=unit, overwrite=True,
                     dtype=np.float32)
    return path


def write_catalogs(directory, component: str, ra, dec, flux: np.ndarray, note: str) -> None:
    """Write the sources of 'cib' or 'radio' (ra, dec [deg] (n,), flux (n, 6) [mJy] at
    ``CATALOG_FREQUENCIES``) into the layout's text files, the S10 rescaling undone: radio into
    ``radio.cat``; CIB split by 350 GHz flux as LAMBDA's files are (IRBlastPop.dat above the
    brightest split). ``note`` goes into each file's header."""
    d = Path(directory)
    columns = " ".join(f"S{nu}" for nu in CATALOG_FREQUENCIES)
    header = f"id ra[deg] dec[deg] z {columns} [mJy] ({note})"
    if component == "radio":
        _write_catalog(d / RADIO_FILES[0], ra, dec, flux, header)
        return
    flux = flux / S10_RESCALE[component]
    s350 = flux[:, CATALOG_FREQUENCIES.index(350)]
    smin, smax = CIB_SPLIT_MJY
    decade = 10 * np.log(np.maximum(s350, smin) / smax) / np.log(smin / smax)
    number = np.clip(1 + decade.astype(int), 1, 10)
    blast = s350 > smax
    _write_catalog(d / CIB_FILES[0], ra[blast], dec[blast], flux[blast], header)
    for i in range(1, 11):
        sel = (number == i) & ~blast
        _write_catalog(d / CIB_FILES[i], ra[sel], dec[sel], flux[sel], header)


def _write_catalog(path: Path, ra, dec, flux, header: str) -> None:
    n = len(ra)
    table = np.column_stack([np.arange(n), ra, dec, np.zeros(n), flux])
    np.savetxt(path, table, fmt=["%d", "%.8f", "%.8f", "%.3f"] + ["%.7e"] * flux.shape[1], header=header)
