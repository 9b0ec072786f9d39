import numpy as np
import pytest
from pixell import curvedsky, enmap

from mmdl.geometry import fullsky_geometry
from mmdl.pipeline.calibration import Calibration
from mmdl.pipeline.corrections import apply_transfer_1d, apply_transfer_2d, correct_sources
from mmdl.sky import mjy_to_uk


def _band_limited(shape, wcs, lmax=200, seed=0):
    cl = np.zeros(lmax + 1)
    cl[2:] = np.arange(2, lmax + 1.0) ** -2
    return np.asarray(curvedsky.alm2map(curvedsky.rand_alm(cl, lmax=lmax, seed=seed),
                                        enmap.zeros(shape, wcs)))


def test_harmonic_transfer_function_scales_each_multipole():
    shape, wcs = fullsky_geometry(16.0)
    m = _band_limited(shape, wcs).astype(np.float32)
    fl = np.where(np.arange(301) < 100, 1.0, 0.5)
    out = apply_transfer_1d(m, shape, wcs, fl, 300)
    a_in = curvedsky.map2alm(enmap.ndmap(m.astype(float), wcs), lmax=200)
    a_out = curvedsky.map2alm(enmap.ndmap(out.astype(float), wcs), lmax=200)
    ratio = curvedsky.alm2cl(a_out) / curvedsky.alm2cl(a_in)
    np.testing.assert_allclose(ratio[10:100], 1.0, rtol=1e-4)
    np.testing.assert_allclose(ratio[100:200], 0.25, rtol=1e-4)


def test_fourier_transfer_function_is_a_separable_filter():
    m = np.random.default_rng(0).standard_normal((60, 80)).astype(np.float32)
    np.testing.assert_allclose(apply_transfer_2d(m, np.full(60, 2.0), np.full(80, 1.5)), 3.0 * m,
                               rtol=1e-5, atol=1e-5)
    py = np.zeros(60)
    py[0] = 1.0
    px = np.zeros(80)
    px[0] = 1.0  # keep only the mean
    np.testing.assert_allclose(apply_transfer_2d(m, py, px), np.full_like(m, m.mean()), atol=1e-5)
    with pytest.raises(ValueError, match="does not fit"):
        apply_transfer_2d(m, np.ones(61), np.ones(80))


def test_source_corrections_in_mjy():
    area = np.full((1, 1), 2e-8)
    flux = np.array([[0.5, 5.0, 30.0]])
    cib, radio = correct_sources(mjy_to_uk(flux, 148, area), mjy_to_uk(flux, 148, area), area, 7.0)
    expected_cib = np.array([[0.55, 5.5**0.63, 0.0]])  # 30 mJy -> 33^0.63 = 9.1 > 7: cut
    expected_radio = np.array([[(1.5**1.25 - 1) / 1.25, (6**1.25 - 1) / 1.25, 0.0]])
    np.testing.assert_allclose(cib, mjy_to_uk(expected_cib, 148, area), rtol=1e-5)
    np.testing.assert_allclose(radio, mjy_to_uk(expected_radio, 148, area), rtol=1e-5)


def test_collapse_peaks_leaves_one_pixel_per_blob_with_its_flux():
    from mmdl.sky.sources import collapse_peaks

    m = np.zeros((40, 60))
    blob = np.array([[0.1, 0.3, 0.1], [0.3, 1.0, 0.3], [0.1, 0.3, 0.1]])  # 2.6 in total
    m[9:12, 19:22] = blob
    m[29:32, 4:7] = 2 * blob
    m[19:22, [59, 0, 1]] = 3 * blob  # straddles the column wrap of a full-sky map
    out = collapse_peaks(m)
    assert np.count_nonzero(out) == 3
    assert (out[10, 20] == pytest.approx(2.6) and out[30, 5] == pytest.approx(5.2)
            and out[20, 0] == pytest.approx(7.8))
    assert out.sum() == pytest.approx(m.sum())
    # without the wrap, the straddling blob's halves each peak at the edges
    assert np.count_nonzero(collapse_peaks(m, wrap_x=False)) == 4


def test_source_rows_with_a_halo_equal_the_whole_map():
    from mmdl.pipeline.corrections import correct_source_rows

    rng = np.random.default_rng(1)
    shape = (50, 30)
    area = np.full((shape[0], 1), 3e-7)
    flux = np.where(rng.uniform(size=shape) < 0.3, rng.pareto(2.0, shape) * 0.5, 0.0)
    uk = mjy_to_uk(flux, 148, area)
    cal = Calibration.from_arrays({
        "src_cib_in": np.array([0.01, 1.0, 10.0]), "src_cib_out": np.array([0.02, 1.5, 12.0]),
        "src_radio_in": np.array([0.01, 1.0, 10.0]), "src_radio_out": np.array([0.01, 0.8, 9.0]),
        "src_cib_peaks": np.array(0), "src_radio_peaks": np.array(1)})
    assert cal.source_tables["radio"].peaks and not cal.source_tables["cib"].peaks
    whole = correct_sources(uk, uk, area, 7.0, cal)
    rows = [correct_source_rows(uk, uk, y0, min(y0 + 7, 50), lambda a, b: area[a:b], 7.0, cal)
            for y0 in range(0, 50, 7)]
    for k in range(2):
        np.testing.assert_allclose(np.concatenate([r[k] for r in rows]), whole[k], rtol=1e-6)


def test_kappa_mixing_shorter_than_lmax_is_the_identity_above_it():
    from mmdl.geometry.harmonics import car_alm
    from mmdl.pipeline.corrections import apply_kappa_mixing

    shape, wcs = fullsky_geometry(16.0)
    k = _band_limited(shape, wcs, seed=1).astype(np.float32)
    x = _band_limited(shape, wcs, seed=2).astype(np.float32)
    kalm = car_alm(k, shape, wcs, 200)
    out = apply_kappa_mixing(x, kalm, shape, wcs, np.zeros(101), np.full(101, 2.0), 200)
    ratio = curvedsky.alm2cl(car_alm(out, shape, wcs, 200)) / curvedsky.alm2cl(car_alm(x, shape, wcs, 200))
    np.testing.assert_allclose(ratio[10:101], 4.0, rtol=1e-3)
    np.testing.assert_allclose(ratio[101:200], 1.0, rtol=1e-3)
