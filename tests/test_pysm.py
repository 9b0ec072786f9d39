"""mmdl.pysm.Component inside pysm3.Sky: units against pysm3.units' equivalencies, the stored maps at
their frequencies, tSZ from f(x), blackbodies over a band, a narrow band equal to one frequency,
the sources' log-frequency interpolation, bad input refused."""

import healpy as hp
import numpy as np
import pysm3
import pysm3.units as u
import pytest
from scipy.interpolate import interp1d
from skies import write_maps, write_realization

import mmdl
from mmdl import products
from mmdl.convert import ConversionOptions, persist
from mmdl.geometry import col_ra, fullsky_geometry, row_dec, row_pixel_area
from mmdl.mock import MockConfig, SourceModel, mock_sky, store_mock
from mmdl.pysm import Component
from mmdl.readers.converted import converted_product
from mmdl.sky.tsz import tsz_ratio
from mmdl.sky.units import uk_to_jysr
from mmdl.store import MapGeometry

NSIDE = 64
FAST = MockConfig(cib=SourceModel(60.0, 0.05, 300.0, 2.5, 1.5))


@pytest.fixture(scope="module")
def mock_root(module_tmp):
    root = module_tmp("pysm-mock")
    shape, wcs = fullsky_geometry(16.0)
    store_mock(mock_sky(4, shape, wcs, 312, FAST), root)
    return root


def stored(root, comp, freq=None, stokes=None, release="mmdl"):
    return mmdl.open_product(0 if release == "mmdl" else 4, comp, freq, "healpix", stokes, root, release,
                             nside=NSIDE).values.astype(float)


def to_cmb(m, nu):
    return m.to_value(u.uK_CMB, equivalencies=u.cmb_equivalencies(nu * u.GHz))


def test_tsz_from_f_of_x_and_the_stored_maps(mock_root):
    comp = Component("tsz", seed=4, root=mock_root, nside=NSIDE, release="mock")
    assert isinstance(comp, pysm3.Model)
    tsz148 = stored(mock_root, "tsz", 148, release="mock")
    for nu in (148, 90, 219):
        m = comp.get_emission(nu * u.GHz)
        assert m.shape == (3, 12 * NSIDE**2) and m.unit == u.uK_RJ and not m[1:].value.any()
        np.testing.assert_allclose(to_cmb(m[0], nu), stored(mock_root, "tsz", nu, release="mock"), rtol=2e-5,
                                   atol=1e-5 * np.abs(tsz148).max())
    m = comp.get_emission(100 * u.GHz)[0]
    np.testing.assert_allclose(to_cmb(m, 100), tsz148 * tsz_ratio(100), rtol=2e-5, atol=1e-6)


def test_inside_sky_with_pysm_units_and_a_delta_bandpass(two_seeds):
    root, _ = two_seeds
    comps = [Component(c, seed=0, root=root, nside=NSIDE) for c in ("tsz", "cmb", "ksz")]
    sky = pysm3.Sky(nside=NSIDE, component_objects=comps, output_unit="uK_CMB")
    m = sky.get_emission(148 * u.GHz)
    assert m.unit == u.uK_CMB
    np.testing.assert_allclose(m[0].value, stored(root, "tsz", 148) + stored(root, "cmb", stokes="T")
                               + stored(root, "ksz"), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(m[1].value, stored(root, "cmb", stokes="Q"), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(m[2].value, stored(root, "cmb", stokes="U"), rtol=1e-4, atol=1e-5)
    delta = sky.get_emission([148.0] * u.GHz, np.ones(1))  # PySM's one-frequency (delta) bandpass
    np.testing.assert_allclose(delta.value, m.value, rtol=1e-6, atol=1e-6 * np.abs(m.value).max())
    narrow = sky.get_emission(np.linspace(147.95, 148.05, 5) * u.GHz, np.ones(5))
    np.testing.assert_allclose(narrow.value, m.value, rtol=1e-5, atol=1e-5 * np.abs(m.value).max())
    rj = pysm3.Sky(nside=NSIDE, component_objects=comps).get_emission(148 * u.GHz)
    np.testing.assert_allclose(to_cmb(rj, 148), m.value, rtol=1e-5, atol=1e-6 * np.abs(m.value).max())


def test_over_a_band_blackbodies_stay_and_tsz_is_the_band_average(two_seeds):
    root, _ = two_seeds
    nu = np.linspace(125.0, 170.0, 46)
    weights = 1 + 0.3 * np.sin(nu / 7.0)  # [power units]
    for comp in ("ksz", "cmb"):
        sky = pysm3.Sky(nside=NSIDE, component_objects=[Component(comp, 0, root, NSIDE)],
                        output_unit="uK_CMB")
        np.testing.assert_allclose(sky.get_emission(nu * u.GHz, weights)[0].value,
                                   stored(root, comp, stokes="T" if comp == "cmb" else None), rtol=1e-5,
                                   atol=1e-5)
    sky = pysm3.Sky(nside=NSIDE, component_objects=[Component("tsz", 0, root, NSIDE)], output_unit="uK_CMB")
    # thermodynamic band average with mmdl's own dB/dT: sum w dB/dT f(nu)/f(148) / sum w dB/dT
    g = np.array([uk_to_jysr(f) for f in nu]) * weights
    expect = stored(root, "tsz", 148) * np.trapezoid(g * tsz_ratio(nu), nu) / np.trapezoid(g, nu)
    np.testing.assert_allclose(sky.get_emission(nu * u.GHz, weights)[0].value, expect, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("comp", ["cib", "radio"])
def test_sources_reproduce_the_six_stored_frequencies(mock_root, comp):
    source = Component(comp, seed=4, root=mock_root, nside=NSIDE, release="mock")
    for nu in products.FREQUENCIES_GHZ:
        # in Jy/sr: the stored uK_CMB by mmdl's dB/dT (T_CMB 2.726 K), PySM's uK_RJ by its own
        m = source.get_emission(nu * u.GHz)[0]
        got = m.to_value(u.Jy / u.sr, equivalencies=u.cmb_equivalencies(nu * u.GHz))
        want = stored(mock_root, comp, nu, release="mock") * uk_to_jysr(nu)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6 * np.abs(want).max())
        # PySM's uK_CMB (T_CMB 2.7255 K) and mmdl's (2.726 K) differ by up to 8e-4 (350 GHz)
        pysm_jysr = (1 * u.uK_CMB).to_value(u.Jy / u.sr, equivalencies=u.cmb_equivalencies(nu * u.GHz))
        assert abs(uk_to_jysr(nu) / pysm_jysr - 1) < 1e-3  # 8e-6 (30 GHz) to 8e-4 (350 GHz)


def test_sources_between_frequencies_follow_the_log_log_interpolation(mock_root):
    source = Component("cib", seed=4, root=mock_root, nside=NSIDE, release="mock")
    maps = [mmdl.open_product(4, "cib", f, root=mock_root, release="mock").values.astype(float)
            for f in products.FREQUENCIES_GHZ]
    shape, wcs = fullsky_geometry(16.0)
    area = row_pixel_area(shape, wcs)[:, None]
    flux = np.stack([m * uk_to_jysr(f) * area for m, f in zip(maps, products.FREQUENCIES_GHZ)], -1)
    iy, ix = np.nonzero((flux > 0).all(-1))
    assert len(iy) > 100 and not ((flux != 0).any(-1) & ~(flux > 0).all(-1)).any()
    # scipy's linear interpolation of ln S in ln nu, its end segments extended beyond 30 and 350 GHz
    log_s = interp1d(np.log(products.FREQUENCIES_GHZ), np.log(flux[iy, ix]), axis=-1,
                     fill_value="extrapolate")
    pix = hp.ang2pix(NSIDE, np.pi / 2 - row_dec(shape, wcs)[iy], np.mod(col_ra(shape, wcs)[ix], 2 * np.pi))
    for nu in (25.0, 120.0, 250.0, 600.0):
        want = np.bincount(pix, np.exp(log_s(np.log(nu))), minlength=12 * NSIDE**2) / hp.nside2pixarea(NSIDE)
        got = source.get_emission(nu * u.GHz)[0].to_value(u.Jy / u.sr,
                                                          equivalencies=u.cmb_equivalencies(nu * u.GHz))
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6 * want.max())


def test_bad_input_is_refused(two_seeds):
    root, _ = two_seeds
    before = sorted(root.rglob("*"))
    with pytest.raises(ValueError, match="serves cmb, ksz, tsz, cib, radio"):
        Component("dust", seed=0, root=root, nside=NSIDE)
    with pytest.raises(ValueError, match="serves"):
        Component("kappa", seed=0, root=root, nside=NSIDE)
    for nside in (100, 0, -64, 64.0, True, None, 2**30):
        with pytest.raises(ValueError, match="power of two"):
            Component("tsz", seed=0, root=root, nside=nside)
    with pytest.raises(ValueError, match="seed 7"):
        Component("tsz", seed=7, root=root, nside=NSIDE)
    comp = Component("tsz", seed=0, root=root, nside=NSIDE)
    for freqs in (10 * u.GHz, 1500 * u.GHz, np.linspace(15, 30, 4) * u.GHz):
        with pytest.raises(ValueError, match="20-1000 GHz"):
            comp.get_emission(freqs)
    with pytest.raises(ValueError, match="weights"):
        comp.get_emission(np.linspace(140, 150, 4) * u.GHz, np.ones(3))
    with pytest.raises(TypeError):
        comp.get_emission(148)
    with pytest.raises(AssertionError, match="same NSIDE"):
        pysm3.Sky(nside=2 * NSIDE, component_objects=[comp])
    assert sorted(root.rglob("*")) == before  # nothing written (no conversion, no alm cache)


@pytest.fixture(scope="module")
def persisted_root(module_tmp):
    """One stored realization (CAR, 16') with its HEALPix conversion persisted at nside 32."""
    root = module_tmp("pysm-persisted")
    write_realization(root, 0)
    persist(root, "mmdl", 0, "healpix", options=ConversionOptions(nside=32))
    return root


def as_stored(m, comp, nu):
    """A PySM map [uK_RJ] in the stored uK_CMB: sources via Jy/sr and mmdl's dB/dT, smooth maps by PySM."""
    if comp in ("cib", "radio"):
        return m.to_value(u.Jy / u.sr, equivalencies=u.cmb_equivalencies(nu * u.GHz)) / uk_to_jysr(nu)
    return to_cmb(m, nu)


def test_another_nside_than_the_persisted_conversion(persisted_root):
    root = persisted_root
    for comp in ("tsz", "cmb", "cib"):
        freq, stokes = (None, "T") if comp == "cmb" else (148, None)
        at32 = Component(comp, seed=0, root=root, nside=32).get_emission(148 * u.GHz)
        at64 = pysm3.Sky(nside=NSIDE, component_objects=[Component(comp, seed=0, root=root, nside=NSIDE)],
                         output_unit="uK_RJ").get_emission(148 * u.GHz)
        assert at64.shape == (3, 12 * NSIDE**2)
        # the CAR product converted at nside 64, as open_product does in a store without the conversion
        want = converted_product(root, "mmdl", 0, comp, freq, stokes, options=ConversionOptions(nside=NSIDE))
        np.testing.assert_allclose(as_stored(at64[0], comp, 148), want.values, rtol=1e-4,
                                   atol=1e-5 * np.abs(want.values).max())
        # at nside 32, the persisted maps
        stored32 = mmdl.open_product(0, comp, freq, "healpix", stokes, root).values
        np.testing.assert_allclose(as_stored(at32[0], comp, 148), stored32, rtol=1e-4,
                                   atol=1e-5 * np.abs(stored32).max())


def test_a_healpix_only_store_served_at_another_nside(tmp_path):
    """Band-limited (l <= 60) HEALPix maps stored at nside 64 only, served at 32: healpy's synthesis
    of the same alm at 32 (T, and Q/U with spin 2)."""
    lmax, rng = 60, np.random.default_rng(3)
    ell = np.arange(lmax + 1.0)
    cl = np.where(ell >= 2, 1 / np.maximum(ell, 1) ** 2, 0.0)
    alm = {k: hp.synalm(cl, lmax=lmax) for k in ("tsz", "E", "B", "T")}
    maps, npix = {}, 12 * NSIDE**2
    for p in products.PRODUCTS:
        if p.component in ("cib", "radio"):
            maps[p.key] = ((rng.random(npix) < 1e-3) * 10.0).astype(np.float32)
        elif p.component == "tsz":
            maps[p.key] = (hp.alm2map(alm["tsz"], NSIDE) * tsz_ratio(p.frequency)).astype(np.float32)
        elif p.component not in ("total", "cmb"):
            maps[p.key] = hp.alm2map(alm["T"], NSIDE).astype(np.float32)
    teb = np.array([alm["T"], alm["E"], alm["B"]])
    for s, m in zip("TQU", hp.alm2map(teb, NSIDE, pol=True)):
        maps[f"cmb_{s}"] = m.astype(np.float32)
    for nu in products.FREQUENCIES_GHZ:
        maps[f"total_{nu:03d}"] = sum(maps[k] for k in ("cmb_T", "ksz", f"tsz_{nu:03d}", f"cib_{nu:03d}",
                                                         f"radio_{nu:03d}"))
    write_maps(tmp_path, 0, maps, MapGeometry.healpix(NSIDE), pixelization="healpix")
    tsz = Component("tsz", seed=0, root=tmp_path, nside=32).get_emission(148 * u.GHz)
    np.testing.assert_allclose(to_cmb(tsz[0], 148), hp.alm2map(alm["tsz"], 32) * tsz_ratio(148), rtol=0,
                               atol=1e-4 * np.abs(tsz[0].value).max())
    cmb = to_cmb(Component("cmb", seed=0, root=tmp_path, nside=32).get_emission(148 * u.GHz), 148)
    np.testing.assert_allclose(cmb, hp.alm2map(teb, 32, pol=True), rtol=0, atol=1e-4 * np.abs(cmb).max())
