import numpy as np
import pytest
from astropy import units as u
from scipy import integrate, optimize

from mmdl import sky
from mmdl.sky import normalization, spectra, spectral_index, units
from mmdl.sky.tsz import projected_beta_area, projected_beta_profile


@pytest.mark.parametrize("nu", [30, 90, 148, 219, 277, 350, 545])
def test_jysr_to_uk_matches_astropy_equivalency(nu):
    equiv = u.thermodynamic_temperature(nu * u.GHz, T_cmb=sky.T_CMB_K * u.K)
    expected = (1 * u.Jy / u.sr).to(u.uK, equivalencies=equiv).value
    assert sky.jysr_to_uk(nu) == pytest.approx(expected, rel=1e-9)
    assert sky.uk_to_jysr(nu) * sky.jysr_to_uk(nu) == pytest.approx(1.0)


def test_jysr_to_uk_reference_values():
    # cosmikyu jysr2thermo values (uK per Jy/sr)
    ref = {30: 0.03701, 90: 4.933e-3, 148: 2.542e-3, 219: 2.067e-3, 277: 2.305e-3, 350: 3.305e-3}
    for nu, val in ref.items():
        assert sky.jysr_to_uk(nu) == pytest.approx(val, rel=1e-3)


def test_mjy_per_pixel():
    area = (0.5 * u.arcmin) ** 2
    uk = sky.mjy_to_uk(1.0, 148, area.to_value(u.sr))
    assert uk == pytest.approx(120.2, rel=1e-3)  # 1 mJy in a 0.5' equatorial pixel
    flux = np.array([0.1, 1.0, 7.0])
    pix = np.array([1e-8, 2e-8, 3e-8])
    np.testing.assert_allclose(sky.uk_to_mjy(sky.mjy_to_uk(flux, 90, pix), 90, pix), flux, rtol=1e-12)


def test_tsz_null_and_values():
    null = optimize.brentq(sky.tsz_spectral_function, 150, 300)
    assert null == pytest.approx(217.5, abs=0.5)
    ref_f = {30: -1.954, 90: -1.598, 148: -0.979, 219: 0.0223, 277: 0.952, 350: 2.188}
    ref_ratio = {30: 1.996, 90: 1.633, 148: 1.0, 219: -0.0228, 277: -0.972, 350: -2.235}
    for nu, f_nu in ref_f.items():
        assert sky.tsz_spectral_function(nu) == pytest.approx(f_nu, abs=2e-3)
        assert sky.tsz_ratio(nu) == pytest.approx(ref_ratio[nu], abs=2e-3)
    # low-frequency (Rayleigh-Jeans) limit: f -> -2
    assert sky.tsz_spectral_function(0.1) == pytest.approx(-2.0, abs=1e-6)


def test_projected_beta_profile_is_the_line_of_sight_integral_of_the_truncated_pressure():
    x_max = 5.0

    def pressure(r):
        return (1 + r**2) ** -1.5

    for x in (0.0, 0.3, 1.0, 2.5, 4.9):
        los = 2 * integrate.quad(lambda l, x=x: pressure(np.hypot(x, l)), 0, np.sqrt(x_max**2 - x**2))[0]
        assert projected_beta_profile(x, x_max) == pytest.approx(los, rel=1e-9)
    assert projected_beta_profile(np.array([5.0, 6.0]), x_max).tolist() == [0.0, 0.0]
    volume = integrate.quad(lambda r: 4 * np.pi * r**2 * pressure(r), 0, x_max)[0]
    plane = integrate.quad(lambda x: 2 * np.pi * x * projected_beta_profile(x, x_max), 0, x_max)[0]
    assert projected_beta_area(x_max) == pytest.approx(volume, rel=1e-9)
    assert plane == pytest.approx(volume, rel=1e-6)
    # untruncated: 2 / (1 + x^2), half maximum at one core radius
    assert projected_beta_profile(1.0, 1e8) / projected_beta_profile(0.0, 1e8) == pytest.approx(0.5, rel=1e-6)


def test_spectral_index_tables_equal_reference_files(resources_dir):
    for comp, fname in (("cib", "cib_spectra_indexv3.npz"), ("radio", "radio_spectra_indexv2.npz")):
        mean, cov = spectral_index.read_cosmikyu_spectral_index(resources_dir / fname)
        ours_mean, ours_cov = sky.spectral_index_table(comp)
        np.testing.assert_allclose(ours_mean, mean, rtol=1e-7)
        np.testing.assert_allclose(ours_cov, cov, rtol=1e-6, atol=1e-9)


def test_spectral_index_table_matches_paper_appendix():
    # paper table: mean +- std at 30, 90, 219, 277, 350 GHz
    paper = {"cib": ([3.304, 3.202, 2.973, 2.870, 2.745], [0.138, 0.442, 0.567, 0.372, 0.301]),
             "radio": ([-0.799, -0.811, -0.820, -0.822, -0.823], [0.158, 0.144, 0.135, 0.134, 0.133])}
    for comp, (m, s) in paper.items():
        mean, cov = sky.spectral_index_table(comp)
        np.testing.assert_allclose(mean, m, atol=1.5e-3)
        np.testing.assert_allclose(np.sqrt(np.diag(cov)), s, atol=1.5e-3)
    with pytest.raises(ValueError, match="valid: cib, radio"):
        sky.spectral_index_table("tsz")


def test_sampler_reproduces_mean_and_full_covariance():
    n = 200_000
    for comp in ("cib", "radio"):
        mean, cov = sky.spectral_index_table(comp)
        a = sky.draw_spectral_indices(n, comp, np.random.default_rng(1))
        assert a.shape == (n, 5)
        sig = np.sqrt(np.diag(cov))
        # sample mean within 5 standard errors; covariance within 5 standard errors of each entry
        assert np.all(np.abs(a.mean(0) - mean) < 5 * sig / np.sqrt(n))
        se = np.sqrt((cov**2 + np.outer(np.diag(cov), np.diag(cov))) / n)
        assert np.all(np.abs(np.cov(a.T) - cov) < 5 * se)


def test_flux_scaling():
    alphas = np.array([[3.0, 2.0, 1.0, -1.0, 0.5]])
    s = np.array([2.0])
    np.testing.assert_allclose(sky.scale_source_flux(s, 90, alphas), 2.0 * (90 / 148) ** 2.0)
    np.testing.assert_allclose(sky.scale_source_flux(s, 350, alphas), 2.0 * (350 / 148) ** 0.5)
    np.testing.assert_array_equal(sky.scale_source_flux(s, 148, alphas), s)
    with pytest.raises(ValueError, match="no spectral index for 100 GHz"):
        sky.scale_source_flux(s, 100, alphas)
    # temperature route equals flux route through Jy/sr
    t148 = np.array([10.0])
    t90 = spectral_index.scale_source_temperature(t148, 90, alphas)
    expected = t148 * sky.uk_to_jysr(148) * (90 / 148) ** 2.0 * sky.jysr_to_uk(90)
    np.testing.assert_allclose(t90, expected)


def test_point_source_post_processing_reference_examples():
    assert sky.cib_flux_correction(np.array([5.0]))[0] == pytest.approx(5.5**0.63, rel=1e-12)
    assert sky.cib_flux_correction(np.array([5.0]))[0] == pytest.approx(2.93, abs=5e-3)
    assert sky.cib_flux_correction(np.array([0.5]))[0] == pytest.approx(0.55)  # below the 1 mJy knee
    np.testing.assert_allclose(sky.radio_flux_correction(np.array([0.0, 1.0, 3.0, 7.0])),
                               [0.0, 1.10, 3.73, 9.96], atol=6e-3)
    # raw fluxes that end at the 7 mJy cut: CIB ~19.95 mJy, radio ~5.18 mJy
    cib_edge = optimize.brentq(lambda s: sky.cib_flux_correction(np.array([s]))[0] - 7.0, 2, 100)
    radio_edge = optimize.brentq(lambda s: sky.radio_flux_correction(np.array([s]))[0] - 7.0, 1, 20)
    assert cib_edge == pytest.approx(19.95, abs=0.02)
    assert radio_edge == pytest.approx(5.18, abs=0.01)
    cut = sky.apply_flux_cut(np.array([1.0, 6.99, 7.0, 7.01, 50.0]))
    np.testing.assert_array_equal(cut, [1.0, 6.99, 7.0, 0.0, 0.0])
    np.testing.assert_array_equal(sky.apply_flux_cut(np.array([3.0, 5.0]), cut_mjy=4.0), [3.0, 0.0])


def test_normalization_defaults_are_the_paper_table():
    paper = {"kappa": (None, 5.342e-19, 0.081), "ksz": (None, 5.173e-17, 2.347),
             "tsz": (3.6809, -0.629, 0.286), "cib": (17.134, 0.605, 0.349), "radio": (6.392, 0.199, 0.421)}
    for comp, (s, mu, sig) in paper.items():
        p = sky.NORMALIZATION[comp]
        assert (p.log_scale is None) == (s is None)
        if s is not None:
            assert p.log_scale == pytest.approx(s, abs=1e-3)
        assert p.mean == pytest.approx(mu, rel=1e-3, abs=1e-3)
        assert p.std == pytest.approx(sig, abs=1e-3)


def test_normalization_reader_matches_shipped(resources_dir):
    ref = normalization.read_cosmikyu_normalization(
        resources_dir / "281220_logz_normalization_info_validation.npz")
    assert ref == sky.NORMALIZATION


def test_normalization_inverse_to_float_precision():
    rng = np.random.default_rng(0)
    for comp, scale in (("kappa", 0.1), ("ksz", 3.0), ("tsz", 30.0), ("cib", 300.0), ("radio", 800.0)):
        x = rng.normal(0, scale, 10000)
        if comp in ("cib", "radio"):
            x = np.abs(x)
        back = sky.unnormalize(sky.normalize(x, comp), comp)
        np.testing.assert_allclose(back, x, rtol=1e-12, atol=1e-12 * scale)
        x32 = x.astype(np.float32)
        z = sky.normalize(x32, comp)
        assert z.dtype == np.float32
        np.testing.assert_allclose(sky.unnormalize(z, comp), x32, rtol=2e-5, atol=1e-6 * scale)
    # log step: sign(v) ln(1 + |v|/s), then z-score
    p = sky.NORMALIZATION["tsz"]
    assert sky.normalize(np.array([-10.0]), "tsz")[0] == pytest.approx(
        (-np.log1p(10 / p.log_scale) - p.mean) / p.std)
    with pytest.raises(ValueError, match="no normalisation for 'dust'"):
        sky.normalize(np.zeros(3), "dust")


def _band_ratio(ours, theirs, lo, hi):
    ell = np.arange(len(theirs))
    sel = (ell >= lo) & (ell < hi) & (theirs != 0)
    return np.abs(ours[: len(theirs)][sel] / theirs[sel] - 1)


def test_shipped_spectra_agree_with_reference_camb_file(resources_dir):
    ours = spectra.theory_spectra()
    ref = spectra.read_camb_scalcls(resources_dir / "bode_almost_wmap5_lmax_1e4_scalCls.dat")
    assert len(ref["unlensed_tt"]) == 10001
    # TT: within 2% (90th percentile) at 30 <= l < 2000 and within 5% (median) up to 8000
    assert np.percentile(_band_ratio(ours["unlensed_tt"], ref["unlensed_tt"], 30, 2000), 90) < 0.02
    assert np.median(_band_ratio(ours["unlensed_tt"], ref["unlensed_tt"], 2000, 8000)) < 0.05
    assert np.percentile(_band_ratio(ours["unlensed_ee"], ref["unlensed_ee"], 30, 2000), 90) < 0.04
    # lensing potential (as kappa): within 4% over 30 <= L < 10000
    assert np.percentile(_band_ratio(ours["kk"], ref["kk"], 30, 10000), 90) < 0.04


def test_shipped_kappa_spectrum_agrees_with_reference_clkk(resources_dir):
    clkk = spectra.read_cosmikyu_clkk(resources_dir / "clkk_sim.npy")
    ours = spectra.theory_spectra()["kk"]
    # clkk_sim.npy carries an extra smoothed S10/CAMB ratio; it agrees with pure theory to 5% below L = 3000
    assert np.median(_band_ratio(ours, clkk, 30, 3000)) < 0.03
    assert np.percentile(_band_ratio(ours, clkk, 30, 3000), 90) < 0.05


def test_theory_spectra_shape_and_lmax():
    s = sky.theory_spectra(lmax=3000)
    assert set(s) >= {"unlensed_tt", "lensed_tt", "lensed_bb", "kk"}
    assert all(len(v) == 3001 for v in s.values())
    assert s["lensed_bb"][1000] > 0 and s["unlensed_bb"][1000] == 0
    with pytest.raises(ValueError, match="shipped spectra reach"):
        sky.theory_spectra(lmax=20000)


def test_units_constant_in_one_place():
    assert units.T_CMB_K == 2.726
