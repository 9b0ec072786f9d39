"""The S10 layout and loader (on mock S10 files), rotations, patch datasets and their torch Dataset."""

import healpy
import numpy as np
import pytest
import zarr
from pixell import curvedsky, enmap

from mmdl import s10_layout
from mmdl.geometry import fullsky_geometry
from mmdl.mock import MockConfig, SourceModel, mock_sky, write_s10
from mmdl.sky import normalize
from mmdl.train import patches, s10

RES, LMAX = 16.0, 312
FAST = MockConfig(cib=SourceModel(60.0, 0.05, 300.0, 2.5, 1.5))


@pytest.fixture(scope="module")
def mock(module_tmp):
    shape, wcs = fullsky_geometry(RES)
    sky = mock_sky(5, shape, wcs, LMAX, MockConfig(cib=SourceModel(15.0, 0.05, 300.0, 2.5, 1.5)))
    d = write_s10(sky, module_tmp("s10"), nside=256)
    return sky, d


def test_s10_files_round_trip_to_the_mocks_car_maps(mock):
    sky, d = mock
    inputs = s10_layout.S10Inputs.open(d, replicate_octants=False)
    assert inputs.nside == 256
    got = s10.rotated_sky(inputs, 0, 0, sky.shape, sky.wcs, LMAX)
    want = sky.network_maps(flux_cut_mjy=7.0)
    # smooth maps: the S10 files hold them band-limited at lmax = 1.2 nside (the mock's haloes are
    # painted in pixel space, not band-limited), through HEALPix (healpy map2alm, 3 iterations):
    # residual RMS below 0.5 % of the map RMS of the band-limited mock
    for c, comp in enumerate(("kappa", "ksz", "tsz")):
        band_limited = np.asarray(curvedsky.alm2map(sky.alm(comp, LMAX), enmap.zeros(sky.shape, sky.wcs)))
        rel = np.sqrt(np.mean((got[c] - band_limited) ** 2) / np.mean(band_limited**2))
        assert rel < 5e-3, (c, rel)
    # sources: straight from the text catalogues into pixels, 0.75 undone/redone, 7 mJy cut
    for c in (3, 4):
        np.testing.assert_allclose(got[c], want[c], rtol=1e-5, atol=1e-6 * want[c].max())
    assert np.count_nonzero(got[3]) > 10000


def test_a_rotated_mock_keeps_its_tsz_a_decrement_and_its_haloes_whole(mock):
    sky, _ = mock
    same = s10.rotated_sky(sky, 0, 0, sky.shape, sky.wcs, LMAX)
    for c, comp in enumerate(("kappa", "ksz", "tsz")):  # no rotation: the mock's own maps
        np.testing.assert_allclose(same[c], sky.maps[comp], atol=1e-4 * np.abs(sky.maps[comp]).max())
    turned = s10.rotated_sky(sky, 45, 40, sky.shape, sky.wcs, LMAX)
    assert turned[2].max() <= 0.0 and turned[2].min() < 0  # repainted, not rotated through alm
    area = enmap.pixsizemap(sky.shape, sky.wcs)
    np.testing.assert_allclose((turned[2] * area).sum(), (sky.maps["tsz"] * area).sum(), rtol=2e-3)


def test_rotations_are_the_references_25():
    rots = s10.rotations()
    assert len(rots) == 25 and len(set(rots)) == 25
    assert (0, 0) in rots and (15, 0) not in rots and (75, 80) in rots


def test_rotation_moves_sources_as_the_euler_angles_say():
    # Rz(psi) alone is a shift in RA by psi; Ry(90 deg) takes the north pole to (ra 0, dec 0)
    ra, dec = s10.rotate_positions([10.0], [20.0], 30, 0)
    np.testing.assert_allclose([ra[0], dec[0]], [40.0, 20.0], atol=1e-10)
    ra, dec = s10.rotate_positions([0.0], [90.0], 0, 90)
    np.testing.assert_allclose(dec[0], 0.0, atol=1e-10)
    assert abs(np.mod(ra[0] + 180, 360) - 180) < 1e-8
    # and healpy's alm rotation moves a narrow blob to the same place
    nside, lmax = 256, 500
    m = np.zeros(healpy.nside2npix(nside))
    theta0, phi0 = np.radians(90 - 12.0), np.radians(33.0)
    m[healpy.ang2pix(nside, theta0, phi0)] = 1.0
    alm = healpy.almxfl(healpy.map2alm(m, lmax=lmax), healpy.gauss_beam(np.radians(0.5), lmax))
    rotated = healpy.alm2map(s10.rotate_alm(alm, 45, 40), nside)
    peak = healpy.pix2ang(nside, int(np.argmax(rotated)), lonlat=True)
    ra, dec = s10.rotate_positions([33.0], [12.0], 45, 40)
    dist = healpy.rotator.angdist([ra[0], dec[0]], list(peak), lonlat=True)
    assert np.degrees(dist) < 2 * healpy.nside2resol(nside, arcmin=True) / 60


def test_rotation_preserves_the_power_spectrum(mock):
    sky, _ = mock
    alm = sky.alm("kappa")
    shape, wcs = sky.shape, sky.wcs
    rotated = s10.synthesize_rows(s10.rotate_alm(alm, 60, 80), shape, wcs)
    cl0 = curvedsky.alm2cl(alm)
    cl1 = curvedsky.alm2cl(curvedsky.map2alm(enmap.ndmap(rotated.astype(float), wcs), lmax=LMAX))
    np.testing.assert_allclose(cl1[2:], cl0[2:], rtol=1e-4)


def test_catalogue_sources_rotated_land_in_their_pixels(mock):
    sky, d = mock
    inputs = s10_layout.S10Inputs.open(d, replicate_octants=False)
    ra, dec, s148 = inputs.sources("radio")
    from mmdl.geometry import row_pixel_area
    from mmdl.sky import uk_to_mjy

    out = s10.rotated_sky(inputs, 45, 40, sky.shape, sky.wcs, LMAX, flux_cut_mjy=None)[4]
    mjy = uk_to_mjy(out, 148, row_pixel_area(sky.shape, sky.wcs)[:, None])
    assert mjy.sum() == pytest.approx(s148.sum(), rel=1e-5)  # every source placed once
    for i in np.argsort(s148)[-5:]:  # the brightest sources sit in the pixels the rotation says
        ra2, dec2 = s10.rotate_positions(ra[i:i + 1], dec[i:i + 1], 45, 40)
        y, x = np.rint(enmap.sky2pix(sky.shape, sky.wcs, np.radians([dec2[0], ra2[0]]))).astype(int)
        assert mjy[min(y, sky.shape[0] - 1), x % sky.shape[1]] >= s148[i] * (1 - 1e-5)


def test_bad_s10_inputs_are_named(tmp_path, mock):
    _, d = mock
    with pytest.raises(FileNotFoundError, match="IRgal_S_3.dat"):
        bad = tmp_path / "missing"
        bad.mkdir()
        for f in d.iterdir():
            if f.name != "IRgal_S_3.dat":
                (bad / f.name).symlink_to(f)
        s10_layout.S10Inputs.open(bad)
    with pytest.raises(ValueError, match="nside 256, expected 8192"):
        s10_layout.S10Inputs.open(d, nside=8192)
    units = tmp_path / "units"
    units.mkdir()
    for f in d.iterdir():
        (units / f.name).symlink_to(f)
    (units / s10_layout.map_file("tsz")).unlink()
    healpy.write_map(units / s10_layout.map_file("tsz"), np.zeros(healpy.nside2npix(256), np.float32),
                     column_units="uK")
    with pytest.raises(ValueError, match="units 'uK', expected Jy/sr"):
        s10_layout.S10Inputs.open(units)
    cat = tmp_path / "radio.cat"
    cat.write_text("# header\n1 10.0 20.0 0.1 1 2 3 4 5 6\n2 10.0 twenty 0.1 1 2 3 4 5 6\n")
    with pytest.raises(ValueError, match="line 3"):
        s10_layout.read_catalog(cat)


def test_octant_replication_covers_the_sky():
    ra, dec, f = s10_layout.replicate_octants(np.array([10.0]), np.array([30.0]), np.array([1.0]))
    assert sorted(zip(np.round(ra), np.round(dec), strict=True)) == sorted(
        (r, s * 30.0) for r in (10.0, 100.0, 190.0, 280.0) for s in (1, -1))
    assert f.tolist() == [1.0] * 8


# ----------------------------------------------------------------------------- patches

def _skies(seed=0):
    """A sky per rotation on the 16' |dec| < 10 band: the mock rotated (smooth maps and sources)."""
    config = MockConfig(cib=SourceModel(15.0, 0.05, 300.0, 2.5, 1.5))
    sky = mock_sky(seed, *fullsky_geometry(RES), LMAX, config)
    shape, wcs = patches.band_geometry(RES, 10.0)
    alms, bands = {}, {}

    def band(psi, theta):  # deterministic, so kept for the datasets made of it again
        if (psi, theta) not in bands:
            bands[psi, theta] = s10.rotated_sky(sky, psi, theta, shape, wcs, LMAX, alms=alms)
        return bands[psi, theta]

    return band


@pytest.fixture(scope="module")
def dataset(module_tmp):
    base = module_tmp("patches")
    rots = s10.rotations()[:4]
    counts = {"train": 40, "validation": 12, "test": 9}
    sky = _skies()
    path = patches.prepare_patches(base / "p.zarr", sky, rots, counts, tile=32, res_arcmin=RES,
                                   seed=7, source="mock seed 0", progress=False)
    return {"path": path, "base": base, "rots": rots, "counts": counts, "sky": sky}


def test_patch_dataset_counts_splits_and_provenance(dataset):
    g = zarr.open_group(str(dataset["path"]), mode="r")
    for split, n in dataset["counts"].items():
        assert g[split].shape == (n, 5, 32, 32)
        assert np.isfinite(g[split][:]).all()
        rot = g[f"{split}_index"][:, 0]
        np.testing.assert_array_equal(np.bincount(rot, minlength=4), patches.per_sky_counts(n, 4))
    keys = [set(map(tuple, g[f"{s}_index"][:])) for s in patches.SPLITS]
    assert sum(map(len, keys)) == sum(dataset["counts"].values())  # all distinct, splits disjoint
    assert g.attrs["provenance"]["seed"] == 7 and g.attrs["complete"]
    # a patch is exactly its rotation's band at the recorded corner
    r, y, x = g["test_index"][0]
    band = dataset["sky"](*dataset["rots"][r])
    cols = np.arange(x, x + 32) % band.shape[-1]
    np.testing.assert_array_equal(g["test"][0], band[:, y:y + 32][:, :, cols])


def test_patches_are_reproducible_by_seed(dataset, tmp_path):
    again = patches.prepare_patches(tmp_path / "q.zarr", dataset["sky"], dataset["rots"], dataset["counts"],
                                    tile=32, res_arcmin=RES, seed=7, progress=False)
    other = patches.prepare_patches(tmp_path / "r.zarr", dataset["sky"], dataset["rots"], dataset["counts"],
                                    tile=32, res_arcmin=RES, seed=8, progress=False)
    a, b, c = (zarr.open_group(str(p), mode="r") for p in (dataset["path"], again, other))
    np.testing.assert_array_equal(a["train"][:], b["train"][:])
    assert not np.array_equal(a["train_index"][:], c["train_index"][:])


def test_killed_preparation_resumes_and_nothing_partial_is_visible(dataset, tmp_path):
    calls = []

    def flaky(psi, theta):
        calls.append((psi, theta))
        if len(calls) == 3:
            raise KeyboardInterrupt  # killed during the third rotation
        return dataset["sky"](psi, theta)

    out = tmp_path / "k.zarr"
    with pytest.raises(KeyboardInterrupt):
        patches.prepare_patches(out, flaky, dataset["rots"], dataset["counts"], tile=32, res_arcmin=RES,
                                seed=7, progress=False)
    assert not out.exists() and (tmp_path / "k.zarr.partial").exists()
    patches.prepare_patches(out, flaky, dataset["rots"], dataset["counts"], tile=32, res_arcmin=RES,
                            seed=7, progress=False)
    assert calls[3:] == dataset["rots"][2:]  # resumed at the third rotation
    a, b = (zarr.open_group(str(p), mode="r") for p in (dataset["path"], out))
    for s in patches.SPLITS:
        np.testing.assert_array_equal(a[s][:], b[s][:])


def test_normalisation_statistics_of_the_validation_split(dataset):
    table = patches.dataset_normalization(dataset["path"])
    v = zarr.open_array(str(dataset["path"] / "validation"), mode="r")[:].astype(float)
    for c, name in enumerate(patches.CHANNELS):
        x = v[:, c]
        if name in patches.LOG_CHANNELS:
            assert table[name].log_scale == pytest.approx(x.std(), rel=1e-6)
            x = np.sign(x) * np.log1p(np.abs(x) / x.std())
        assert table[name].mean == pytest.approx(x.mean(), rel=1e-6, abs=1e-9)
        assert table[name].std == pytest.approx(x.std(), rel=1e-6)


def test_bad_patch_requests(dataset, tmp_path):
    with pytest.raises(FileExistsError):
        patches.prepare_patches(dataset["path"], dataset["sky"], dataset["rots"], {"train": 1}, tile=32,
                                res_arcmin=RES, progress=False)
    with pytest.raises(ValueError, match="fewer than one"):
        patches.prepare_patches(tmp_path / "x.zarr", dataset["sky"], dataset["rots"], {"train": 1}, tile=128,
                                res_arcmin=RES, progress=False)
    with pytest.raises(ValueError, match="unknown split"):
        patches.prepare_patches(tmp_path / "y.zarr", dataset["sky"], dataset["rots"], {"training": 1},
                                res_arcmin=RES, progress=False)


def test_torch_dataset_with_spawned_workers(dataset):
    import torch

    ds = patches.PatchDataset(dataset["path"], "validation", flips=False)
    raw = zarr.open_array(str(dataset["path"] / "validation"), mode="r")[3]
    want = np.stack([normalize(raw[c], n, ds.normalization) for c, n in enumerate(patches.CHANNELS)])
    np.testing.assert_allclose(ds[3].numpy(), want, rtol=1e-6)
    loader = torch.utils.data.DataLoader(patches.PatchDataset(dataset["path"], "train"), batch_size=8,
                                         num_workers=2, multiprocessing_context="spawn")
    batches = list(loader)
    assert sum(len(b) for b in batches) == 40 and batches[0].shape == (8, 5, 32, 32)
    assert all(torch.isfinite(b).all() for b in batches)
