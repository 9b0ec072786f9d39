"""mmdl.observe: a point source gets the beam's FWHM and peak, power ratios equal (b_l w_l)^2 (healpy's
gauss_beam and pixwin), the CAR window equals pixell's apply_window, CAR and HEALPix agree, Q/U
are observed with spin 2, the result is lazy, bad input is refused."""

import healpy as hp
import numpy as np
import pytest
import xarray as xr
from pixell import curvedsky, enmap

import mmdl
from mmdl.beams import ARCMIN, beam_window, healpix_pixel_window, observe
from mmdl.geometry import fullsky_geometry
from mmdl.store import MapGeometry

NSIDE, RES, LMAX = 128, 30.0, 200


def healpix_da(m, nside=NSIDE, name="ksz"):
    geom = MapGeometry.healpix(nside)
    attrs = {"geometry": geom.attrs(), "units": "uK_CMB"}
    da = xr.DataArray(m.astype(np.float32), dims=("pix",), attrs=attrs, name=name)
    return da.chunk(pix=geom.chunks()[0])


def car_da(m, shape, wcs, name="ksz", **coords):
    geom = MapGeometry.car(shape, wcs)
    return xr.DataArray(np.asarray(m, np.float32), dims=("dec", "ra"), coords=geom.coords() | coords,
                        attrs={"geometry": geom.attrs(), "units": "uK_CMB"}, name=name).chunk(
                            dict(zip(geom.dims, geom.chunks())))


def random_alm(lmax=LMAX, seed=0):
    ell = np.arange(lmax + 1.0)
    cl = np.zeros(lmax + 1)
    cl[2:] = 1.0 / ell[2:] ** 1.5
    return curvedsky.rand_alm(cl, lmax=lmax, seed=seed)


def test_point_source_has_the_beams_fwhm_and_peak():
    nside, fwhm = 256, 120.0
    m = np.zeros(12 * nside**2)
    pix = hp.ang2pix(nside, np.radians(60.0), np.radians(30.0))
    flux = 1.0  # [uK sr]
    m[pix] = flux / hp.nside2pixarea(nside)
    out = observe(healpix_da(m, nside), fwhm, pixwin=False)
    assert out.chunks is not None
    v = out.values.astype(float)
    sigma = fwhm * ARCMIN / np.sqrt(8 * np.log(2))
    theta = hp.rotator.angdist(hp.pix2ang(nside, pix), hp.pix2ang(nside, np.arange(v.size)))
    near = theta < fwhm * ARCMIN
    # a Gaussian fit of the profile: ln v = ln v0 - theta^2 / (2 sigma^2)
    slope, _ = np.polyfit(theta[near] ** 2, np.log(v[near]), 1)
    assert np.sqrt(-1 / (2 * slope)) * np.sqrt(8 * np.log(2)) / ARCMIN == pytest.approx(fwhm, rel=5e-3)
    assert v.max() == pytest.approx(flux / (2 * np.pi * sigma**2), rel=1e-2)
    assert v.sum() * hp.nside2pixarea(nside) == pytest.approx(flux, rel=1e-4)


def healpy_pixwin(nside, lmax, pol=False):
    """healpy's tabulated pixel window, or None where healpy cannot fetch its file (offline)."""
    try:
        return hp.pixwin(nside, lmax=lmax, pol=pol)
    except OSError:
        return None


@pytest.mark.parametrize("pixwin", [False, True])
def test_healpix_power_ratio_is_beam_times_pixel_window_squared(pixwin):
    lmax = 2 * NSIDE
    window = np.ones(lmax + 1)
    if pixwin:  # healpy's table where it can be had, else the computed window (as observe does)
        table = healpy_pixwin(NSIDE, lmax)
        window = healpix_pixel_window(NSIDE, lmax) if table is None else table
    m = hp.alm2map(random_alm(lmax), NSIDE)  # band-limited at 2 nside: healpy's analysis is exact there
    out = observe(healpix_da(m), 40.0, pixwin=pixwin).values
    ratio = hp.anafast(out, lmax=lmax, iter=3) / hp.anafast(m, lmax=lmax, iter=3)
    expect = (hp.gauss_beam(40.0 * ARCMIN, lmax=lmax) * window) ** 2
    top = 3 * NSIDE // 2  # healpy's iterated analysis is accurate to 1e-4 up to here
    np.testing.assert_allclose(ratio[2:top], expect[2:top], rtol=1e-3)


# HEALPix's tabulated temperature window of nside 4 (pixel_window_n0004.fits) at l = 1 and 16, as
# printed by Healpix.jl's pixwin(4) docstring
NSIDE4_TABLE = {1: 0.9942340766588788, 16: 0.4222841034207188}


def test_computed_pixel_window_matches_healpix_tables():
    w = healpix_pixel_window(4, 16)
    assert w[0] == pytest.approx(1.0, abs=1e-12)
    assert w[1] == pytest.approx(NSIDE4_TABLE[1], rel=1e-6)
    assert w[16] == pytest.approx(NSIDE4_TABLE[16], rel=3e-4)
    assert np.all(np.diff(w) < 0)
    table = healpy_pixwin(NSIDE, 4 * NSIDE)
    if table is not None:  # the whole table, where healpy can fetch it
        np.testing.assert_allclose(healpix_pixel_window(NSIDE, 4 * NSIDE), table, rtol=3e-4)


def test_computed_pixel_window_is_the_response_to_pixel_averaging():
    """The cross spectrum of a map averaged over each nside-64 pixel (healpy's ud_grade of the
    map at nside 1024: 256 sub-pixels) with the map's own alm, over its C_l: w_l (binned by 16)."""
    nside, lmax = 64, 128
    alm = random_alm(lmax, seed=11)
    averaged = hp.ud_grade(hp.alm2map(alm, 16 * nside, lmax=lmax), nside)
    got = hp.alm2cl(hp.map2alm(averaged, lmax=lmax, iter=3), alm)[2:] / hp.alm2cl(alm)[2:]
    w = healpix_pixel_window(nside, lmax)[2:]
    bins = np.arange(0, len(got) - 15, 16)
    np.testing.assert_allclose(np.add.reduceat(got, bins)[:-1], np.add.reduceat(w, bins)[:-1], rtol=2e-3)


def test_polarized_window_offline_is_refused_not_guessed():
    qu = np.zeros((2, 12 * NSIDE**2), np.float32)
    da = xr.concat([healpix_da(qu[0], name="cmb").assign_coords(stokes="Q"),
                    healpix_da(qu[1], name="cmb").assign_coords(stokes="U")], dim="stokes")
    if healpy_pixwin(NSIDE, 10, pol=True) is None:
        with pytest.raises(ValueError, match="no polarized HEALPix pixel window for nside 128"):
            observe(da, 40.0, pixwin=True)
    else:
        np.testing.assert_array_equal(observe(da, 40.0, pixwin=True).values, 0.0)


def test_car_beam_and_pixell_window():
    shape, wcs = fullsky_geometry(RES)
    alm = random_alm()
    m = curvedsky.alm2map(alm, enmap.zeros(shape, wcs))
    beamed = observe(car_da(m, shape, wcs), 60.0, pixwin=False).values
    b = hp.gauss_beam(60.0 * ARCMIN, lmax=LMAX)
    got = curvedsky.map2alm(enmap.ndmap(beamed.astype(float), wcs), lmax=LMAX)
    np.testing.assert_allclose(got, hp.almxfl(alm, b), atol=1e-5 * np.abs(alm).max())
    windowed = observe(car_da(m, shape, wcs), 60.0, pixwin=True).values
    np.testing.assert_allclose(windowed, enmap.apply_window(enmap.ndmap(beamed.astype(float), wcs)),
                               atol=2e-5 * np.abs(beamed).max())


def test_car_and_healpix_agree():
    shape, wcs = fullsky_geometry(RES)
    alm = random_alm(seed=3)
    car = observe(car_da(curvedsky.alm2map(alm, enmap.zeros(shape, wcs)), shape, wcs), 90.0, pixwin=False)
    hpx = observe(healpix_da(hp.alm2map(alm, NSIDE)), 90.0, pixwin=False)
    a_car = curvedsky.map2alm(enmap.ndmap(car.values.astype(float), wcs), lmax=LMAX)
    a_hp = hp.map2alm(hpx.values.astype(float), lmax=LMAX, iter=3)
    np.testing.assert_allclose(a_car, a_hp, atol=2e-4 * np.abs(a_car).max())


def test_q_and_u_with_spin_two():
    shape, wcs = fullsky_geometry(RES)
    e, bm = random_alm(seed=5), random_alm(seed=6)
    qu = curvedsky.alm2map(np.array([e, bm]), enmap.zeros((2,) + shape, wcs), spin=2)
    da = xr.concat([car_da(qu[0], shape, wcs, name="cmb", stokes="Q"),
                    car_da(qu[1], shape, wcs, name="cmb", stokes="U")], dim="stokes")
    out = observe(da, 60.0, pixwin=False)
    assert list(out.stokes.values) == ["Q", "U"]
    got = curvedsky.map2alm(enmap.ndmap(out.values.astype(float), wcs), lmax=LMAX, spin=2)
    bl = beam_window(60.0, LMAX, spin=2)
    np.testing.assert_allclose(got[0], hp.almxfl(e, bl), atol=1e-5 * np.abs(e).max())
    np.testing.assert_allclose(got[1], hp.almxfl(bm, bl), atol=1e-5 * np.abs(e).max())
    with pytest.raises(ValueError, match="Q and U are observed together"):
        observe(da.sel(stokes="Q"), 60.0)


def test_stored_products_lazily_and_a_cutout(two_seeds):
    root, _ = two_seeds
    da = mmdl.open_product([0, 1], "ksz", root=root)
    out = mmdl.observe(da, 30.0)
    assert out.chunks is not None and out.dims == ("seed", "dec", "ra")
    assert out.attrs["beam_fwhm_arcmin"] == 30.0 and out.attrs["pixel_window"] is True
    one = mmdl.observe(mmdl.open_product(1, "ksz", root=root), 30.0)
    np.testing.assert_array_equal(out.sel(seed=1).values, one.values)
    hp_out = mmdl.observe(mmdl.open_product(0, "tsz", 90, root=root, pixelization="healpix"), 30.0,
                          pixwin=False)
    assert hp_out.shape == (12 * 256**2,) and hp_out.chunks is not None
    assert hp_out.attrs["pixel_window"] is False
    patch = mmdl.observe(mmdl.open_product(0, "ksz", root=root), 30.0, box=(10, 40, -20, 10))
    full = mmdl.observe(mmdl.open_product(0, "ksz", root=root), 30.0)
    np.testing.assert_array_equal(patch.values, mmdl.cutout(full, box=(10, 40, -20, 10)).values)


def test_bad_input_is_refused(two_seeds):
    root, _ = two_seeds
    da = mmdl.open_product(0, "ksz", root=root)
    for bad in (-1.0, float("nan"), "5"):
        with pytest.raises(ValueError, match="fwhm_arcmin"):
            observe(da, bad)
    with pytest.raises(ValueError, match="lmax"):
        observe(da, 5.0, lmax=0)
    with pytest.raises(ValueError, match="dec"):
        observe(da, 5.0, box=(10, 40, -20, 120))
    with pytest.raises(ValueError, match="full sky"):
        observe(mmdl.cutout(da, box=(10, 40, -20, 10)), 5.0)
    with pytest.raises(ValueError, match="geometry"):
        observe(xr.DataArray(np.zeros(10)), 5.0)
