"""A stored realization as a PySM 3 sky component (needs the ``pysm`` extra: ``pip install 'mmdl[pysm]'``).

``Component(component, seed=..., root=..., nside=..., release=...)`` is a ``pysm3.Model``: its
``get_emission(freqs, weights=None)`` returns (3, npix) I, Q, U HEALPix RING maps at ``nside``, in
uK_RJ, at one frequency or integrated over a bandpass, as PySM's own components do; it works inside
``pysm3.Sky(nside=..., component_objects=[...])``. PySM's helpers do the bandpass and unit work:
``utils.normalize_weights`` and ``utils.trapz_step_inplace`` integrate the emission in Jy/sr,
``utils.bandpass_unit_conversion`` turns a uK_CMB map into uK_RJ over the band, ``pysm3.units``'
``cmb_equivalencies`` convert single frequencies. Frequencies are taken in 20-1000 GHz.

Each component's frequency dependence, from the stored products at ``nside``: the store's HEALPix
maps where they are at ``nside`` (RING, equatorial), else converted from its CAR by :mod:`mmdl.convert`
(as ``open_product`` converts), else (HEALPix at another nside only) re-synthesised from their alm;
so any nside is served, whatever conversion the store has persisted:

- ``tsz``: the 148 GHz map times f(nu) / f(148) in uK_CMB, exactly (non-relativistic f(x));
- ``ksz`` and ``cmb`` (lensed T, Q, U; HEALPix COSMO polarization, as healpy and PySM): blackbody,
  constant in uK_CMB;
- ``cib`` and ``radio``: the spectral-index model of the products stage, recovered pixel by pixel
  from the six stored frequencies: between two tabulated frequencies each stored pixel's flux is
  interpolated linearly in (ln nu, ln S), a power law through both (the local spectral index),
  linearly in S where either is zero; below 30 and above 350 GHz the end segment's power law is
  extended. At the six frequencies this is the stored map. The pixel fluxes are assigned to the
  HEALPix pixel holding their centre (the flux-conserving route of the conversion), so at the
  six frequencies the maps equal the converted products.

Source maps are fluxes: their stored uK_CMB goes to Jy/sr by mmdl's dB/dT (T_CMB = 2.726 K, the
reference code's), then to uK_RJ; the smooth maps' uK_CMB go to uK_RJ by PySM (T_CMB = 2.7255 K).
PySM's uK_CMB and mmdl's differ by 8e-6 (30 GHz) to 8e-4 (350 GHz) in the sources' conversion.

(No ``from __future__ import annotations`` here: astropy's ``quantity_input`` reads the annotations.)
"""

import healpy as hp
import numpy as np
import pysm3
import pysm3.units as u
from pysm3 import utils

from mmdl import products
from mmdl.catalog import open_catalog
from mmdl.convert import ConversionOptions
from mmdl.geometry import col_ra, row_dec, row_pixel_area
from mmdl.readers.api import open_product
from mmdl.readers.converted import converted_product
from mmdl.readers.stored import open_stored, seed_rows
from mmdl.sky.tsz import tsz_ratio
from mmdl.sky.units import uk_to_jysr
from mmdl.store import DEFAULT_RELEASE, MapGeometry, component_axis

SERVED = ("cmb", "ksz", "tsz", "cib", "radio")
FREQUENCY_RANGE_GHZ = (20.0, 1000.0)
BLOCK_ROWS = 540  # stored CAR rows (or HEALPix pixels x 1000) read at once when collecting sources


class Component(pysm3.Model):
    """One component of a stored realization (``SERVED``) as a PySM 3 model at ``nside``."""

    def __init__(self, component: str, seed: int, root=None, nside: int | None = None,
                 release: str | None = None, max_nside: int | None = None, map_dist=None):
        if component not in SERVED:
            raise ValueError(f"mmdl.pysm serves {', '.join(SERVED)}; got {component!r} (kappa and y are "
                             "not emission; total is a Sky of the five)")
        whole = isinstance(nside, int | np.integer) and not isinstance(nside, bool)
        if not whole or nside < 1 or nside & (nside - 1) or nside > hp.pixelfunc.max_nside:
            raise ValueError(f"nside must be a power of two from 1 to {hp.pixelfunc.max_nside} (healpy's "
                             f"range); got {nside!r}")
        if map_dist is not None:
            raise ValueError("mmdl.pysm serves full-sky maps only (map_dist must be None)")
        super().__init__(nside=int(nside), max_nside=max_nside)
        self.component, self.seed = component, int(seed)
        self.root, self.release = root, release or DEFAULT_RELEASE
        rows = seed_rows(open_catalog(root), self.release, self.seed, component)  # ValueError if absent
        self.stored = sorted(set(rows.pixelization))
        self.source_pixelization = "car" if "car" in self.stored else self.stored[0]
        self._maps = None

    # ------------------------------------------------------------------ inputs, read on first use

    def _stored_healpix(self) -> bool:
        """Whether the store holds this seed's HEALPix maps as served: RING, equatorial, at ``nside``."""
        if "healpix" not in self.stored:
            return False
        axis, labels = component_axis(self.component)
        first = open_stored(self.root, self.release, self.seed, self.component,
                            labels[0] if axis == "freq" else None, labels[0] if axis == "stokes" else None,
                            "healpix")
        geom = MapGeometry.from_attrs(first.attrs["geometry"])
        return geom.nside == self.nside and geom.ordering == "RING" and geom.coordsys == "C"

    def _smooth(self, comp, frequency=None, stokes="T") -> dict:
        """{stokes: map} [uK_CMB] of a smooth component at ``nside`` (RING): the stored HEALPix maps
        when they are at ``nside``, else converted from CAR (:mod:`mmdl.convert`, as ``open_product``
        does), else (HEALPix stored at another nside) re-synthesised from healpy's alm of the stored
        maps at the lower of the two band limits."""
        labels = list(stokes)
        if self._stored_healpix():
            return {s: open_stored(self.root, self.release, self.seed, comp, frequency,
                                   s if comp == "cmb" else None, "healpix").values.astype(np.float64)
                    for s in labels}
        if "car" in self.stored:
            options = ConversionOptions(nside=self.nside)
            return {s: converted_product(self.root, self.release, self.seed, comp, frequency,
                                         s if comp == "cmb" else None, source="car", target="healpix",
                                         options=options).values.astype(np.float64) for s in labels}
        maps = []
        for s in labels:
            da = open_stored(self.root, self.release, self.seed, comp, frequency,
                             s if comp == "cmb" else None, "healpix")
            geom = MapGeometry.from_attrs(da.attrs["geometry"])
            m = da.values.astype(np.float64)
            maps.append(hp.reorder(m, n2r=True) if geom.ordering == "NEST" else m)
        if geom.coordsys != "C":
            raise ValueError(f"seed {self.seed} is stored only as HEALPix in the {geom.coordsys} frame; "
                             "mmdl.pysm serves equatorial maps (store a CAR or an equatorial HEALPix copy)")
        lmax = min(3 * geom.nside, 3 * self.nside) - 1
        alm = hp.map2alm(np.array(maps) if len(maps) == 3 else maps[0], lmax=lmax, iter=3, pol=len(maps) == 3)
        out = np.atleast_2d(hp.alm2map(alm, self.nside, lmax=lmax, pol=len(maps) == 3))
        return dict(zip(labels, out))

    def maps(self) -> dict:
        """The inputs at ``nside``: {"T" [, "Q", "U"]} maps [uK_CMB] of the smooth components (tsz at
        148 GHz), or {"pixels", "flux"} of the sources: HEALPix pixel of each stored source pixel and
        its flux [Jy] at the six frequencies (n, 6)."""
        if self._maps is None:
            if self.component == "cmb":
                self._maps = self._smooth("cmb", stokes="TQU")
            elif self.component == "ksz":
                self._maps = self._smooth("ksz")
            elif self.component == "tsz":
                self._maps = self._smooth("tsz", products.REFERENCE_FREQUENCY_GHZ)
            else:
                self._maps = self._source_pixels()
        return self._maps

    def _source_pixels(self) -> dict:
        arrays = [open_product(self.seed, self.component, nu, self.source_pixelization, None, self.root,
                               self.release) for nu in products.FREQUENCIES_GHZ]
        geom = MapGeometry.from_attrs(arrays[0].attrs["geometry"])
        to_jysr = np.array([uk_to_jysr(nu) for nu in products.FREQUENCIES_GHZ])
        pixels, fluxes = [], []
        n, step = geom.shape[0], BLOCK_ROWS if geom.pixelization == "car" else 1000 * BLOCK_ROWS
        for a in range(0, n, step):
            b = min(a + step, n)
            block = np.stack([np.asarray(x[a:b].values, np.float64) for x in arrays], axis=-1)
            where = np.nonzero((block != 0).any(axis=-1))
            if geom.pixelization == "car":
                dec = row_dec(geom.shape, geom.wcs, np.arange(a, b))[where[0]]
                ra = col_ra(geom.shape, geom.wcs)[where[1]]
                area = row_pixel_area(geom.shape, geom.wcs, np.arange(a, b))[where[0]]
                pix = hp.ang2pix(self.nside, np.pi / 2 - dec, np.mod(ra, 2 * np.pi))
            else:
                theta, phi = hp.pix2ang(geom.nside, a + where[0], nest=geom.ordering == "NEST")
                area = np.full(len(theta), hp.nside2pixarea(geom.nside))
                pix = hp.ang2pix(self.nside, theta, phi)
            pixels.append(pix)
            fluxes.append(block[where] * to_jysr * area[:, None])
        return {"pixels": np.concatenate(pixels), "flux": np.concatenate(fluxes)}

    # ------------------------------------------------------------------ emission

    def source_flux(self, nu_ghz: float) -> np.ndarray:
        """The flux [Jy] of every stored source pixel at ``nu_ghz`` (see the module docstring)."""
        table = np.asarray(products.FREQUENCIES_GHZ, float)
        k = int(np.clip(np.searchsorted(table, nu_ghz, side="right") - 1, 0, len(table) - 2))
        t = np.log(nu_ghz / table[k]) / np.log(table[k + 1] / table[k])
        flux = self.maps()["flux"]
        s0, s1 = flux[:, k], flux[:, k + 1]
        positive = (s0 > 0) & (s1 > 0)
        out = np.maximum((1 - t) * s0 + t * s1, 0.0)
        out[positive] = np.exp((1 - t) * np.log(s0[positive]) + t * np.log(s1[positive]))
        return out

    def emission_rj(self, nu_ghz: float) -> np.ndarray:
        """The temperature map at one frequency [uK_RJ], (npix,) float64."""
        to_rj = (1 * u.uK_CMB).to_value(u.uK_RJ, equivalencies=u.cmb_equivalencies(nu_ghz * u.GHz))
        if self.component in ("cib", "radio"):
            m = self.maps()
            npix = hp.nside2npix(self.nside)
            flux = np.bincount(m["pixels"], self.source_flux(nu_ghz), minlength=npix)
            jysr = flux / hp.nside2pixarea(self.nside)
            return (jysr * u.Jy / u.sr).to_value(u.uK_RJ, equivalencies=u.cmb_equivalencies(nu_ghz * u.GHz))
        scale = float(tsz_ratio(nu_ghz)) if self.component == "tsz" else 1.0
        return self.maps()["T"] * (scale * to_rj)

    @u.quantity_input
    def get_emission(self, freqs: u.Quantity[u.GHz], weights=None) -> u.Quantity[u.uK_RJ]:
        """I, Q, U (3, npix) [uK_RJ] at ``freqs`` (one frequency, or a bandpass with ``weights`` in
        power units, top-hat if None; PySM's integration). ``ValueError`` outside 20-1000 GHz."""
        nu = np.atleast_1d(utils.check_freq_input(freqs)).astype(float)
        lo, hi = FREQUENCY_RANGE_GHZ
        if not np.isfinite(nu).all() or nu.min() < lo or nu.max() > hi:
            raise ValueError(f"mmdl.pysm serves {lo:g}-{hi:g} GHz; got {nu.min():g}-{nu.max():g} GHz")
        if weights is not None and np.shape(weights) != nu.shape:
            raise ValueError(f"weights has shape {np.shape(weights)}; the frequencies {nu.shape}")
        out = np.zeros((3, hp.nside2npix(self.nside)))
        if self.component in ("ksz", "cmb"):  # blackbody: constant in uK_CMB, converted over the band
            factor = utils.bandpass_unit_conversion(nu * u.GHz, weights, output_unit=u.uK_RJ,
                                                    input_unit=u.uK_CMB).value
            for i, s in enumerate("TQU" if self.component == "cmb" else "T"):
                out[i] = self.maps()[s] * factor
        else:
            norm = utils.normalize_weights(nu, None if weights is None else np.asarray(weights, float))
            for i, f in enumerate(nu):
                utils.trapz_step_inplace(nu, norm, i, self.emission_rj(f), out[0])
        return u.Quantity(out.astype(np.float32), unit=u.uK_RJ, copy=False)
