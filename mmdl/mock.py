"""A mock "S10-like" sky: the stand-in training sky of the demo model, and test data.

Not a simulation of the Universe: a seeded, cheap sky with the statistical traits the networks
must learn, on any CAR geometry (full sky or patch):

- kappa: a lognormal field, kappa = lam (exp(g - var_g / 2) - 1), whose C_L equals the shipped
  C_L^kk (the Gaussian g has the spectrum that the lognormal transform maps onto it). kappa >= -lam
  holds pixel by pixel before the full-sky projection back onto l <= lmax; after it the bound is no
  longer exact (the projection moved pixels by <= 0.03 on a 4' sky, whose minimum was -0.54 lam);
- haloes: Poisson draws in a few mass bins, dN/dM ~ M^-slope, tracing exp(b(M) g) with a bias that
  grows with mass;
- tsz: per halo the line-of-sight projection of a beta-model pressure profile (beta = 1,
  P ~ (1 + r^2 / r_c^2)^(-3/2), cut at r = 3 r_c; :func:`mmdl.sky.tsz.projected_beta_profile`)
  with FWHM 2 theta_c = theta(M) ~ M^(1/3) (1.9 theta_c after the cut) and integrated Compton
  Y ~ M^(5/3), painted in pixel space (:func:`paint_profiles`: each pixel its integral of the
  profile, no band limit), so y >= 0 and the map <= 0 at 148 GHz everywhere;
- ksz: a Gaussian field correlated with kappa plus a random-sign term per halo (tau v ~ M), painted
  with the same profile as its tSZ;
- cib / radio: point sources with power-law counts dN/dS ~ S^-gamma at 148 GHz, CIB many, faint and
  clustered (bias on g), radio rarer, brighter, weakly clustered; per-source spectral indices from the
  tabulated means and covariances give the fluxes at all six frequencies.

Maps are at 148 GHz in uK_CMB (kappa dimensionless); source maps are catalogue fluxes binned into
the pixel holding each source, so >= 0 at every frequency. The demo model was trained on the
previous mock, whose halo profiles were Gaussians filtered in harmonic space at lmax (they rang
to positive tSZ); it is retrained on this one separately. ``write_s10`` writes the sky in the S10
file layout (:mod:`mmdl.s10_layout`: HEALPix Jy/sr maps, catalogue text files) that
``mmdl.train.s10`` reads.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import healpy
import numpy as np
from pixell import curvedsky, enmap
from scipy.special import roots_legendre  # numpy's leggauss is O(n^3): hours at lmax 10000

from mmdl import products, s10_layout
from mmdl.catalog import commit
from mmdl.geometry import is_fullsky, row_pixel_area
from mmdl.sky import draw_spectral_indices, mjy_to_uk, theory_spectra, tsz_ratio, tsz_spectral_function
from mmdl.sky.sources import pixel_index
from mmdl.sky.spectra import white_alm
from mmdl.sky.spectral_index import SPECTRAL_INDEX_FREQUENCIES_GHZ
from mmdl.sky.tsz import projected_beta_area, projected_beta_profile
from mmdl.sky.units import T_CMB_K
from mmdl.store import GroupWriter, MapGeometry

FREQUENCIES = products.FREQUENCIES_GHZ  # catalogue flux columns, GHz
I148 = FREQUENCIES.index(148)
ARCMIN = np.pi / 180 / 60
DEG2_PER_SR = (180 / np.pi) ** 2
SEED_CODES = {"kappa": 11, "haloes": 12, "ksz": 13, "cib": 14, "radio": 15,
              "cib_index": 16, "radio_index": 17}


@dataclass(frozen=True)
class SourceModel:
    """Power-law counts dN/dS ~ S^-gamma for s_min <= S_148 <= s_max [mJy], density [deg^-2], bias on g."""

    density_deg2: float
    s_min_mjy: float
    s_max_mjy: float
    gamma: float
    bias: float


@dataclass(frozen=True)
class MockConfig:
    """Parameters of the mock sky (defaults tuned to S10-like pixel statistics at 0.5'-4')."""

    kappa_shift: float = 0.35  # lognormal shift lam: kappa >= -lam
    halo_density_deg2: float = 3.0  # haloes with m_min <= M <= m_max, per deg^2
    m_min: float = 3e13  # M_sun
    m_max: float = 2e15
    mass_slope: float = 2.0  # dN/dM ~ M^-slope
    mass_bins: int = 4
    halo_bias_1e14: float = 6.0  # bias on g at 1e14 M_sun, scaling as (M / 1e14)^0.3
    theta_1e14_arcmin: float = 2.0  # tsz/ksz profile FWHM (2 core radii, uncut) at 1e14 M_sun, ~ M^(1/3)
    profile_truncation: float = 3.0  # the profiles' pressure ends at r = 3 core radii
    y_1e14_arcmin2: float = 3e-5  # integrated Compton Y at 1e14 M_sun [arcmin^2], ~ M^(5/3)
    ksz_cluster_ratio: float = 0.25  # cluster |kSZ| / |tSZ_148| at 1e14 M_sun, ~ M^(-2/3)
    ksz_d3000_uk2: float = 1.5  # Gaussian kSZ D_l at l = 3000 [uK^2], D_l ~ (l / 3000)^0.3
    ksz_kappa_corr: float = 0.3  # correlation coefficient of Gaussian kSZ with g, per l
    cib: SourceModel = field(default_factory=lambda: SourceModel(300.0, 0.05, 300.0, 2.5, 1.5))
    radio: SourceModel = field(default_factory=lambda: SourceModel(20.0, 0.1, 3000.0, 2.0, 0.3))

    def record(self) -> dict:
        return asdict(self)


@dataclass
class Catalog:
    """Point sources: ra, dec [deg] (n,), flux [mJy] (n, 6) at ``FREQUENCIES``, indices (n, 5)."""

    ra: np.ndarray
    dec: np.ndarray
    flux: np.ndarray
    alpha: np.ndarray

    def __len__(self) -> int:
        return len(self.ra)


@dataclass
class MockSky:
    """Maps (ny, nx) at 148 GHz [uK_CMB; kappa dimensionless] on ``shape, wcs``; catalogues; haloes."""

    seed: int
    shape: tuple
    wcs: object
    lmax: int
    maps: dict
    catalogs: dict
    haloes: dict  # ra, dec [deg], mass [M_sun], theta_c [arcmin], tsz and ksz integrals [uK sr]
    config: MockConfig
    ksz_gaussian: np.ndarray | None = None  # the band-limited Gaussian part of ksz (ny, nx) [uK_CMB]

    def source_maps(self, component: str, flux_cut_mjy: float | None = None) -> np.ndarray:
        """``component`` ('cib'|'radio') at the six ``FREQUENCIES`` (6, ny, nx) [uK_CMB]; pixels whose
        summed 148 GHz flux exceeds ``flux_cut_mjy`` are zeroed at every frequency (the survey mask
        of the paper)."""
        cat = self.catalogs[component]
        pix = pixel_index(cat.ra, cat.dec, self.shape, self.wcs)
        n = self.shape[0] * self.shape[1]
        mjy = np.stack([np.bincount(pix, weights=cat.flux[:, i], minlength=n)
                        for i in range(len(FREQUENCIES))])
        mjy = mjy.reshape((len(FREQUENCIES),) + tuple(self.shape))
        if flux_cut_mjy is not None:
            mjy[:, mjy[I148] > flux_cut_mjy] = 0.0
        area = row_pixel_area(self.shape, self.wcs)[:, None]
        return np.stack([mjy_to_uk(mjy[i], nu, area) for i, nu in enumerate(FREQUENCIES)]).astype(np.float32)

    def source_map(self, component: str, nu_ghz: int = 148, flux_cut_mjy: float | None = None) -> np.ndarray:
        """One frequency of :meth:`source_maps` (ny, nx) [uK_CMB]."""
        return self.source_maps(component, flux_cut_mjy)[FREQUENCIES.index(int(nu_ghz))]

    def alm(self, component: str, lmax: int | None = None) -> np.ndarray:
        """alm (complex128) of a smooth map (kappa, ksz, tsz at 148 GHz); full-sky mocks only."""
        return _analyze(self.maps[component], self.shape, self.wcs, lmax or self.lmax)

    def harmonic_alm(self, component: str, lmax: int | None = None) -> np.ndarray | None:
        """alm of the band-limited part of a smooth map (kappa; the Gaussian kSZ; tSZ has none:
        None), the part that may be rotated in harmonic space; full-sky mocks only."""
        if component == "tsz":
            return None
        m = self.ksz_gaussian if component == "ksz" else self.maps[component]
        return _analyze(m, self.shape, self.wcs, lmax or self.lmax)

    def paint_haloes(self, ra_deg, dec_deg, shape, wcs) -> dict:
        """{"tsz", "ksz"}: the haloes' profiles (tSZ, and the cluster term of kSZ) painted at the
        positions ``ra_deg, dec_deg`` [deg] (the haloes' own, or rotated ones) on ``shape, wcs``
        [uK_CMB at 148 GHz], in pixel space (:func:`paint_profiles`)."""
        h = self.haloes
        tsz, ksz = paint_profiles(ra_deg, dec_deg, h["theta_c"], [h["tsz_int"], h["ksz_int"]], shape, wcs,
                                  self.config.profile_truncation)
        return {"tsz": tsz.astype(np.float32), "ksz": ksz.astype(np.float32)}

    def sources(self, component: str):
        """(ra, dec [deg], S_148 [mJy]) of 'cib' or 'radio' (the interface of
        ``mmdl.s10_layout.S10Inputs``)."""
        cat = self.catalogs[component]
        return cat.ra, cat.dec, cat.flux[:, I148]

    def network_maps(self, flux_cut_mjy: float = 7.0) -> np.ndarray:
        """(5, ny, nx) float32 in the network channel order, sources cut at ``flux_cut_mjy`` (148 GHz)."""
        out = np.empty((5,) + tuple(self.shape), np.float32)
        for c, name in enumerate(products.NETWORK_CHANNELS):
            if name in products.SOURCE_MAPS:
                out[c] = self.source_map(name, 148, flux_cut_mjy)
            else:
                out[c] = self.maps[name]
        return out


# ----------------------------------------------------------------------------- harmonic helpers

def legendre_table(lmax: int, mu: np.ndarray):
    """Yield (l, P_l(mu)) for l = 0..lmax by the three-term recurrence."""
    p0, p1 = np.ones_like(mu), mu.copy()
    yield 0, p0
    if lmax >= 1:
        yield 1, p1
    for ell in range(2, lmax + 1):
        p0, p1 = p1, ((2 * ell - 1) * mu * p1 - (ell - 1) * p0) / ell
        yield ell, p1


def lognormal_gaussian_cl(cl: np.ndarray, shift: float) -> np.ndarray:
    """C_l of the Gaussian g such that lam (exp(g - var/2) - 1) has spectrum ``cl`` (l = 0..lmax).

    xi(theta) = sum (2l+1)/(4 pi) C_l P_l; xi_g = ln(1 + xi / lam^2); C_l^g = 2 pi int xi_g P_l dmu,
    by Gauss-Legendre quadrature with 2 lmax + 2 nodes. Negative C_l^g (none for CMB-lensing-like
    spectra) are clipped to zero."""
    lmax = len(cl) - 1
    mu, w = roots_legendre(2 * lmax + 2)
    xi = np.zeros_like(mu)
    for ell, p in legendre_table(lmax, mu):
        xi += (2 * ell + 1) / (4 * np.pi) * cl[ell] * p
    xig = np.log1p(xi / shift**2)
    clg = np.empty(lmax + 1)
    for ell, p in legendre_table(lmax, mu):
        clg[ell] = 2 * np.pi * np.sum(w * xig * p)
    clg[:2] = 0.0
    return np.clip(clg, 0.0, None)


def _synthesize(alm, shape, wcs) -> np.ndarray:
    return np.asarray(curvedsky.alm2map(alm, enmap.zeros(shape, wcs, np.float64)))


def _analyze(m, shape, wcs, lmax) -> np.ndarray:
    return curvedsky.map2alm(enmap.ndmap(np.asarray(m, np.float64), wcs), lmax=lmax)


# ----------------------------------------------------------------------------- halo profiles

SUBPIXEL_STEP = 0.3  # sub-sample spacing <= this many core radii (and <= half a pixel)
STAMP_CHUNK = 1 << 22  # sub-samples evaluated at once


def _subsamples(shape, wcs, nsub: int):
    """Centres of the CAR grid refined nsub times: dec [rad] (ny nsub,), ra [rad] (nx nsub,), and each
    sub-row's area weight cos(dec) / its pixel row's mean cos(dec) (ny nsub,), so that the weights of a
    pixel's nsub x nsub sub-samples sum to nsub^2."""
    ny, nx = shape
    y = (np.arange(ny * nsub) + 0.5) / nsub - 0.5
    x = (np.arange(nx * nsub) + 0.5) / nsub - 0.5
    dec = enmap.pix2sky(shape, wcs, [y, np.zeros(len(y))])[0]
    ra = enmap.pix2sky(shape, wcs, [np.zeros(len(x)), x])[1]
    cos = np.cos(dec).reshape(ny, nsub)
    return dec, ra, (cos / cos.mean(axis=1, keepdims=True)).ravel()


def paint_profiles(ra_deg, dec_deg, theta_c_arcmin, integrals, shape, wcs,
                   x_max: float) -> np.ndarray:
    """Maps (k, ny, nx) of n haloes at (ra, dec) [deg] (n,): each the projected beta profile
    (:func:`mmdl.sky.tsz.projected_beta_profile`) of core radius theta_c [arcmin] (n,), truncated at
    x_max core radii and scaled so that its integral over the sky is ``integrals`` (k, n) [map unit sr].

    Pixel space, no band limit. A pixel holds its integral of the profile over its solid angle, divided
    by that solid angle: the area-weighted (cos dec) mean of nsub x nsub sub-samples on the CAR grid
    refined nsub times, nsub = ceil(pixel height / (SUBPIXEL_STEP theta_c)), at least 2 (doubled for
    a disc over a pole), the profile taken at each sub-sample's true angular distance from the halo
    (haversine). Only the sub-samples of the disc's bounding box are evaluated, so a halo costs
    ~ (2 x_max / SUBPIXEL_STEP)^2 of them at any pixel size; haloes are vectorised per stamp size.
    The flat-sky integral theta_c^2 :func:`projected_beta_area` normalises (the sphere's: < 1e-5 off
    for discs under a degree). On the full sky RA wraps and a disc over a pole takes whole rings; on a
    patch the part off the map is lost. (pixell's ``pointsrcs.sim_objects`` takes the profile at pixel
    centres only, which misses a profile narrower than a pixel.)"""
    shape = tuple(shape[-2:])
    ny, nx = shape
    full = is_fullsky(shape, wcs)
    integrals = np.atleast_2d(np.asarray(integrals, np.float64))
    ra, dec = np.radians(np.asarray(ra_deg, float)), np.radians(np.asarray(dec_deg, float))
    theta_c = np.asarray(theta_c_arcmin, float) * ARCMIN
    ddec, dra = np.radians(abs(wcs.wcs.cdelt[1])), np.radians(abs(wcs.wcs.cdelt[0]))
    radius = x_max * theta_c
    over_pole = np.abs(dec) + radius >= np.pi / 2  # the (dec, ra) grid is polar there: twice as fine
    nsub = np.maximum(np.ceil(ddec / (SUBPIXEL_STEP * theta_c)), 2).astype(np.int64) * (1 + over_pole)
    # halo in sub-sample coordinates; stamp half-sizes [sub-samples] that hold the disc of radius
    # x_max theta_c: rows from the radius, columns from the cap's RA half-width asin(sin r / cos dec)
    pix = enmap.sky2pix(shape, wcs, np.array([dec, ra]))
    sy, sx = np.rint((pix + 0.5) * nsub - 0.5).astype(np.int64)
    if full:
        sx %= nx * nsub
    ky = (radius * nsub // ddec).astype(np.int64) + 1
    half_ra = np.arcsin(np.minimum(np.sin(radius) / np.maximum(np.cos(dec), 1e-300), 1.0))
    kx = np.where(over_pole, nx * nsub, np.minimum(half_ra * nsub // dra + 1, nx * nsub)).astype(np.int64)
    norm = 1.0 / (theta_c**2 * projected_beta_area(x_max))  # [sr^-1] per unit integral
    flat, weight, owner = [], [], []
    tables = {}
    groups, inverse = np.unique(np.stack([nsub, ky, kx]), axis=1, return_inverse=True)
    order = np.argsort(inverse.ravel(), kind="stable")
    for (ns, gy, gx), members in zip(groups.T, np.split(order, np.cumsum(np.bincount(inverse.ravel()))[:-1]),
                                     strict=True):
        if ns not in tables:
            tables[ns] = _subsamples(shape, wcs, int(ns))
        dec_s, ra_s, w_s = tables[ns]
        nys, nxs = ny * ns, nx * ns
        dy = np.arange(-gy, gy + 1)
        dx = np.arange(nxs) - nxs // 2 if full and 2 * gx + 1 >= nxs else np.arange(-gx, gx + 1)
        chunks = min(len(members), -(-len(members) * len(dy) * len(dx) // STAMP_CHUNK))
        for h in np.array_split(members, chunks):
            rows, cols = sy[h, None] + dy, sx[h, None] + dx  # (m, Ry), (m, Rx) sub-sample indices
            ok = ((rows >= 0) & (rows < nys))[:, :, None] & ((cols >= 0) & (cols < nxs) | full)[:, None, :]
            wrapped = cols % nxs if full else np.clip(cols, 0, nxs - 1)
            a = np.sin(0.5 * (dec_s[np.clip(rows, 0, nys - 1)] - dec[h, None])) ** 2
            c = np.cos(dec_s[np.clip(rows, 0, nys - 1)]) * np.cos(dec[h, None])
            b = np.sin(0.5 * (ra_s[wrapped] - ra[h, None])) ** 2
            x = 2 * np.arcsin(np.sqrt(np.minimum(a[:, :, None] + c[:, :, None] * b[:, None], 1.0)))
            f = projected_beta_profile(x / theta_c[h, None, None], x_max) * ok
            f *= (w_s[np.clip(rows, 0, nys - 1)] * norm[h, None] / ns**2)[:, :, None]
            # sum the sub-samples into the stamp's pixels, then place those on the map
            py, px = rows // ns, cols // ns  # pixel rows, columns (unwrapped)
            ly, lx = py - py[:, :1], px - px[:, :1]
            npy, npx = int(ly.max()) + 1, int(lx.max()) + 1
            local = (np.arange(len(h))[:, None, None] * npy + ly[:, :, None]) * npx + lx[:, None, :]
            value = np.bincount(local.ravel(), f.ravel(), minlength=len(h) * npy * npx)
            gy, gx = py[:, :1] + np.arange(npy), px[:, :1] + np.arange(npx)
            gx = gx % nx if full else gx
            keep = (value > 0).reshape(len(h), npy, npx)
            flat.append((gy[:, :, None] * nx + gx[:, None, :])[keep])
            weight.append(value[keep.ravel()])
            owner.append(np.broadcast_to(h[:, None, None], keep.shape)[keep])
    flat, owner = (np.concatenate(v).astype(np.int64) if v else np.zeros(0, np.int64) for v in (flat, owner))
    weight = np.concatenate(weight) if weight else np.zeros(0)
    pixels, index = np.unique(flat, return_inverse=True)
    out = np.zeros((len(integrals), ny * nx))
    for i, amp in enumerate(integrals):
        out[i, pixels] = np.bincount(index, weights=weight * amp[owner], minlength=len(pixels))
    return out.reshape((len(integrals),) + shape)


# ----------------------------------------------------------------------------- point processes

def pixel_positions(iy: np.ndarray, ix: np.ndarray, shape, wcs, rng: np.random.Generator):
    """(ra, dec) [deg] uniform within CAR pixels (iy, ix)."""
    y = iy + rng.uniform(-0.5, 0.5, len(iy))
    x = ix + rng.uniform(-0.5, 0.5, len(ix))
    dec, ra = enmap.pix2sky(shape, wcs, np.array([y, x]))
    return np.mod(np.degrees(ra), 360.0), np.degrees(dec)


def poisson_points(weight: np.ndarray, mean_per_pixel: np.ndarray, rng: np.random.Generator):
    """Pixel indices (iy, ix), repeated per point, of Poisson draws with mean ``mean_per_pixel * weight``."""
    counts = rng.poisson(np.asarray(mean_per_pixel * weight, np.float64))
    flat = np.flatnonzero(counts)
    idx = np.repeat(flat, counts.ravel()[flat])
    return np.unravel_index(idx, weight.shape)


def power_law_fluxes(n: int, model: SourceModel, rng: np.random.Generator) -> np.ndarray:
    """n fluxes [mJy] with dN/dS ~ S^-gamma on [s_min, s_max] (inverse CDF)."""
    a = 1.0 - model.gamma
    lo, hi = model.s_min_mjy**a, model.s_max_mjy**a
    return (lo + rng.uniform(size=n) * (hi - lo)) ** (1.0 / a)


def _tracer_weight(g: np.ndarray, var_g: float, bias: float) -> np.ndarray:
    """exp(b g - b^2 var / 2): a positive tracer field of mean one."""
    return np.exp(bias * g - 0.5 * bias**2 * var_g)


# ----------------------------------------------------------------------------- the sky

def mock_sky(seed: int, shape, wcs, lmax: int, config: MockConfig | None = None) -> MockSky:
    """Draw the mock sky for ``seed`` on a CAR geometry: kappa and the Gaussian kSZ band-limited at
    ``lmax``, the halo terms (tSZ, cluster kSZ) painted in pixel space, the sources binned.

    Every piece has its own stream, ``SeedSequence([seed, code])``, so e.g. the CIB of a seed does
    not change when the halo model does."""
    cfg = config or MockConfig()
    shape = tuple(shape[-2:])

    def rng(name):
        return np.random.default_rng(np.random.SeedSequence([int(seed), SEED_CODES[name]]))

    # kappa: lognormal with the shipped C_L^kk
    clkk = theory_spectra(lmax)["kk"]
    clg = lognormal_gaussian_cl(clkk, cfg.kappa_shift)
    ell = np.arange(lmax + 1)
    var_g = float(np.sum((2 * ell + 1) / (4 * np.pi) * clg))
    white = white_alm(rng("kappa"), lmax)
    g = _synthesize(curvedsky.almxfl(white, np.sqrt(clg)), shape, wcs)
    kappa = cfg.kappa_shift * np.expm1(g - 0.5 * var_g)
    if is_fullsky(shape, wcs):  # back onto l <= lmax, like every smooth map here
        kappa = _synthesize(_analyze(kappa, shape, wcs, lmax), shape, wcs)

    area = row_pixel_area(shape, wcs)[:, None] * np.ones((1, shape[1]))
    area_deg2 = area * DEG2_PER_SR

    # haloes per mass bin
    r = rng("haloes")
    edges = np.geomspace(cfg.m_min, cfg.m_max, cfg.mass_bins + 1)
    a = 1.0 - cfg.mass_slope
    frac = (edges[1:] ** a - edges[:-1] ** a) / (cfg.m_max**a - cfg.m_min**a)
    halo_ra, halo_dec, halo_m, halo_v = [], [], [], []
    for b in range(cfg.mass_bins):
        m_mid = np.sqrt(edges[b] * edges[b + 1])
        bias = cfg.halo_bias_1e14 * (m_mid / 1e14) ** 0.3
        iy, ix = poisson_points(_tracer_weight(g, var_g, bias), cfg.halo_density_deg2 * frac[b] * area_deg2,
                                r)
        u = r.uniform(size=len(iy))
        lo, hi = edges[b] ** a, edges[b + 1] ** a
        ra, dec = pixel_positions(iy, ix, shape, wcs, r)
        halo_ra.append(ra)
        halo_dec.append(dec)
        halo_m.append((lo + u * (hi - lo)) ** (1.0 / a))
        halo_v.append(r.standard_normal(len(iy)))
    halo_ra, halo_dec, mass, v = (np.concatenate(x) for x in (halo_ra, halo_dec, halo_m, halo_v))
    # integrated signal per halo [uK sr], painted with the projected beta profile in pixel space
    y_sr = cfg.y_1e14_arcmin2 * ARCMIN**2 * (mass / 1e14) ** (5 / 3)
    t_int = float(tsz_spectral_function(148)) * T_CMB_K * 1e6 * y_sr
    k_int = cfg.ksz_cluster_ratio * np.abs(t_int) * (mass / 1e14) ** (-2 / 3) * v
    theta_c = 0.5 * cfg.theta_1e14_arcmin * (mass / 1e14) ** (1 / 3)  # uncut FWHM = 2 core radii
    tsz, ksz_clusters = paint_profiles(halo_ra, halo_dec, theta_c, [t_int, k_int], shape, wcs,
                                       cfg.profile_truncation)

    # Gaussian kSZ, correlated with g per multipole
    d = cfg.ksz_d3000_uk2 * (np.maximum(ell, 1) / 3000.0) ** 0.3
    clksz = np.where(ell >= 2, 2 * np.pi * d / np.maximum(ell * (ell + 1), 1), 0.0)
    rho = cfg.ksz_kappa_corr
    own = white_alm(rng("ksz"), lmax)
    ksz_alm = curvedsky.almxfl(rho * white + np.sqrt(1 - rho**2) * own, np.sqrt(clksz))
    ksz_gaussian = _synthesize(ksz_alm, shape, wcs)
    ksz = ksz_gaussian + ksz_clusters

    catalogs = {}
    for comp in products.SOURCE_MAPS:
        model = getattr(cfg, comp)
        rs = rng(comp)
        iy, ix = poisson_points(_tracer_weight(g, var_g, model.bias), model.density_deg2 * area_deg2, rs)
        ra, dec = pixel_positions(iy, ix, shape, wcs, rs)
        s148 = power_law_fluxes(len(ra), model, rs)
        alpha = draw_spectral_indices(len(ra), comp, rng(f"{comp}_index"))
        catalogs[comp] = Catalog(ra, dec, fluxes_at_all_frequencies(s148, alpha), alpha)

    maps = {"kappa": kappa.astype(np.float32), "ksz": ksz.astype(np.float32), "tsz": tsz.astype(np.float32)}
    sky = MockSky(seed=int(seed), shape=shape, wcs=wcs, lmax=int(lmax), maps=maps, catalogs=catalogs,
                  haloes={"ra": halo_ra, "dec": halo_dec, "mass": mass, "theta_c": theta_c,
                          "tsz_int": t_int, "ksz_int": k_int},
                  config=cfg, ksz_gaussian=ksz_gaussian.astype(np.float32))
    for comp in products.SOURCE_MAPS:
        maps[comp] = sky.source_map(comp)  # 148 GHz, no cut
    return sky


def fluxes_at_all_frequencies(s148: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """(n, 6) fluxes at ``FREQUENCIES`` from 148 GHz fluxes and index vectors (n, 5) [same unit]."""
    out = np.empty((len(s148), len(FREQUENCIES)), np.float64)
    for i, nu in enumerate(FREQUENCIES):
        out[:, i] = (s148 if nu == 148
                     else s148 * (nu / 148) ** alpha[:, SPECTRAL_INDEX_FREQUENCIES_GHZ.index(nu)])
    return out


# ----------------------------------------------------------------------------- S10 layout

def write_s10(sky: MockSky, directory, nside: int | None = None) -> Path:
    """Write ``sky`` (full sky) in the S10 layout (:mod:`mmdl.s10_layout`): kappa, ksz, tsz at 148 GHz
    as HEALPix RING maps through alm at ``sky.lmax`` (nside: the smallest power of 2 with
    lmax <= 1.5 nside, unless given), and the catalogues as text, so the S10 loader's conventions
    give back the mock's own values: the catalogues exactly, the smooth maps band-limited at lmax
    (the halo terms too, which the mock paints in pixel space, so the files' tSZ rings above zero as
    any alm round trip does)."""
    if not is_fullsky(sky.shape, sky.wcs):
        raise ValueError("write_s10 needs a full-sky mock (S10 files are full-sky HEALPix maps)")
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    nside = nside or 2 ** int(np.ceil(np.log2(max(sky.lmax / 1.5, 1))))  # lmax <= 1.5 nside
    for comp in products.SMOOTH_FIELDS:
        alm = _analyze(sky.maps[comp], sky.shape, sky.wcs, sky.lmax)
        s10_layout.write_map(out, comp, healpy.alm2map(alm, nside, lmax=sky.lmax))
    for comp in products.SOURCE_MAPS:
        cat = sky.catalogs[comp]
        s10_layout.write_catalogs(out, comp, cat.ra, cat.dec, cat.flux, f"mmdl mock sky, seed {sky.seed}")
    return out


# ----------------------------------------------------------------------------- the store

MOCK_RELEASE = "mock"
MOCK_COMPONENTS = products.NETWORK_CHANNELS  # the training sky's components


def store_mock(sky: MockSky, root=None, release: str = MOCK_RELEASE, flux_cut_mjy: float = 7.0,
               force: bool = False):
    """Write ``sky`` into the store as a realization of ``release`` (default 'mock'): kappa, ksz and,
    at the six frequencies, tsz (f(nu) scaling), cib and radio (catalogue fluxes, pixels above
    ``flux_cut_mjy`` at 148 GHz zeroed at every frequency), staged, verified and catalogued like
    ``mmdl generate``'s products, so every reader (``open_product``, ``mmdl report``) takes it."""
    geom = MapGeometry.car(sky.shape, sky.wcs)
    attrs = {"mock": {"seed": sky.seed, "lmax": sky.lmax, "config": sky.config.record(),
                      "flux_cut_mjy_148": flux_cut_mjy},
             "model": {"name": "mock sky", "trained_on": "none: mmdl.mock, not a network"}}
    writer = GroupWriter(root, release, sky.seed, geom, attrs=attrs, components=MOCK_COMPONENTS,
                         overwrite=force)
    try:
        sources = {c: sky.source_maps(c, flux_cut_mjy) for c in products.SOURCE_MAPS}
        for sl in geom.shard_slices():
            rows = sl[0]
            writer.write("kappa", sky.maps["kappa"][rows], rows=rows)
            writer.write("ksz", sky.maps["ksz"][rows], rows=rows)
            for i, nu in enumerate(FREQUENCIES):
                writer.write("tsz", sky.maps["tsz"][rows] * np.float32(tsz_ratio(nu)), index=i, rows=rows)
                for c in products.SOURCE_MAPS:
                    writer.write(c, sources[c][i][rows], index=i, rows=rows)
        path = writer.commit()
    except BaseException:
        writer.abort()
        raise
    commit(root, release, sky.seed, "car", components=list(MOCK_COMPONENTS),
           provenance={"source": "mmdl.mock", "lmax": sky.lmax})
    return path
