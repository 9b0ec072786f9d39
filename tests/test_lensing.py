"""The lensing backends (issue 18 item 2): ducc0 called directly against pixell's
``lens_map_curved`` (an independent implementation of the same lensing), bands against one call,
and the provenance that records the backend."""

import warnings

import ducc0
import numpy as np
import pytest
import zarr
from pixell import curvedsky, enmap, lensing
from skies import tiny_model_and_preset

from mmdl.geometry.harmonics import car_rings, mirror_order
from mmdl.pipeline import Preset, load_preset
from mmdl.pipeline.cmb import LENS_EPSILON, deflection_legendre, lensed_cmb, unlensed_teb
from mmdl.pipeline.provenance import portable_preset_record
from mmdl.pipeline.run import Realization

RES_ARCMIN, LMAX = 16.0, 1000


@pytest.fixture(scope="module")
def sky():
    """A 16' full sky, a kappa with an rms deflection of a few arcmin, and pixell's lensing of it."""
    shape, wcs = enmap.fullsky_geometry(res=np.deg2rad(RES_ARCMIN / 60), variant="fejer1")
    ell = np.arange(LMAX + 1.0)
    ckk = np.zeros(LMAX + 1)
    ckk[2:] = 1e-7 * (ell[2:] / 300) ** -1.0
    kappa_alm = curvedsky.rand_alm(ckk, seed=5)
    to_phi = np.zeros(LMAX + 1)
    to_phi[1:] = 2 / (ell[1:] * (ell[1:] + 1))
    phi_alm = curvedsky.almxfl(kappa_alm.astype(np.complex128), to_phi)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        ref = lensing.lens_map_curved((3,) + tuple(shape), wcs, phi_alm, unlensed_teb(4, LMAX),
                                      dtype=np.float64, output="lup", method="pixell")
    return {"shape": shape, "wcs": wcs, "kappa_alm": kappa_alm, "phi_alm": phi_alm,
            "pixell": [np.asarray(m) for m in ref]}


def lens(sky, backend, band_rows=None):
    shape = sky["shape"]
    unlensed, phi = np.zeros((3,) + tuple(shape), np.float32), np.zeros(shape, np.float32)
    lensed = lensed_cmb(4, sky["kappa_alm"], shape, sky["wcs"], LMAX, band_rows=band_rows, backend=backend,
                        unlensed=unlensed, phi=phi)
    return lensed, unlensed, phi[None]


def rel_rms(a, b):
    """Per component: rms(a - b) / rms(b)."""
    b = np.asarray(b).reshape(-1, *np.shape(b)[-2:])
    d = np.asarray(a).reshape(b.shape) - b
    return np.sqrt((d**2).mean(axis=(-2, -1)) / (b**2).mean(axis=(-2, -1)))


def test_ducc0_lensing_equals_pixells_lens_map_curved(sky):
    ref_l, ref_u, ref_p = sky["pixell"]
    assert rel_rms(ref_u, ref_l).min() > 0.05  # the lensing moves the maps by far more than the tolerance
    lensed, unlensed, phi = lens(sky, "ducc0")
    # ducc0's single precision against pixell's float64: 1.9e-7 to 2.3e-7 measured (the unlensed
    # maps and phi, plain float32 syntheses, 4e-8)
    assert rel_rms(lensed, ref_l).max() < 5e-7
    assert rel_rms(unlensed, ref_u).max() < 3e-7
    assert rel_rms(phi, ref_p).max() < 3e-7


def test_the_pixell_route_is_kept_and_agrees(sky):
    lensed, _, _ = lens(sky, "pixell")
    assert rel_rms(lensed, sky["pixell"][0]).max() < 3e-7


def test_bands_equal_one_call(sky):
    whole = lens(sky, "ducc0")
    banded = lens(sky, "ducc0", band_rows=100)  # 7 calls, the last of 75 rows; 100 rows cross sub-bands
    for a, b in zip(banded, whole):
        assert rel_rms(a, b).max() < 1e-7
    # a patch's rows across the equator (bands of rows with their mirrors) are the full sky's rows
    patch = lensed_cmb(4, sky["kappa_alm"], sky["shape"], sky["wcs"], LMAX, rows=(290, 410), band_rows=30)
    assert rel_rms(patch, whole[0][:, 290:410]).max() < 1e-7


def test_the_deflection_from_one_legendre_transform_equals_syntheses_on_the_rings(sky):
    shape, wcs = sky["shape"], sky["wcs"]
    phi = sky["phi_alm"].astype(np.complex64)
    leg = deflection_legendre(phi, LMAX, shape, wcs, (0, shape[0]))
    rows = mirror_order(np.arange(shape[0]), shape[0])[-200:]  # 100 rows about the equator and mirrors
    rings, _ = car_rings(shape, wcs, rows)
    direct = ducc0.sht.synthesis(alm=phi[None], spin=1, mode="DERIV1", lmax=LMAX, **rings)
    from_leg = ducc0.sht.experimental.leg2map(leg=np.ascontiguousarray(leg[:, rows]), nphi=rings["nphi"],
                                              phi0=rings["phi0"], ringstart=rings["ringstart"])
    assert rel_rms(from_leg[None], direct[None]).max() < 1e-6
    # held in a zarr work array (as the pipeline's cmb stage does), the lensed maps are the same
    store = zarr.create_array(zarr.storage.MemoryStore(), shape=leg.shape, dtype="complex64", fill_value=0)
    on_disk = lensed_cmb(4, sky["kappa_alm"], shape, wcs, LMAX, band_rows=100, deflection=store,
                         route="legendre")  # 675 rows < lmax 1000: "rings" by default
    assert np.array_equal(np.asarray(store), leg)
    assert rel_rms(on_disk, sky["pixell"][0]).max() < 5e-7
    rings = lensed_cmb(4, sky["kappa_alm"], shape, wcs, LMAX, band_rows=100, route="rings")
    assert rel_rms(on_disk, rings).max() < 1e-7  # the two routes: float32 rounding apart


def test_an_unknown_backend_is_refused(sky):
    with pytest.raises(ValueError, match="unknown lensing backend 'lenspix'; valid: pixell, ducc0"):
        lensed_cmb(0, sky["kappa_alm"], sky["shape"], sky["wcs"], LMAX, backend="lenspix")
    with pytest.raises(ValueError, match="deflection route 'legendre' is not one of ducc0's"):
        lensed_cmb(0, sky["kappa_alm"], sky["shape"], sky["wcs"], LMAX, backend="pixell", route="legendre")


def test_presets_choose_the_backend(tmp_path):
    assert load_preset("demo").lensing_backend == load_preset("paper").lensing_backend == "ducc0"
    fields = load_preset("demo").record()
    assert Preset(**{**fields, "lensing_backend": "pixell"}).lensing_backend == "pixell"
    with pytest.raises(ValueError, match="lensing_backend = 'lenspyx'; valid: pixell, ducc0"):
        Preset(**{**fields, "lensing_backend": "lenspyx"})
    del fields["lensing_backend"]
    assert Preset(**fields).lensing_backend == "ducc0"  # a preset file may leave it out


def test_provenance_records_the_backend_and_its_settings(tmp_path):
    model, preset = tiny_model_and_preset(tmp_path)
    fields = load_preset(str(preset)).record()
    for backend in ("ducc0", "pixell"):
        preset = Preset(**{**fields, "lensing_backend": backend})
        real = Realization(0, preset, tmp_path / backend, str(model))
        rec = portable_preset_record(real)
        assert rec["lensing_backend"] == backend
        lens_rec = rec["lensing"]
        assert lens_rec["backend"] == backend and lens_rec["epsilon"] == LENS_EPSILON[backend]
        assert lens_rec["precision"] == {"ducc0": "single", "pixell": "double"}[backend]
        assert lens_rec["lmax"] == real.preset.lmax_cmb == 312
        assert lens_rec["band_rows"] >= real.shape[0]  # a 16' sky is lensed in one call
        # 675 rows >= lmax 312: ducc0 takes the deflection of them all from one Legendre transform
        assert lens_rec["deflection"] == {"ducc0": "legendre", "pixell": "pixell"}[backend]
        assert set(lens_rec["versions"]) == {"ducc0", "pixell"}
