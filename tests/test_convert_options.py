"""Conversions (issue 17 items 3-5): the band limit from the product's own resolution, nside /
lmax / ordering / coord options, HEALPix nside <= 128 to CAR, caches keyed by the source's content,
read-only stores."""

import os
import subprocess
import sys
import tempfile
import textwrap

import healpy as hp
import numpy as np
import pytest
from astropy import units as u
from astropy.coordinates import SkyCoord
from pixell import curvedsky, enmap
from skies import realization_maps, write_maps, write_realization

import mmdl
from mmdl import geometry, products
from mmdl.cli import main
from mmdl.convert import persist
from mmdl.readers.zarr_group import StaleProductWarning
from mmdl.store import MapGeometry, group_path


def flat_car(shape, wcs, lmax, seed):
    """A CAR map of a white spectrum up to ``lmax`` (most of its variance near the band limit)."""
    cl = np.ones(lmax + 1)
    cl[:2] = 0
    alm = curvedsky.rand_alm(cl, lmax=lmax, seed=seed)
    return np.asarray(curvedsky.alm2map(alm, enmap.zeros(shape, wcs)))


def car_variance(m, shape, wcs):
    area = np.asarray(enmap.pixsizemap(shape, wcs))
    return float((m**2 * area).sum() / area.sum())


@pytest.fixture(scope="module")
def flat_sky(module_tmp):
    """A 16' realization whose tsz (148 GHz) has a white spectrum to l = 640 (CAR band limit 675)."""
    root = module_tmp("flat")
    maps, shape, wcs = realization_maps(6)
    maps["tsz_148"] = flat_car(shape, wcs, 640, 61).astype(np.float32)
    write_maps(root, 6, maps, MapGeometry.car(shape, wcs))
    return root, maps, shape, wcs


def test_smooth_fields_keep_their_variance_to_the_band_limit(flat_sky):
    root, maps, shape, wcs = flat_sky
    h = mmdl.open_product(6, "tsz", 148, pixelization="healpix", root=root)
    assert h.attrs["conversion_lmax"] == 675  # 180 deg / 16' (below nside 256's 767)
    ratio = float(np.mean(h.values.astype(float) ** 2)) / car_variance(maps["tsz_148"], shape, wcs)
    assert abs(ratio - 1) < 0.01
    # the spec's old limit (10000 * 0.5 / 16 = 312) keeps about a quarter of this map's variance
    low = mmdl.open_product(6, "tsz", 148, pixelization="healpix", root=root, lmax=312)
    assert low.attrs["conversion_lmax"] == 312
    assert float(np.mean(low.values.astype(float) ** 2)) / car_variance(maps["tsz_148"], shape, wcs) < 0.3


def test_healpix_to_car_keeps_variance_and_works_at_low_nside(tmp_path):
    for nside, lmax in ((256, 500), (128, 300), (64, 150)):
        cl = np.ones(lmax + 1)
        cl[:2] = 0
        alm = hp.synalm(cl, lmax=lmax, new=True)
        hmap = hp.alm2map(alm, nside, lmax=lmax).astype(np.float32)
        maps = {p.key: hmap for p in products.PRODUCTS}
        write_maps(tmp_path, nside, maps, MapGeometry.healpix(nside), release="hp", pixelization="healpix")
        car = mmdl.open_product(nside, "kappa", pixelization="car", root=tmp_path, release="hp")
        shape = car.shape
        assert shape[0] == int(np.ceil(180 * 60 / (0.5 * 8192 / nside)))  # whole rows, no coarser
        _, wcs = geometry.fullsky_geometry(180 * 60 / shape[0])
        truth = np.asarray(curvedsky.alm2map(alm.astype(np.complex128), enmap.zeros(shape, wcs)))
        v = car.values.astype(float)
        assert abs(car_variance(v, shape, wcs) / car_variance(truth, shape, wcs) - 1) < 0.01
        assert np.sqrt(np.mean((v - truth) ** 2) / np.mean(truth**2)) < 1e-2
    low = mmdl.open_product(128, "kappa", pixelization="car", root=tmp_path, release="hp")
    assert low.shape == (338, 676)  # 32' does not divide 180 deg: 338 rows of 31.95'



def test_nest_ordering_is_the_ring_map_reordered(flat_sky):
    root, _maps, _shape, _wcs = flat_sky
    for comp, freq in (("kappa", None), ("radio", 90)):
        ring = mmdl.open_product(6, comp, freq, pixelization="healpix", root=root).values
        nest = mmdl.open_product(6, comp, freq, pixelization="healpix", root=root, ordering="NEST")
        assert nest.attrs["geometry"]["ordering"] == "NEST"
        assert nest.attrs["geometry"]["fits"]["ORDERING"] == "NESTED"
        np.testing.assert_allclose(nest.values, hp.reorder(ring, r2n=True), rtol=1e-6, atol=1e-6)


def test_galactic_frame_matches_astropy_and_keeps_flux(tmp_path):
    maps, shape, wcs = write_realization(tmp_path, 8)
    gal = mmdl.open_product(8, "kappa", pixelization="healpix", root=tmp_path, coord="galactic")
    assert gal.attrs["geometry"]["fits"]["COORDSYS"] == "G"
    # the equatorial map's harmonic series evaluated where astropy puts each galactic pixel centre
    lon, lat = hp.pix2ang(256, np.arange(12 * 256**2), lonlat=True)
    icrs = SkyCoord(l=lon * u.deg, b=lat * u.deg, frame="galactic").icrs
    alm = curvedsky.map2alm(enmap.ndmap(maps["kappa"].astype(float), wcs), lmax=675)
    expect = curvedsky.alm2map_pos(alm, np.radians([icrs.dec.deg, icrs.ra.deg]))
    rel = np.sqrt(np.mean((gal.values - expect) ** 2) / np.mean(expect**2))
    assert rel < 1e-4
    src = maps["radio_148"]
    g = mmdl.open_product(8, "radio", 148, pixelization="healpix", root=tmp_path, coord="galactic").values
    flux = (src * np.asarray(enmap.pixsizemap(shape, wcs))).sum()
    assert g.sum() * hp.nside2pixarea(256) == pytest.approx(flux, rel=1e-6)


def test_bad_options_are_refused_by_name(flat_sky):
    root, _maps, _shape, _wcs = flat_sky
    with pytest.raises(ValueError, match="unknown ordering 'ZIGZAG'; valid: RING, NEST"):
        mmdl.open_product(6, "kappa", pixelization="healpix", root=root, ordering="ZIGZAG")
    with pytest.raises(ValueError, match="unknown coord 'ecliptic'"):
        mmdl.open_product(6, "kappa", pixelization="healpix", root=root, coord="ecliptic")
    with pytest.raises(ValueError, match="nside and ordering choose a HEALPix target"):
        mmdl.open_product(6, "kappa", root=root, nside=128)
    with pytest.raises(ValueError, match="stored maps are not converted again"):
        mmdl.open_product(6, "kappa", root=root, coord="galactic")
    small = mmdl.open_product(6, "kappa", pixelization="healpix", root=root, nside=128)
    assert small.shape == (12 * 128**2,) and small.attrs["conversion_lmax"] == 383


def test_caches_follow_the_content_of_their_source(tmp_path, recwarn):
    maps, shape, wcs = write_realization(tmp_path, 9)
    before = mmdl.open_product(9, "kappa", pixelization="healpix", root=tmp_path).values
    persist(tmp_path, "mmdl", 9, "healpix")
    new = dict(maps, kappa=(3 * maps["kappa"]).astype(np.float32))
    write_maps(tmp_path, 9, new, MapGeometry.car(shape, wcs), overwrite=True)  # generate --force
    after = mmdl.open_product(9, "kappa", root=tmp_path, pixelization="car")
    np.testing.assert_array_equal(after.values, new["kappa"])
    alm_dir = group_path(tmp_path, "mmdl", 9, "car").parent / "alm"
    with pytest.warns(StaleProductWarning, match="rerun `mmdl convert --force`"):
        mmdl.open_product(9, "kappa", pixelization="healpix", root=tmp_path)
    assert main(["verify", "--root", str(tmp_path)]) == 1  # the persisted copy is stale
    persist(tmp_path, "mmdl", 9, "healpix", force=True)  # convert --force: from the new content
    np.testing.assert_allclose(mmdl.open_product(9, "kappa", pixelization="healpix", root=tmp_path).values,
                               3 * before, rtol=1e-4, atol=1e-5 * np.abs(before).max() * 3)
    assert main(["verify", "--root", str(tmp_path)]) == 0
    assert len(list(alm_dir.glob("car-kappa-*.zarr"))) == 1  # the old content's entry is gone


def test_ingest_force_with_a_changed_map_converts_the_new_one(tmp_path):
    from mmdl.interchange import export_seed, ingest_tree

    root = tmp_path / "a"
    write_realization(root, 2)
    export_seed(root, 2, tmp_path / "fits")
    other = tmp_path / "b"
    ingest_tree(tmp_path / "fits", root=other, release="ref")
    first = mmdl.open_product(2, "kappa", pixelization="healpix", root=other, release="ref").values
    path = tmp_path / "fits" / "00002" / "kappa_00002.fits"
    m = enmap.read_map(str(path))
    enmap.write_map(str(path), m * 2)
    ingest_tree(tmp_path / "fits", root=other, release="ref", force=True)
    second = mmdl.open_product(2, "kappa", pixelization="healpix", root=other, release="ref").values
    np.testing.assert_allclose(second, 2 * first, rtol=1e-5, atol=1e-6 * np.abs(first).max())


READER = textwrap.dedent("""
    import os, sys
    import numpy as np
    import mmdl, mmdl.convert, mmdl.readers.api, mmdl.readers.converted, healpy, pixell.enmap, ducc0
    import concurrent.futures, dask.threaded
    root = sys.argv[1]
    if os.geteuid() == 0:  # root writes anywhere: become nobody, after the imports it needs
        os.setgid(65534)
        os.setuid(65534)
    if sys.argv[3]:  # set only now: the imports above, run as root, create cache folders there
        os.environ["XDG_CACHE_HOME"] = sys.argv[3]
    store = os.path.join(root, "store", "mmdl", "00005")
    assert not os.access(store, os.W_OK)
    try:
        open(os.path.join(store, "probe"), "w")
        raise SystemExit("the store is writable")
    except PermissionError:
        pass
    h = mmdl.open_product(5, "kappa", pixelization="healpix", root=root)
    np.save(sys.argv[2], h.values)
    print("ok", h.attrs["conversion_lmax"])
""")


@pytest.mark.parametrize("via", ["MMDL_CACHE", "user cache"])
def test_a_store_the_reader_cannot_write_converts_into_a_user_cache(via):
    base = tempfile.mkdtemp(prefix="mmdl-readonly-")
    try:
        os.chmod(base, 0o755)
        root = os.path.join(base, "root")
        write_realization(root, 5)
        cache = os.path.join(base, "cache")
        os.mkdir(cache)
        os.chmod(cache, 0o777)
        out = os.path.join(cache, "h.npy")
        env = dict(os.environ, HOME=cache, PYTHONPATH=os.pathsep.join(sys.path))
        xdg = ""
        if via == "MMDL_CACHE":
            env["MMDL_CACHE"] = os.path.join(cache, "mine")
        else:
            env.pop("MMDL_CACHE", None)
            xdg = os.path.join(cache, "xdg")
        if os.geteuid() != 0:
            subprocess.run(["chmod", "-R", "a-w", os.path.join(root, "store")], check=True)
        run = subprocess.run([sys.executable, "-c", READER, root, out, xdg], env=env, capture_output=True,
                             text=True, timeout=300, cwd=cache, check=False)
        assert run.returncode == 0, run.stderr[-2000:]
        assert run.stdout.split() == ["ok", "675"]
        assert not (group_path(root, "mmdl", 5, "car").parent / "alm").exists()
        where = os.path.join(cache, "mine" if via == "MMDL_CACHE" else "xdg/mmdl", "alm")
        assert [n for n in os.listdir(where) if n.startswith("car-kappa-")]
        expect = mmdl.open_product(5, "kappa", pixelization="healpix", root=root).values
        np.testing.assert_allclose(np.load(out), expect, rtol=1e-6, atol=1e-7)
    finally:
        subprocess.run(["chmod", "-R", "u+w", base], check=False)
        subprocess.run(["rm", "-rf", base], check=False)
