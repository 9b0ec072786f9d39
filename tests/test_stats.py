"""Validation statistics against known truths: input spectra, analytic Gaussian Minkowski functionals,
analytic PDFs, known power-law counts, analytic bispectra, a known lensing field, the Knox formula."""

import itertools

import healpy as hp
import numpy as np
import pytest
from pixell import curvedsky, enmap
from scipy import stats as sps

from mmdl import geometry
from mmdl import stats as S

RES = 16.0  # arcmin, full sky (675, 1350)
LMAX = 300


def knox_sigma(cl, ell, dl, fsky=1.0):
    return cl * np.sqrt(2.0 / ((2 * ell + 1) * dl * fsky))


@pytest.fixture(scope="module")
def car():
    return geometry.fullsky_geometry(RES)


def theory(lmax=LMAX):
    ell = np.arange(lmax + 1.0)
    cl = np.zeros(lmax + 1)
    cl[2:] = 1e3 * (ell[2:] / 100.0) ** -2.5 + 1.0
    return cl


# ----------------------------------------------------------------------------- power spectra

def test_car_power_spectrum_recovers_input_cl(car):
    shape, wcs = car
    cl = theory()
    alm = curvedsky.rand_alm(cl, lmax=LMAX, seed=3)
    m = curvedsky.alm2map(alm, enmap.zeros(shape, wcs))
    got = S.power_spectrum(m, lmax=LMAX)
    # exact against healpy on the input alm (the map is band-limited, CAR quadrature is exact)
    np.testing.assert_allclose(got[2:], hp.alm2cl(alm)[2:], rtol=1e-6)
    # and the input C_ell within sampling error
    edges = np.arange(10, LMAX + 1, 20)
    lc, gb = S.bin_spectrum(got, edges)
    _, tb = S.bin_spectrum(cl, edges)
    pull = (gb - tb) / knox_sigma(tb, lc, 20)
    assert np.all(np.abs(pull) < 4) and np.mean(pull**2) < 2.5


def test_healpix_power_spectrum_and_cross_correlation():
    nside, lmax = 128, 250
    cl = theory(lmax)
    rng_seed = np.random.default_rng(5)
    np.random.seed(int(rng_seed.integers(1 << 30)))
    a = hp.synalm(cl, lmax=lmax)
    b = hp.synalm(cl, lmax=lmax)
    r_true = 0.6
    m1 = hp.alm2map(a, nside)
    m2 = hp.alm2map(hp.almxfl(a, [r_true] * (lmax + 1)) + hp.almxfl(b, [np.sqrt(1 - r_true**2)] * (lmax + 1)), nside)
    out = S.spectra({"a": m1, "b": m2}, lmax=200)
    edges = np.arange(10, 201, 20)
    lc, gb = S.bin_spectrum(out[("a", "a")], edges)
    _, tb = S.bin_spectrum(cl[:201], edges)
    assert np.all(np.abs((gb - tb) / knox_sigma(tb, lc, 20)) < 4)
    r = S.cross_correlation(*(S.bin_spectrum(out[k], edges)[1] for k in (("a", "b"), ("a", "a"), ("b", "b"))))
    # sampling error of r per bin ~ (1 - r^2) / sqrt(N_modes)
    assert np.all(np.abs(r - r_true) < 4 * (1 - r_true**2) / np.sqrt((2 * lc + 1) * 20))


def test_masked_spectrum_is_corrected_by_fsky(car):
    shape, wcs = car
    cl = theory()
    m = curvedsky.alm2map(curvedsky.rand_alm(cl, lmax=LMAX, seed=4), enmap.zeros(shape, wcs))
    dec = geometry.row_dec(shape, wcs)
    mask = np.broadcast_to((0.5 * (1 + np.tanh(np.degrees(dec) / 5)))[:, None], shape)  # smooth half sky
    got = S.power_spectrum(m, lmax=LMAX, mask=mask)
    lc, gb = S.bin_spectrum(got, np.arange(50, LMAX + 1, 25))
    _, tb = S.bin_spectrum(cl, np.arange(50, LMAX + 1, 25))
    assert np.all(np.abs(gb / tb - 1) < 5 * np.sqrt(2 / ((2 * lc + 1) * 25 * 0.5)))


def test_flat_power_spectrum_of_a_pixell_gaussian_patch():
    shape, wcs = geometry.patch_geometry([[-5, 0], [5, 10]], 2.0)
    ell = np.arange(20000.0)
    ps = np.zeros_like(ell)
    ps[2:] = 1e-3 * (ell[2:] / 1000.0) ** -2
    m = enmap.rand_map(shape, wcs, ps[None, None], seed=1)
    edges = np.linspace(300, 5000, 12)
    _lc, got, n = S.flat_power_spectrum(m, edges=edges)
    lmod = enmap.modlmap(shape, wcs)  # pixell's own |l| grid
    want = np.array([np.interp(lmod[(lmod >= a) & (lmod < b)], ell, ps).mean() for a, b in itertools.pairwise(edges)])
    pull = (got - want) / (want * np.sqrt(2 / n))  # n counts both l and -l: conservative
    assert np.all(np.abs(pull) < 4)


# ----------------------------------------------------------------------------- one-point PDF

def test_one_point_pdf_of_gaussian_and_exponential_maps(car):
    shape, wcs = car
    rng = np.random.default_rng(0)
    g = enmap.ndmap(3.0 + 2.0 * rng.standard_normal(shape), wcs)
    x, p = S.one_point_pdf(g, bins=np.linspace(-4, 4, 33), subtract_mean=True)
    want = sps.norm.pdf(x)
    err = np.sqrt(want / (g.size * 0.25)) + 1e-4
    assert np.all(np.abs(p - want) < 5 * err)
    e = enmap.ndmap(rng.exponential(5.0, shape), wcs)  # std = 5: unit-variance values are Exp(1)
    x, p = S.one_point_pdf(e, bins=np.linspace(0, 6, 25))
    want = (sps.expon.cdf(np.linspace(0, 6, 25)[1:]) - sps.expon.cdf(np.linspace(0, 6, 25)[:-1])) / 0.25
    assert np.all(np.abs(p - want) < 5 * np.sqrt(want / (e.size * 0.25)) + 2e-3)
    d = S.pdf_distances(np.linspace(0, 6, 25), p, want)
    assert d["ks"] < 0.01 and d["l1"] < 0.02


# ----------------------------------------------------------------------------- Minkowski functionals

def gaussian_field(n, smooth, seed):
    """Periodic isotropic Gaussian field (Gaussian-smoothed white noise) and its exact gradient rms."""
    rng = np.random.default_rng(seed)
    k = 2 * np.pi * np.fft.fftfreq(n)
    ky, kx = np.meshgrid(k, k, indexing="ij")
    k2 = kx**2 + ky**2
    uk = np.fft.fft2(rng.standard_normal((n, n))) * np.exp(-k2 * smooth**2 / 2)
    uk[0, 0] = 0
    u = np.fft.ifft2(uk).real
    sigma1 = np.sqrt((k2 * np.abs(uk) ** 2).sum()) / n**2  # Parseval: <|grad u|^2>, spectral derivative
    return u, sigma1


def test_minkowski_functionals_of_gaussian_fields_match_analytic():
    t = np.linspace(-3, 3, 13)
    acc = {k: [] for k in ("F", "U", "chi")}
    want = {k: [] for k in ("F", "U", "chi")}
    for seed in range(4):
        u, s1 = gaussian_field(512, 3.0, seed)
        mf = S.minkowski_functionals(u, t, pixel_size=0.5, periodic=True)  # pixel 0.5': U per deg
        g = S.gaussian_minkowski(t, 1.0, s1 / u.std() / (0.5 / 60))       # gradient per deg
        for k, values in acc.items():
            values.append(mf[k])
            want[k].append(g[k])
    # systematic offsets measured over 16 such fields: F < 0.1%, U -0.5%, chi < 1.5% of the peak
    for k, tol in (("F", 0.01), ("U", 0.02), ("chi", 0.04)):
        got, exp = np.mean(acc[k], 0), np.mean(want[k], 0)
        assert np.max(np.abs(got - exp)) / np.max(np.abs(exp)) < tol, k


def test_minkowski_of_a_single_disc():
    # one disc of radius 20 px: F = area fraction, U = its circumference per area, chi = 1 per area
    n, r = 128, 20.0
    y, x = np.mgrid[:n, :n] - n / 2 + 0.5
    u = r - np.hypot(x, y)
    mf = S.minkowski_functionals(u, [0.0], normalise=None)
    area = (n - 1) ** 2
    assert abs(mf["F"][0] - np.pi * r**2 / n**2) < 0.01
    assert abs(mf["U"][0] * area / (2 * np.pi * r) - 1) < 0.01
    assert round(mf["chi"][0] * area) == 1


def test_minkowski_tiles_average_over_the_equator(car):
    shape, wcs = car
    ell = np.arange(1001.0)
    cl = np.exp(-(ell * 10 * np.pi / 180 / 60) ** 2 / 2)  # smooth at 10' ~ one pixel: just a run
    m = curvedsky.alm2map(curvedsky.rand_alm(cl[:LMAX + 1], lmax=LMAX, seed=1), enmap.zeros(shape, wcs))
    out = S.minkowski_tiles(m, np.linspace(-2, 2, 5), tile=32, n_tiles=20, normalise="std")
    assert out["n_tiles"] == 20 and out["F"].shape == (5,)
    np.testing.assert_allclose(out["F"], 0.5 * sps.norm.sf(np.linspace(-2, 2, 5)) * 2, atol=0.06)


# ----------------------------------------------------------------------------- source counts

def test_source_counts_recover_a_power_law(car):
    shape, wcs = car
    rng = np.random.default_rng(2)
    alpha, smin, nsrc = 2.5, 0.2, 60000
    flux = smin * (1 - rng.random(nsrc)) ** (-1 / (alpha - 1))  # dN/dS ~ S^-alpha above smin
    flux = flux[flux < 7.0]
    from mmdl.sky.units import mjy_to_uk

    area = enmap.pixsizemap(shape, wcs)  # pixell's own pixel areas
    pix = rng.choice(shape[0] * shape[1], size=len(flux), replace=False)
    m = np.zeros(shape)
    m.flat[pix] = mjy_to_uk(flux, 148, area.flat[pix])
    edges = np.geomspace(0.2, 7.0, 12)
    s, dnds, _per_bin, n = S.source_counts(enmap.ndmap(m, wcs), edges)
    sky_deg2 = 4 * np.pi * (180 / np.pi) ** 2
    norm = nsrc * (alpha - 1) * smin ** (alpha - 1) / sky_deg2  # A in dN/dS = A S^-alpha [deg^-2 mJy^-1]
    want = norm * (edges[:-1] ** (1 - alpha) - edges[1:] ** (1 - alpha)) / (alpha - 1) / np.diff(edges)
    ok = n > 0
    assert np.all(np.abs(dnds[ok] / want[ok] - 1) < 4 / np.sqrt(n[ok]))
    assert n.sum() == len(flux)
    slope = np.polyfit(np.log(s[ok]), np.log(dnds[ok]), 1)[0]
    assert abs(slope + alpha) < 0.05
