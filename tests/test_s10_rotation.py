"""The S10 alm rotation on ducc0: its Euler-angle convention against healpy's and against the
positions rotated_sky moves its sources to; the stacked rotation inside rotated_sky."""

import ducc0
import healpy
import numpy as np
import pytest
from pixell import curvedsky, enmap

from mmdl import s10_layout
from mmdl.geometry import fullsky_geometry
from mmdl.mock import MockConfig, SourceModel, mock_sky, write_s10
from mmdl.train import s10

LMAX = 96


def random_alm(lmax, seed, ncomp=None):
    """A real field's alm (healpy order): unit-variance complex, real at m = 0."""
    rng = np.random.default_rng(seed)
    n = (lmax + 1) * (lmax + 2) // 2
    shape = (n,) if ncomp is None else (ncomp, n)
    alm = rng.standard_normal(shape) + 1j * rng.standard_normal(shape)
    alm[..., :lmax + 1] = alm[..., :lmax + 1].real
    return alm


def healpy_rotated(alm, psi_rad, theta_rad, phi_rad=0.0):
    out = np.array(alm, copy=True)
    healpy.rotate_alm(out, psi_rad, theta_rad, phi_rad)
    return out


@pytest.mark.parametrize("angles", [(0.3, 0.7, 0.0), (-1.1, 2.0, 0.0), (0.4, -0.9, 1.3), (0.0, 0.0, 2.5),
                                    (np.pi, np.pi / 2, -np.pi / 3)])
def test_ducc0_takes_healpys_euler_angles(angles):
    # same (psi, theta, phi), same active ZYZ rotation, signs included
    alm = random_alm(LMAX, 1)
    got = ducc0.sht.rotate_alm(alm, LMAX, *angles, 1)
    want = healpy_rotated(alm, *angles)
    assert np.abs(got - want).max() < 1e-10 * np.abs(want).max()


@pytest.mark.parametrize(("psi", "theta"), [(0, 20), (15, 40), (75, 80), (45, 0), (-30, 60), (30, -60)])
def test_rotate_alm_equals_healpy_for_the_training_angles(psi, theta):
    alm = random_alm(LMAX, 2, ncomp=3)
    got = s10.rotate_alm(alm, psi, theta)  # the stack, one rotation for all
    for c in range(3):
        want = healpy_rotated(alm[c], np.radians(psi), np.radians(theta))
        assert np.abs(got[c] - want).max() < 1e-10 * np.abs(want).max(), c
    one = s10.rotate_alm(alm[1], psi, theta)
    np.testing.assert_allclose(one, got[1], rtol=0, atol=1e-12 * np.abs(got).max())
    assert np.array_equal(s10.rotate_alm(alm, 0, 0), alm)  # identity: a copy


def test_rotated_alm_carries_a_feature_from_v_to_r_v():
    # the active convention: f_rotated(R v) = f(v) at any point, R = rotation_matrix(psi, theta)
    alm = random_alm(LMAX, 3)
    rng = np.random.default_rng(4)
    v = rng.standard_normal((3, 200))
    v /= np.linalg.norm(v, axis=0)

    def evaluate(a, vec):
        loc = np.stack([np.arccos(np.clip(vec[2], -1, 1)), np.mod(np.arctan2(vec[1], vec[0]), 2 * np.pi)], 1)
        return ducc0.sht.synthesis_general(alm=a[None], spin=0, lmax=LMAX, loc=loc, epsilon=1e-12)[0]

    for psi, theta in [(45, 40), (15, 80), (-60, 20)]:
        moved = evaluate(s10.rotate_alm(alm, psi, theta), s10.rotation_matrix(psi, theta) @ v)
        np.testing.assert_allclose(moved, evaluate(alm, v), rtol=0, atol=1e-9 * np.abs(moved).max())
    # and rotate_positions is the same R on (ra, dec)
    ra, dec = np.degrees(np.arctan2(v[1], v[0])), np.degrees(np.arcsin(v[2]))
    ra2, dec2 = s10.rotate_positions(ra, dec, 45, 40)
    r2, d2 = np.radians(ra2), np.radians(dec2)
    np.testing.assert_allclose(np.array([np.cos(d2) * np.cos(r2), np.cos(d2) * np.sin(r2), np.sin(d2)]),
                               s10.rotation_matrix(45, 40) @ v, atol=1e-12)


def test_rotate_alm_names_a_bad_shape():
    with pytest.raises(ValueError, match="nalm"):
        s10.rotate_alm(np.zeros(7, complex), 10, 20)
    with pytest.raises(ValueError, match="nalm"):
        s10.rotate_alm(np.zeros((2, 2, 6), complex), 10, 20)


def test_rotated_sky_rotates_its_smooth_maps_as_healpy_does(tmp_path):
    res, lmax = 60.0, 90
    shape, wcs = fullsky_geometry(res)
    sky = mock_sky(2, shape, wcs, lmax, MockConfig(cib=SourceModel(2.0, 0.05, 300.0, 2.5, 1.5)))
    inputs = s10_layout.S10Inputs.open(write_s10(sky, tmp_path, nside=64), replicate_octants=False)
    alms = {}
    got = s10.rotated_sky(inputs, 30, 60, shape, wcs, lmax, alms=alms)
    for c, comp in enumerate(("kappa", "ksz", "tsz")):
        turned = healpy_rotated(alms[comp], np.radians(30), np.radians(60))
        want = np.asarray(curvedsky.alm2map(turned, enmap.zeros(shape, wcs)))
        np.testing.assert_allclose(got[c], want, rtol=0, atol=1e-6 * np.abs(want).max())
