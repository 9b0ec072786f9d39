"""Transforms of mmdl.geometry.harmonics against pixell's and healpy's whole-map transforms, and
the analytic round trip of band-limited maps."""

import healpy as hp
import numpy as np
import pytest
from pixell import curvedsky, enmap

from mmdl.geometry import fullsky_geometry
from mmdl.geometry import harmonics as H

LMAX = 300


def _alm(ncomp, lmax=LMAX, seed=0):
    ell = np.arange(lmax + 1.0)
    cl = np.r_[0.0, 0.0, 1.0 / (ell[2:] + 20.0) ** 2]
    return np.array([curvedsky.rand_alm(cl, lmax=lmax, seed=seed + i) for i in range(ncomp)])


def _car_map(alm, shape, wcs, spin):
    """pixell's whole-map synthesis (ncomp, ny, nx) of ``alm`` (ncomp, nalm)."""
    if spin:
        return np.asarray(curvedsky.alm2map(alm, enmap.zeros((len(alm),) + shape, wcs), spin=spin))
    return np.asarray(curvedsky.alm2map(alm[0], enmap.zeros(shape, wcs)))[None]


def _rel(a, b):
    return float(np.sqrt(np.mean(np.abs(a - b) ** 2) / np.mean(np.abs(b) ** 2)))


@pytest.mark.parametrize("spin", [0, 2])
def test_banded_analysis_recovers_the_alm_of_a_band_limited_map(spin):
    shape, wcs = fullsky_geometry(15.0)  # 720 x 1440 rows: lmax 300 is well inside the band limit
    alm = _alm(2 if spin else 1)
    m = _car_map(alm, shape, wcs, spin).astype(np.float32)
    got = H.car_map2alm_bands(lambda a, b: m[:, a:b], shape, wcs, LMAX, spin=spin, band=100)
    assert got.dtype == np.complex64 and got.shape == alm.shape
    assert _rel(got, alm) < 1e-5  # float32 maps: the alm to single-precision rounding
    pixell = curvedsky.map2alm(enmap.ndmap(m if spin else m[0], wcs), lmax=LMAX, spin=spin)
    assert _rel(got, np.atleast_2d(pixell)) < 1e-5


def test_banded_analysis_of_empty_bands():
    shape, wcs = fullsky_geometry(30.0)
    zeros = H.car_map2alm_bands(lambda a, b: np.zeros((1, b - a, shape[1])), shape, wcs, 100)
    assert zeros.shape == (1, 101 * 102 // 2) and not zeros.any()
    alm = _alm(1, 100)
    m = np.asarray(curvedsky.alm2map(alm[0], enmap.zeros(shape, wcs)), np.float32)
    m[: shape[0] // 2] = 0  # a patch-like map: its southern bands empty
    got = H.car_map2alm_bands(lambda a, b: m[None, a:b], shape, wcs, 100, band=60)
    assert _rel(got[0], curvedsky.map2alm(enmap.ndmap(m, wcs), lmax=100)) < 1e-5


@pytest.mark.parametrize("spin", [0, 2])
@pytest.mark.parametrize("rows", [(0, 720), (100, 460), (100, 130)])  # Legendre (all, some rows), banded
def test_car_row_synthesis_equals_pixells_whole_map(spin, rows):
    shape, wcs = fullsky_geometry(15.0)
    alm = _alm(2 if spin else 1).astype(np.complex64)
    want = _car_map(alm, shape, wcs, spin)
    synth = H.car_row_synthesis(alm, LMAX, shape, wcs, spin=spin, rows=rows)
    for y0 in range(rows[0], rows[1], 97):
        y1 = min(y0 + 97, rows[1])
        got = synth(y0, y1)
        assert got.dtype == np.float32 and _rel(got, want[:, y0:y1]) < 1e-5


def test_a_map_narrower_than_the_sky_is_synthesised_by_pixell_and_refused_by_the_analysis():
    shape, wcs = enmap.geometry(np.radians([[-20, 40], [20, 0]]), res=np.radians(0.25))  # 40 deg of RA
    alm = _alm(1, 200).astype(np.complex64)
    want = np.asarray(curvedsky.alm2map(alm[0], enmap.zeros(shape, wcs)))
    got = H.car_row_synthesis(alm, 200, shape, wcs)(0, shape[0])[0]
    assert _rel(got, want) < 1e-5
    with pytest.raises(ValueError, match="span 360 deg"):
        H.car_map2alm_bands(lambda a, b: np.zeros((1, b - a, shape[1])), shape, wcs, 200)


@pytest.mark.parametrize("spin", [0, 2])
def test_healpix_legendre_pixels_equal_healpy(spin):
    nside = 128
    alm = _alm(2 if spin else 1).astype(np.complex64)
    if spin:
        want = np.array(hp.alm2map([np.zeros_like(alm[0]), *alm.astype(np.complex128)], nside, lmax=LMAX))[1:]
    else:
        want = hp.alm2map(alm[0].astype(np.complex128), nside, lmax=LMAX)[None]
    leg = H.healpix_legendre(alm, LMAX, nside, spin)
    npix = 12 * nside**2
    for p0, p1 in [(0, 1000), (1000, 77777), (77777, npix)]:  # ranges that start and end inside rings
        assert _rel(H.legendre_pixels(leg, nside, p0, p1), want[:, p0:p1]) < 1e-5
        assert _rel(H.synthesize_healpix_block(alm, LMAX, nside, p0, p1, spin), want[:, p0:p1]) < 1e-5
