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
    m2 = hp.alm2map(hp.almxfl(a, [r_true] * (lmax + 1)) + hp.almxfl(b, [np.sqrt(1 - r_true**2)] * (lmax + 1)),
                    nside)
    out = S.all_spectra({"a": m1, "b": m2}, lmax=200)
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
    want = np.array([np.interp(lmod[(lmod >= a) & (lmod < b)], ell, ps).mean()
                     for a, b in itertools.pairwise(edges)])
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
    # a mask (the northern sky) keeps the density: counts and area both halve
    north = np.broadcast_to((geometry.row_dec(shape, wcs) > 0)[:, None], shape)
    _, dnds_n, _, n_n = S.source_counts(enmap.ndmap(m, wcs), edges, mask=north)
    assert abs(n_n.sum() / n.sum() - 0.5) < 4 * 0.5 / np.sqrt(n.sum())
    assert np.all(np.abs(dnds_n[ok] / want[ok] - 1) < 4 / np.sqrt(np.maximum(n_n[ok], 1)))


# ----------------------------------------------------------------------------- bispectrum

def _legendre_sums(edges, lmax, weights, mu):
    """sum_{l in b} w_l (2l+1) P_l(mu) per bin, by scipy (independent of mmdl's recurrence)."""
    from scipy.special import eval_legendre

    out = []
    for lo, hi in itertools.pairwise(edges):
        ells = np.arange(lo, hi)
        out.append(sum(weights[ell] * (2 * ell + 1) * eval_legendre(ell, mu) for ell in ells))
    return np.array(out)


def test_curved_bispectrum_gaussian_zero_and_local_type_amplitude():
    """Gaussian x: B consistent with zero (chi^2 with the Gaussian variance g sum h^2 C C C / N^2).
    Local type y = x + f (x^2 - <x^2>): B = 2 f (C1 C2 + C2 C3 + C1 C3), h^2-averaged over each bin
    triplet (leading order; f sigma = 0.05 keeps the f^3 term near 1%)."""
    shape, wcs = geometry.fullsky_geometry(8.0)
    lmax = 300
    ell = np.arange(lmax + 1.0)
    cl = np.zeros(lmax + 1)
    cl[2:] = (ell[2:] / 50.0) ** -2
    x = curvedsky.alm2map(curvedsky.rand_alm(cl, lmax=lmax, seed=7), enmap.zeros(shape, wcs))
    area = np.broadcast_to(geometry.row_pixel_area(shape, wcs)[:, None], shape)
    var = np.average(x**2, weights=area)
    f = 0.05 / np.sqrt(var)
    edges = np.array([10, 30, 50, 75, 100, 130, 160, 200, 250, 301])
    mu, wq = np.polynomial.legendre.leggauss(500)
    s0 = _legendre_sums(edges, lmax, np.ones(lmax + 1), mu)
    s1 = _legendre_sums(edges, lmax, cl, mu)
    rg = S.bispectrum(x, edges, lmax=lmax)
    rl = S.bispectrum(x + f * (x**2 - var), edges, lmax=lmax)
    tpl, v = [], []
    for a, b, c in rg["bins"]:
        n = np.sum(wq * s0[a] * s0[b] * s0[c]) / (8 * np.pi)
        g = 6 if a == b == c else (2 if a == b or b == c else 1)
        v.append(g * np.sum(wq * s1[a] * s1[b] * s1[c]) / (8 * np.pi) / n**2)
        tpl.append(2 * f * np.sum(wq * (s1[a] * s1[b] * s0[c] + s1[a] * s0[b] * s1[c]
                                        + s0[a] * s1[b] * s1[c]))
                   / (8 * np.pi) / n)
    tpl, v = np.array(tpl), np.array(v)
    np.testing.assert_allclose(rg["N"],
                               [np.sum(wq * s0[a] * s0[b] * s0[c]) / (8 * np.pi) for a, b, c in rg["bins"]],
                               rtol=1e-6)
    np.testing.assert_allclose(S.bispectrum_variance(cl, rg), v, rtol=1e-6)
    chi2 = np.mean(rg["B"] ** 2 / v)
    assert 0.6 < chi2 < 1.5, chi2
    amp = np.sum(rl["B"] * tpl / v) / np.sum(tpl**2 / v)
    err = 1 / np.sqrt(np.sum(tpl**2 / v))
    assert err < 0.05 and abs(amp - 1) < 3 * err, (amp, err)
    # the paper's 1-D view and the squeezed configuration run on the same map
    lc, bl = S.bin_by_l(rl, np.linspace(0, 520, 6))
    assert len(lc) == len(bl) > 3
    sq = S.squeezed_bispectrum(x + f * (x**2 - var), l1_bin=(30, 41), edges=edges[3:], lmax=lmax)
    assert sq["B"].shape == (len(edges) - 4,) and np.all(sq["N"] > 0)
    # squeezed local-type expectation (2 f C_l1 C_l dominates): positive and within 3 sigma of it
    s_short = _legendre_sums(np.array([30, 41]), lmax, np.ones(lmax + 1), mu)[0]
    c_short = _legendre_sums(np.array([30, 41]), lmax, cl, mu)[0]
    for i, (lo, hi) in enumerate(itertools.pairwise(edges[3:])):
        s0b = _legendre_sums(np.array([lo, hi]), lmax, np.ones(lmax + 1), mu)[0]
        s1b = _legendre_sums(np.array([lo, hi]), lmax, cl, mu)[0]
        n = np.sum(wq * s_short * s0b * s0b) / (8 * np.pi)
        want = 2 * f * np.sum(wq * (2 * c_short * s1b * s0b + s_short * s1b * s1b)) / (8 * np.pi) / n
        sig = np.sqrt(2 * np.sum(wq * c_short * s1b * s1b) / (8 * np.pi)) / n
        assert abs(sq["B"][i] - want) < 3 * sig + 0.1 * abs(want), (i, sq["B"][i], want, sig)


def test_flat_bispectrum_gaussian_zero_and_local_type_amplitude():
    n, ps = 512, 2.0
    d = ps * np.pi / 180 / 60
    k = 2 * np.pi * np.fft.fftfreq(n, d)
    kk = np.hypot(*np.meshgrid(k, k, indexing="ij"))
    p = np.where(kk > 0, (np.maximum(kk, 50) / 1000.0) ** -2, 0) * np.exp(-((kk / 4000) ** 2)) * 1e-3
    edges = np.array([200, 600, 1000, 1500, 2000, 2600, 3200])
    rng = np.random.default_rng(0)
    # analytic triangle sums by direct FFT of the band indicators and of P (the input spectrum)
    unit = [np.fft.ifft2(((kk >= lo) & (kk < hi)) * 1.0).real for lo, hi in itertools.pairwise(edges)]
    wp = [np.fft.ifft2(((kk >= lo) & (kk < hi)) * p).real for lo, hi in itertools.pairwise(edges)]
    area = (n * d) ** 2
    bg, bl = [], []
    for _ in range(2):
        x = np.fft.ifft2(np.fft.fft2(rng.standard_normal((n, n))) * np.sqrt(p) / d).real  # P(k) [sr]
        f = 0.05 / x.std()
        bg.append(S.flat_bispectrum(x, edges, pixel_size=ps))
        bl.append(S.flat_bispectrum(x + f * (x**2 - x.var()), edges, pixel_size=ps)["B"])
    tpl, v = [], []
    for a, b, c in bg[0]["bins"]:
        ntri = np.sum(unit[a] * unit[b] * unit[c])
        g = 6 if a == b == c else (2 if a == b or b == c else 1)
        v.append(g * area * np.sum(wp[a] * wp[b] * wp[c]) / (n**4 * ntri**2))
        tpl.append(2 * f * np.sum(wp[a] * wp[b] * unit[c] + wp[a] * unit[b] * wp[c] + unit[a] * wp[b] * wp[c])
                   / ntri)
    tpl, v = np.array(tpl), np.array(v) / 2  # two realizations averaged
    chi2 = np.mean(np.mean([r["B"] for r in bg], 0) ** 2 / v)
    assert 0.5 < chi2 < 1.7, chi2
    b = np.mean(bl, 0)
    amp = np.sum(b * tpl / v) / np.sum(tpl**2 / v)
    err = 1 / np.sqrt(np.sum(tpl**2 / v))
    assert err < 0.05 and abs(amp - 1) < 3 * err, (amp, err)


# ----------------------------------------------------------------------------- lensing reconstruction

def test_quadratic_estimator_cross_spectrum_matches_input_kappa():
    """CMB lensed by a known kappa (pixell lens_map, phi = 2 kappa / L^2 by pixell FFTs), paper noise and
    beam, l in [100, 3000]: C_L^{kappa_hat kappa} / C_L^{kappa kappa} is 1 within a few per cent."""
    from pixell import lensing

    from mmdl.sky import theory_spectra

    shape, wcs = geometry.patch_geometry([[-10, 0], [10, 20]], 2.0)
    th = theory_spectra(6000)
    edges = np.array([100, 200, 300, 450, 600, 800, 1000, 1300, 1600, 2000])
    ratios, crosses, norm = [], [], None
    for s in range(4):
        kap = enmap.rand_map(shape, wcs, th["kk"][None, None], seed=1 + s)
        lm = kap.modlmap()
        # kappa = -lap(phi)/2
        phi = enmap.ifft(enmap.fft(kap) * np.where(lm > 0, 2 / np.maximum(lm, 1) ** 2, 0)).real
        t = enmap.rand_map(shape, wcs, th["unlensed_tt"][None, None], seed=10 + s)
        obs = S.observe(lensing.lens_map(t, enmap.grad(phi), order=3), seed=s)
        kh, norm = S.reconstruct_kappa(enmap.ndmap(obs, wcs), th["lensed_tt"], norm=norm)
        lc, cross, auto = S.reconstruction_cross(kh, kap, edges)
        ratios.append(cross / auto)
        crosses.append(cross)
    # the sampling error from the reconstruction noise N0 = L^4 A / 4 (A: the estimator normalization)
    from mmdl.stats.spectra import bin_2d, flat_lgrid

    _, _, lmod = flat_lgrid(shape, (2.0, 2.0))
    _, n0, nmodes = bin_2d(lmod**4 * norm / 4, lmod, edges)
    sig = np.sqrt((auto + n0) / auto / (nmodes / 2) / len(ratios))
    r = np.mean(ratios, 0)
    assert np.all(np.abs(r - 1) < 4 * sig), (r, sig)
    w = 1 / sig**2
    amp = np.sum(r * w) / np.sum(w)
    assert abs(amp - 1) < 0.03, amp
    ckk = np.interp(lc, np.arange(len(th["kk"])), th["kk"])
    assert abs(np.sum(np.mean(crosses, 0) / ckk * w) / np.sum(w) - 1) < 0.05


def test_foreground_bias_is_percent_of_clean_cross():
    np.testing.assert_allclose(S.foreground_bias([1.1, 0.95], [1.0, 1.0]), [10.0, -5.0])


# ----------------------------------------------------------------------------- realization scatter

def test_knox_scatter_of_gaussian_realizations_matches_the_formula():
    shape, wcs = geometry.fullsky_geometry(120.0)  # 2-degree full sky: band-limited maps, exact quadrature
    lmax, nreal = 40, 120
    cl = theory(lmax)
    cls = np.array([S.power_spectrum(curvedsky.alm2map(curvedsky.rand_alm(cl, lmax=lmax, seed=100 + i),
                                                       enmap.zeros(shape, wcs)), lmax=lmax)
                    for i in range(nreal)])
    err = np.sqrt(2 / (nreal - 1))  # sampling error of a variance from nreal realizations
    rel = cls.var(0, ddof=1)[2:] / S.knox_variance(cl)[2:]
    assert abs(rel.mean() - 1) < 3 * err / np.sqrt(len(rel))
    out = S.scatter_ratio(cls, np.arange(2, lmax + 2, 6), cl_theory=cl)
    assert np.all(np.abs(out["ratio"] - 1) < 4 * out["ratio_err"])
    assert abs(out["ratio"].mean() - 1) < 3 * err / np.sqrt(len(out["ratio"]))


# ----------------------------------------------------------------------------- grid-axis power

def _red_sky(res, lmax, seed):
    shape, wcs = geometry.fullsky_geometry(res)
    ell = np.arange(lmax + 1.0)
    cl = np.zeros(lmax + 1)
    cl[2:] = (ell[2:] / 100.0) ** -2.5 + 0.05  # steep (kappa-like) then flat (shot-noise-like)
    return curvedsky.alm2map(curvedsky.rand_alm(cl, lmax=lmax, seed=seed), enmap.zeros(shape, wcs))


def test_grid_axis_power_is_one_for_an_isotropic_field_and_not_for_stripes_or_tiles():
    m = _red_sky(8.0, 600, seed=0)  # 8' full sky, 63 patches of 128 px within |dec| < 30
    iso = S.grid_axis_power(m, patch=128)
    assert iso["n_patches"] > 50 and np.all(np.abs(iso["dec"]) < 30)
    assert 0.05 < iso["scatter"] < 0.2
    assert abs(iso["ratio"] - 1) < 3 * iso["error"], iso
    rng = np.random.default_rng(0)
    sd = float(np.std(m))
    stripes = 0.1 * sd * rng.standard_normal(m.shape[1])[None, :]  # a random function of the column
    striped = S.grid_axis_power(m + stripes, patch=128)
    assert striped["ratio"] > 1.2 and striped["ratio"] - 1 > 8 * striped["error"], striped
    # a rectangular tile pattern: offsets constant on 45 x 45 px tiles (seams along rows and columns)
    ny, nx = m.shape
    tiles = np.kron(rng.standard_normal((ny // 45 + 1, nx // 45 + 1)), np.ones((45, 45)))[:ny, :nx]
    tiled = S.grid_axis_power(m + 0.5 * sd * tiles, patch=128)
    assert tiled["ratio"] > 1.4 and tiled["ratio"] - 1 > 8 * tiled["error"], tiled


def test_axis_power_ratio_of_flat_patches_and_the_taper():
    rng = np.random.default_rng(1)
    n = 256
    k = np.fft.fftfreq(2 * n) * 2 * n
    kk = np.hypot(*np.meshgrid(k, k, indexing="ij"))
    # a steep P ~ k^-4 field cut out of a larger periodic one: its edges are not periodic
    r_tapered, r_bare = [], []
    for _ in range(4):
        amp = np.where(kk > 0, kk, 1.0) ** -2
        f = np.fft.ifft2(np.fft.fft2(rng.standard_normal((2 * n, 2 * n))) * amp).real
        r_tapered.append(S.axis_power_ratio(f[:n, :n], (1.0, 1.0)))
        r_bare.append(S.axis_power_ratio(f[:n, :n], (1.0, 1.0), window=np.ones((n, n))))
    assert abs(np.mean(r_tapered) - 1) < 0.06, r_tapered
    assert np.mean(r_bare) > 3  # untapered, the edges' discontinuity lands on the axes
    w = S.radial_taper((64, 128), (2.0, 1.0))  # on the sky: a circle of radius 64 units
    assert w[32, 64] == 1 and w[0, 0] == 0 and w[32, 0] < 0.01 and w[0, 64] < 0.01
    # white noise plus white stripes of variance a^2: the ky = 0 row (one of the six axis lines)
    # gains n a^2 per mode, R = 1 + n a^2 / 6
    a = 0.1
    r = [S.axis_power_ratio(rng.standard_normal((n, n)) + a * rng.standard_normal(n)[None, :], (1.0, 1.0),
                            window=np.ones((n, n))) for _ in range(24)]
    assert abs(np.mean(r) - (1 + n * a * a / 6)) < 0.08, np.mean(r)


# ----------------------------------------------------------------------------- band moments

def test_band_moments_of_a_gaussian_pair_are_zero_within_their_gaussian_errors():
    lmax = 300
    ell = np.arange(lmax + 1.0)
    cl = np.zeros(lmax + 1)
    cl[2:] = (ell[2:] / 100.0) ** -2.5
    z = []
    for s in range(6):
        k, b = (curvedsky.rand_alm(cl, lmax=lmax, seed=s + off) for off in (0, 100))
        x = 0.6 * k + 0.8 * b  # r = 0.6 with kappa
        mo = S.band_moments(alm=x, kappa_alm=k, lmax=lmax)
        assert np.all(np.abs(mo["r"] - 0.6) < 0.15)
        for name in ("skewness", "kurtosis", "x2k", "xk2"):
            z.append(mo[name] / np.sqrt(mo["variance"][name]))
    z = np.concatenate(z)
    # 96 z-scores: zero mean and unit variance if the Gaussian variances are right
    assert np.all(np.abs(z) < 4.5) and 0.6 < np.mean(z**2) < 1.5, np.mean(z**2)
    np.testing.assert_array_equal(mo["edges"], S.band_edges(lmax))
    assert S.band_edges(1250).tolist()[0] == 42 and S.band_edges(1250)[-1] == 1251


def _hermite_expectation(fn):
    """E[fn(g)] for g ~ N(0, 1), by Gauss-Hermite quadrature (exact for polynomials)."""
    x, w = np.polynomial.hermite_e.hermegauss(40)
    return float(np.sum(w * fn(x)) / np.sqrt(2 * np.pi))


def test_band_moments_of_known_non_gaussian_fields():
    # flat, one band holding every mode: the moments are the pixel moments. Lognormal exp(s g):
    # skewness (e^s2 + 2) sqrt(e^s2 - 1), excess kurtosis e^4s2 + 2 e^3s2 + 3 e^2s2 - 6
    rng = np.random.default_rng(0)
    g = rng.standard_normal((512, 512))
    s = 0.25
    e = np.exp(s * s)
    mo = S.band_moments(S.as_map(np.exp(s * g), pixel_size=1.0), edges=(1, 1e9))
    assert abs(mo["skewness"][0] / ((e + 2) * np.sqrt(e - 1)) - 1) < 0.03
    assert abs(mo["kurtosis"][0] / (e**4 + 2 * e**3 + 3 * e**2 - 6) - 1) < 0.08
    # chi-square X = g^2 - 1 against kappa = g: S = sqrt 8, K = 12, <X^2 k> = 0, <X k^2> / sqrt2 = 1
    mo = S.band_moments(S.as_map(g**2 - 1, pixel_size=1.0), edges=(1, 1e9), kappa=g)
    assert abs(mo["skewness"][0] / np.sqrt(8) - 1) < 0.03 and abs(mo["kurtosis"][0] / 12 - 1) < 0.08
    assert abs(mo["x2k"][0]) < 0.08 and abs(mo["xk2"][0] / np.sqrt(2) - 1) < 0.03
    # curved sky: y = x + a (x^2 - 1) of a band-limited Gaussian x (l <= 300, unit variance) is
    # band-limited to 600; in the band [1, 601) its moments are those of the field, whose expectations
    # follow from Gaussian moments of x (sampling scatter over 8 seeds: 0.008 in S, 0.05 in K)
    shape, wcs = geometry.fullsky_geometry(8.0)
    x = curvedsky.alm2map(curvedsky.rand_alm(np.r_[0.0, np.ones(300)], lmax=300, seed=3),
                          enmap.zeros(shape, wcs))
    area = np.broadcast_to(geometry.row_pixel_area(shape, wcs)[:, None], shape)
    x = x / np.sqrt(np.average(x**2, weights=area))
    a = 0.2
    mo = S.band_moments(enmap.ndmap(x + a * (x**2 - 1), wcs), edges=(1, 601), lmax=600)

    def y(t):
        return t + a * (t * t - 1)

    var = _hermite_expectation(lambda t: y(t) ** 2)
    skew = _hermite_expectation(lambda t: y(t) ** 3) / var**1.5
    kurt = _hermite_expectation(lambda t: y(t) ** 4) / var**2 - 3
    assert abs(skew - (6 * a + 8 * a**3) / (1 + 2 * a * a) ** 1.5) < 1e-9  # the quadrature itself
    assert abs(mo["skewness"][0] - skew) < 0.04 and abs(mo["kurtosis"][0] - kurt) < 0.25, (mo, skew, kurt)


def _smooth_field(n, seed, width=2.0):
    rng = np.random.default_rng(seed)
    k = 2 * np.pi * np.fft.fftfreq(n)
    kk = np.hypot(*np.meshgrid(k, k, indexing="ij"))
    u = np.fft.ifft2(np.fft.fft2(rng.standard_normal((n, n))) * np.exp(-(kk * width) ** 2 / 2)).real
    return u / u.std()


def test_gaussian_baseline_tells_a_lognormal_realization_from_a_gaussian_one():
    n, sig, px = 256, 0.5, 2.0
    kref = _smooth_field(n, 1)
    ref = S.as_map(np.exp(sig * kref), pixel_size=px)
    # a lognormal realization of the same lognormal model: closer to the reference than the baseline
    kl = _smooth_field(n, 2)
    c = S.compare_to_gaussian(S.as_map(np.exp(sig * kl), pixel_size=px), ref, kappa=kl,
                              reference_kappa=kref, seed=5)
    assert c["closer"] and c["distance"] < 0.75 * c["gaussian_distance"], c
    assert c["n_terms"] == 16 and c["moments"] == ["skewness", "kurtosis", "x2k", "xk2"]
    # a Gaussian field with the reference's auto and cross spectra (another draw): not closer
    gk, gx = S.gaussian_pair(S.as_map(kref, pixel_size=px), ref, seed=11)
    c = S.compare_to_gaussian(gx, ref, kappa=gk, reference_kappa=kref, seed=5)
    assert not c["closer"], c
    # the baseline has the reference's spectra: binned auto and cross within sampling error
    edges = np.linspace(200, 4000, 9)
    for a, b, ga, gb in ((ref, ref, gx, gx), (kref, ref, gk, gx)):
        _, want, nm = S.flat_power_spectrum(a, b, edges=edges, pixel_size=px)
        _, got, _ = S.flat_power_spectrum(ga, gb, edges=edges, pixel_size=px)
        _, aa, _ = S.flat_power_spectrum(a, a, edges=edges, pixel_size=px)
        _, bb, _ = S.flat_power_spectrum(b, b, edges=edges, pixel_size=px)
        assert np.all(np.abs(got - want) < 5 * np.sqrt((aa * bb + want**2) / nm)), (got, want)
    # curved sky: the 2x2 draw has the requested correlation
    lmax = 200
    cl = np.r_[0.0, 0.0, np.ones(lmax - 1)]
    k, x = S.gaussian_pair_alm(cl, 0.6 * cl, cl, lmax=lmax, seed=2)
    r = hp.alm2cl(k, x)[2:].sum() / np.sqrt(hp.alm2cl(k)[2:].sum() * hp.alm2cl(x)[2:].sum())
    assert abs(r - 0.6) < 4 * (1 - 0.36) / np.sqrt((lmax + 1) ** 2)


# ----------------------------------------------------------------------------- source-map pixels

def test_source_pixel_fractions_of_a_hand_made_map(car):
    from mmdl.sky.units import mjy_to_uk

    shape, wcs = car
    area = enmap.pixsizemap(shape, wcs)
    m = np.zeros(shape)
    pos = [(100, 10), (200, 400), (300, 700), (337, 0), (500, 1300), (10, 5), (600, 600)]
    neg = [(250, 250), (400, 1000), (337, 675)]
    for iy, ix in pos:
        m[iy, ix] = mjy_to_uk(1.5, 148, area[iy, ix])
    for (iy, ix), f in zip(neg, (-0.1, -2.0, -0.5), strict=True):
        m[iy, ix] = mjy_to_uk(f, 148, area[iy, ix])
    out = S.source_pixel_fractions(enmap.ndmap(m, wcs), nu_ghz=148)
    npix = shape[0] * shape[1]
    assert out["n_pixels"] == npix
    assert out["negative"] == 3 / npix and out["nonzero"] == 10 / npix and out["positive"] == 7 / npix
    assert abs(out["min_mjy"] + 2.0) < 0.02 and abs(out["max_mjy"] - 1.5) < 0.015  # pixell vs mmdl areas
    north = np.broadcast_to((geometry.row_dec(shape, wcs) > 0)[:, None], shape)
    half = S.source_pixel_fractions(enmap.ndmap(m, wcs), mask=north)
    n_north = int(north.sum())
    assert half["n_pixels"] == n_north
    # dec > 0 is rows 338-674 (row 337 is centred on the equator): (500, 1300), (600, 600), (400, 1000)
    assert half["nonzero"] == 3 / n_north and half["negative"] == 1 / n_north
    assert abs(half["min_mjy"] + 2.0) < 0.02
