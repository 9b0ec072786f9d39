"""The Sehgal et al. 2010 (S10) input pipeline: HEALPix maps and catalogues -> rotated CAR skies.

S10 layout (a directory; LAMBDA names, after orphics' ``SehgalSky2010``)::

    {nu:03d}_{tsz|ksz|ir_pts|rad_pts}_healpix.fits   Jy/sr, RING, nside 8192 (any nside here)
    kappa_healpix.fits                               dimensionless
    radio.cat, IRBlastPop.dat, IRgal_S_{1..10}.dat   text catalogues, one source per line:
                                                     id, ra [deg], dec [deg], z, S at 30, 90, 148,
                                                     219, 277, 350 GHz [mJy] (``CATALOG_COLUMNS``)

What the paper (and its code) did, done here per rotation and per component:

- tsz and CIB fluxes are rescaled by 0.75 (the S10 convention); maps are converted Jy/sr -> uK_CMB;
- kappa, ksz, tsz at 148 GHz: HEALPix -> alm (lmax 10000 at 0.5') -> rotated -> CAR rows;
- sources: catalogue positions rotated by the same Euler angles and summed into the nearest CAR
  pixel (no harmonic step, so no ringing), then the per-pixel 7 mJy cut at 148 GHz;
- 25 rotations: psi in {0, 15, ..., 75} deg x theta in {0, 20, ..., 80} deg, dropping (psi != 0,
  theta = 0), each the active rotation R = Rz(0) Ry(theta) Rz(psi) of ``healpy.rotate_alm``.

The S10 catalogues hold one octant; ``replicate_octants`` copies it to the 8 octants (4 RA quadrants
x the equator flip) as the reference code did. The mock sky (``mmdl.mock.write_s10``) is full-sky.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mmdl.products import FREQUENCIES_GHZ
from mmdl.sky import jysr_to_uk, mjy_to_uk

S10_RESCALE = {"tsz": 0.75, "cib": 0.75}
S10_NAMES = {"tsz": "tsz", "ksz": "ksz", "cib": "ir_pts", "radio": "rad_pts"}
SMOOTH_COMPONENTS = ("kappa", "ksz", "tsz")
KAPPA_FILE = "kappa_healpix.fits"
RADIO_FILES = ("radio.cat",)
CIB_FILES = ("IRBlastPop.dat",) + tuple(f"IRgal_S_{i}.dat" for i in range(1, 11))
CATALOG_COLUMNS = {"ra": 1, "dec": 2, "flux": (4, 5, 6, 7, 8, 9)}  # flux columns: 30 ... 350 GHz
CATALOG_FREQUENCIES = FREQUENCIES_GHZ  # the six flux columns, GHz
FLUX_CUT_MJY = 7.0


def map_file(component: str, nu_ghz: int = 148) -> str:
    """S10 file name of a component map ('kappa', 'tsz', 'ksz', 'cib', 'radio')."""
    if component == "kappa":
        return KAPPA_FILE
    return f"{int(nu_ghz):03d}_{S10_NAMES[component]}_healpix.fits"


def catalog_files(component: str) -> tuple[str, ...]:
    return {"cib": CIB_FILES, "radio": RADIO_FILES}[component]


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


def rotate_alm(alm: np.ndarray, psi_deg: float, theta_deg: float) -> np.ndarray:
    """A rotated copy of ``alm`` (healpy/pixell order), as :func:`rotation_matrix` says."""
    import healpy

    out = np.array(alm, dtype=np.complex128, copy=True)
    if psi_deg or theta_deg:
        healpy.rotate_alm(out, np.radians(psi_deg), np.radians(theta_deg), 0.0)
    return out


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
             components=("kappa", "ksz", "tsz", "cib", "radio")) -> S10Inputs:
        import healpy

        d = Path(directory)
        if not d.is_dir():
            raise FileNotFoundError(f"S10 directory {d} does not exist")
        missing = [map_file(c) for c in components if c in SMOOTH_COMPONENTS and not (d / map_file(c)).is_file()]
        missing += [f for c in components if c in ("cib", "radio") for f in catalog_files(c) if not (d / f).is_file()]
        if missing:
            raise FileNotFoundError(f"S10 directory {d} lacks {', '.join(missing)} (expected the LAMBDA layout; "
                                    f"see mmdl.train.s10)")
        found = set()
        for c in components:
            if c not in SMOOTH_COMPONENTS:
                continue
            header = dict(healpy.read_map(d / map_file(c), h=True, dtype=np.float32, memmap=True)[1])
            ns = int(header.get("NSIDE", -1))
            order = str(header.get("ORDERING", "RING")).upper()
            unit = str(header.get("TUNIT1", "")).strip()
            want = "" if c == "kappa" else "Jy/sr"
            if unit and c != "kappa" and unit.replace(" ", "").lower() not in ("jy/sr", "jy/steradian"):
                raise ValueError(f"{d / map_file(c)}: units {unit!r}, expected {want} (S10 HEALPix maps are Jy/sr)")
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
        import healpy

        m = healpy.read_map(self.directory / map_file(component), dtype=np.float64)
        if component != "kappa":
            m *= S10_RESCALE.get(component, 1.0) * jysr_to_uk(148)
        return healpy.map2alm(m, lmax=lmax, iter=3)

    def sources(self, component: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ra, dec [deg], S_148 [mJy]) of 'cib' or 'radio', S10 rescaling and octant copies applied
        (parsed once, then kept)."""
        if component in self._sources:
            return self._sources[component]
        parts = [read_catalog(self.directory / f) for f in catalog_files(component)]
        ra = np.concatenate([p[0] for p in parts])
        dec = np.concatenate([p[1] for p in parts])
        s148 = np.concatenate([p[2][:, CATALOG_FREQUENCIES.index(148)] for p in parts])
        s148 = s148 * S10_RESCALE.get(component, 1.0)
        if self.replicate:
            ra, dec, s148 = replicate_octants(ra, dec, s148)
        self._sources[component] = (ra, dec, s148)
        return ra, dec, s148


# ----------------------------------------------------------------------------- CAR skies

def place_sources(ra_deg, dec_deg, flux_mjy, shape, wcs, flux_cut_mjy: float | None = FLUX_CUT_MJY) -> np.ndarray:
    """Sources summed into their nearest CAR pixel, pixels above ``flux_cut_mjy`` zeroed, in uK_CMB
    at 148 GHz (ny, nx) float32."""
    from mmdl.geometry import row_pixel_area
    from mmdl.mock import bin_sources

    mjy = bin_sources(ra_deg, dec_deg, flux_mjy, shape, wcs)
    if flux_cut_mjy is not None:
        mjy[mjy > flux_cut_mjy] = 0.0
    return mjy_to_uk(mjy, 148, row_pixel_area(shape, wcs)[:, None]).astype(np.float32)


def synthesize_rows(alm: np.ndarray, shape, wcs) -> np.ndarray:
    """alm -> CAR map on ``shape, wcs`` (full sky or a band of rows) float32."""
    from pixell import curvedsky, enmap

    return np.asarray(curvedsky.alm2map(alm, enmap.zeros(shape, wcs, np.float32)))


def rotated_sky(inputs, psi: float, theta: float, shape, wcs, lmax: int, alms: dict | None = None,
                flux_cut_mjy: float | None = FLUX_CUT_MJY) -> np.ndarray:
    """The 5-channel training sky [kappa, ksz, tsz, cib, radio] at 148 GHz (uK_CMB; kappa
    dimensionless) for one rotation, on ``shape, wcs`` (e.g. the |dec| < 10 deg band).

    ``inputs`` is an :class:`S10Inputs` (or anything with its ``alm`` and ``sources``); ``alms``
    caches the unrotated alm per component across rotations. One component is in memory at a time
    besides the cache."""
    alms = {} if alms is None else alms
    out = np.empty((5,) + tuple(shape[-2:]), np.float32)
    for c, comp in enumerate(("kappa", "ksz", "tsz")):
        if comp not in alms:
            alms[comp] = inputs.alm(comp, lmax)
        out[c] = synthesize_rows(rotate_alm(alms[comp], psi, theta), shape, wcs)
    for c, comp in ((3, "cib"), (4, "radio")):
        ra, dec, s148 = inputs.sources(comp)
        ra, dec = rotate_positions(ra, dec, psi, theta)
        out[c] = place_sources(ra, dec, s148, shape, wcs, flux_cut_mjy)
    return out
