"""The mock sky: its spectra and statistics, its S10 files, calibration of its spectral indices."""

import itertools

import numpy as np
import pytest
from pixell import curvedsky, enmap
from scipy.stats import skew

from mmdl.geometry import fullsky_geometry
from mmdl.mock import MockConfig, SourceModel, mock_sky, power_law_fluxes
from mmdl.products import SOURCE_MAPS
from mmdl.sky import spectral_index_table, theory_spectra
from mmdl.train import spectral_tables

RES, LMAX = 16.0, 312
FAST = MockConfig(cib=SourceModel(60.0, 0.05, 300.0, 2.5, 1.5))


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
