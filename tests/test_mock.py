"""The mock sky: its spectra and statistics, its S10 files, calibration of its spectral indices."""

import itertools

import numpy as np
import pytest
from pixell import curvedsky, enmap
from scipy.stats import skew

from mmdl.geometry import fullsky_geometry, patch_geometry, row_pixel_area
from mmdl.mock import FREQUENCIES, I148, MockConfig, SourceModel, mock_sky, paint_profiles, power_law_fluxes
from mmdl.products import SOURCE_MAPS
from mmdl.sky import spectral_index_table, theory_spectra, tsz_spectral_function
from mmdl.sky.tsz import projected_beta_area, projected_beta_profile
from mmdl.train import spectral_tables

RES, LMAX = 16.0, 312
FAST = MockConfig(cib=SourceModel(60.0, 0.05, 300.0, 2.5, 1.5))
X_MAX = MockConfig().profile_truncation  # halo profiles end at X_MAX core radii


@pytest.fixture(scope="module")
def sky():
    shape, wcs = fullsky_geometry(RES)
    return mock_sky(3, shape, wcs, LMAX, FAST)


def _cl(m, wcs, lmax=LMAX):
    return curvedsky.alm2cl(curvedsky.map2alm(enmap.ndmap(np.asarray(m, float), wcs), lmax=lmax))


def test_kappa_spectrum_matches_its_input_within_sampling_error(sky):
    cl = _cl(sky.maps["kappa"], sky.wcs)
    th = theory_spectra(LMAX)["kk"]
    edges = np.r_[np.arange(10, 100, 15), np.arange(100, LMAX, 40)]
    for lo, hi in itertools.pairwise(edges):
        ell = np.arange(lo, hi)
        ratio = cl[lo:hi].sum() / th[lo:hi].sum()
        sigma = np.sqrt(2.0 / np.sum(2 * ell + 1))  # cosmic variance of the binned power
        assert abs(ratio - 1) < 4 * sigma + 0.01, (lo, hi, ratio, sigma)


def test_pixel_statistics_are_s10_like(sky):
    m = sky.network_maps()
    assert skew(m[0].ravel()) > 0.1  # lognormal kappa: positive skew
    assert skew(m[2].ravel()) < -2  # tSZ: negative at 148 GHz, a long tail of clusters
    assert skew(m[3].ravel()) > 2 and skew(m[4].ravel()) > 2
    assert m[3].min() >= 0 and m[4].min() >= 0
    cib, radio = sky.catalogs["cib"], sky.catalogs["radio"]
    assert len(cib) > 2 * len(radio)  # CIB: many faint sources; radio: rarer, brighter
    assert np.median(radio.flux[:, 2]) > 1.5 * np.median(cib.flux[:, 2])

    def smooth(x):
        smoothed = enmap.smooth_gauss(enmap.ndmap(np.asarray(x, float), sky.wcs), np.radians(1.0))
        return np.asarray(smoothed).ravel()

    k = smooth(m[0])
    assert np.corrcoef(k, smooth(np.abs(m[2])))[0, 1] > 0.15  # haloes trace kappa
    assert np.corrcoef(k, smooth(m[3]))[0, 1] > 0.15  # clustered CIB
    assert abs(np.corrcoef(k, smooth(m[4]))[0, 1]) < np.corrcoef(k, smooth(m[3]))[0, 1]  # radio: weakly


def test_tsz_amplitude_rises_steeply_with_mass(sky):
    from pixell import enmap as em

    h = sky.haloes
    pix = em.sky2pix(sky.shape, sky.wcs, np.radians([h["dec"], h["ra"]]))
    iy, ix = np.rint(pix).astype(int)
    iy = np.clip(iy, 0, sky.shape[0] - 1)
    ix %= sky.shape[1]
    t = sky.maps["tsz"][iy, ix]
    heavy, light = h["mass"] > 5e14, h["mass"] < 6e13
    assert np.median(t[heavy]) < 10 * np.median(t[light]) < 0


def test_power_law_counts():
    model = SourceModel(1.0, 0.1, 100.0, 2.0, 0.0)
    s = power_law_fluxes(200_000, model, np.random.default_rng(1))
    assert s.min() >= 0.1 and s.max() <= 100
    # dN/dS ~ S^-2 on [0.1, 100]: N(S > x) / N = (1/x - 1/100) / (1/0.1 - 1/100)
    for x in (0.3, 1.0, 10.0):
        expect = (1 / x - 1 / 100) / (1 / 0.1 - 1 / 100)
        assert abs(np.mean(s > x) - expect) < 5 * np.sqrt(expect / len(s))


def test_spectral_tables_recover_the_index_distribution_the_mock_drew_from(sky):
    for comp in SOURCE_MAPS:
        mean, cov, n = spectral_tables.spectral_index_statistics(sky.catalogs[comp].flux, flux_cut_mjy=7.0)
        true_mean, true_cov = spectral_index_table(comp)
        assert n > 1000
        np.testing.assert_array_less(np.abs(mean - true_mean), 5 * np.sqrt(np.diag(true_cov) / n))
        # sampling error of a covariance element: sqrt((C_ij^2 + C_ii C_jj) / n)
        err = np.sqrt((true_cov**2 + np.outer(np.diag(true_cov), np.diag(true_cov))) / n)
        np.testing.assert_array_less(np.abs(cov - true_cov), 5 * err)


def test_spectral_tables_refuse_too_few_sources():
    with pytest.raises(ValueError, match="too few"):
        spectral_tables.spectral_index_statistics(np.full((3, 6), 1.0))
    with pytest.raises(ValueError, match=r"\(n, 6\)"):
        spectral_tables.spectral_indices(np.ones((3, 5)))


# ----------------------------------------------------------------------------- halo profiles

def _integral(m, shape, wcs):
    """Sum of map x pixel solid angle [map unit sr]."""
    return float(np.sum(m * row_pixel_area(shape, wcs)[:, None]))


def _distance(shape, wcs, ra_deg, dec_deg):
    """Angular distance [rad] (ny, nx) of every pixel centre from (ra, dec), from unit vectors."""
    dec, ra = enmap.posmap(shape, wcs)
    d0, r0 = np.radians(dec_deg), np.radians(ra_deg)
    v = np.array([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)])
    v0 = np.array([np.cos(d0) * np.cos(r0), np.cos(d0) * np.sin(r0), np.sin(d0)])[:, None, None]
    return np.arctan2(np.linalg.norm(np.cross(v, v0, axis=0), axis=0), np.sum(v * v0, axis=0))


def test_tsz_is_negative_and_compton_y_non_negative_on_the_full_sky_and_a_patch(sky):
    f148 = tsz_spectral_function(148)
    assert f148 < 0
    patch = mock_sky(3, *patch_geometry([[-15, 20], [15, 60]], 4.0), LMAX, FAST)
    for s in (sky, patch):
        t = s.maps["tsz"]
        assert t.max() <= 0 and t.min() < -10  # uK at 148 GHz: clusters, no ringing above zero
        assert np.mean(t < 0) > 0.05
        assert (t / f148).min() >= 0  # Compton y (times T_CMB)


def test_cluster_ksz_is_painted_on_the_tsz_of_its_halo():
    shape, wcs = patch_geometry([[-10, -10], [10, 10]], 4.0)
    s = mock_sky(4, shape, wcs, LMAX, MockConfig(ksz_d3000_uk2=0.0))  # no Gaussian kSZ: clusters only
    t, k = s.maps["tsz"], s.maps["ksz"]
    assert np.all((k != 0) <= (t < 0))  # kSZ only where there is tSZ
    assert np.mean(k > 0) > 0.01 and np.mean(k < 0) > 0.01  # random sign of v


def test_isolated_halo_profile_and_integral():
    shape, wcs = patch_geometry([[-1, -1], [1, 1]], 0.5)
    ra, dec, theta_c = 0.13, -0.07, 3.0  # [deg], [arcmin]
    m = paint_profiles([ra], [dec], [theta_c], [[2.5]], shape, wcs, X_MAX)[0]
    assert m.min() >= 0
    assert _integral(m, shape, wcs) == pytest.approx(2.5, rel=0.01)
    x = _distance(shape, wcs, ra, dec) / np.radians(theta_c / 60)
    ring = (x > 1) & (x < X_MAX - 0.5)  # pixel centres 6 to 15 pixels from the centre, inside the edge
    tc = np.radians(theta_c / 60)
    expect = 2.5 * projected_beta_profile(x[ring], X_MAX) / (tc**2 * projected_beta_area(X_MAX))
    # a pixel mean differs from the centre value by (pixel / theta_c)^2 / 24 x |f''/f| ~ 0.3 %
    np.testing.assert_allclose(m[ring], expect, rtol=0.01)
    assert np.all(m[x > X_MAX + 0.2] == 0)  # truncated


@pytest.mark.parametrize(("dra", "dec", "theta_c"), [(0.01, 0.0, 0.7), (-0.05, 30.0, 3.0), (0.0, 89.95, 2.0),
                                                     (20.0, -90.0, 1.0), (70.0, 89.5, 0.7)])
def test_haloes_over_the_ra_wrap_and_the_poles_are_painted_whole(dra, dec, theta_c):
    shape, wcs = fullsky_geometry(8.0)
    wrap = np.degrees(enmap.pix2sky(shape, wcs, [0, -0.5])[1])  # RA of the map's left edge [deg]
    m = paint_profiles([wrap + dra], [dec], [theta_c], [[1.0]], shape, wcs, X_MAX)[0]
    assert m.min() >= 0
    assert _integral(m, shape, wcs) == pytest.approx(1.0, rel=0.01)
    occupied = np.flatnonzero(m.any(axis=0))
    if abs(dec) + X_MAX * theta_c / 60 >= 90:  # the disc holds the pole: whole rings
        assert len(occupied) == shape[1]
    elif abs(dra) < 1:  # both ends of the RA axis
        assert occupied.min() == 0 and occupied.max() == shape[1] - 1


def test_patch_halo_over_ra_zero_is_painted_whole():
    shape, wcs = patch_geometry([[-5, -5], [5, 5]], 1.0)
    m = paint_profiles([359.98], [1.0], [2.0], [[1.0]], shape, wcs, X_MAX)[0]
    assert _integral(m, shape, wcs) == pytest.approx(1.0, rel=0.01)


def test_source_maps_are_non_negative_at_all_frequencies_with_and_without_the_cut(sky):
    for comp in SOURCE_MAPS:
        full, cut = sky.source_maps(comp), sky.source_maps(comp, flux_cut_mjy=7.0)
        assert full.shape == cut.shape == (len(FREQUENCIES),) + sky.shape
        assert full.min() >= 0 and cut.min() >= 0
        assert np.all(full.max(axis=(1, 2)) > 0) and np.all(cut.max(axis=(1, 2)) > 0)
        assert np.any(cut[I148] < full[I148])  # the cut removed pixels
