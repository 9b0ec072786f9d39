import healpy as hp
import numpy as np
import pytest
from pixell import curvedsky, enmap
from skies import write_maps, write_realization

import mmdl
from mmdl import products
from mmdl.convert import healpix_to_car_pixels, nside_for_res, persist
from mmdl.readers.converted import converted_product
from mmdl.store import MapGeometry, group_path


@pytest.fixture(scope="module")
def sky(module_tmp):
    root = module_tmp("root")
    maps, shape, wcs = write_realization(root, 4)
    return root, maps, shape, wcs


def test_geometry_rules():
    assert nside_for_res(0.5) == 8192 and nside_for_res(16) == 256
    with pytest.raises(ValueError, match="no HEALPix nside"):
        nside_for_res(3.0)


def test_harmonic_conversion_matches_healpy_and_caches_alm(sky):
    root, maps, _shape, wcs = sky
    hmap = mmdl.open_product(4, "kappa", pixelization="healpix", root=root)
    assert hmap.attrs["geometry"]["nside"] == 256 and hmap.attrs["conversion"] == "harmonic"
    values = hmap.values
    lmax = hmap.attrs["conversion_lmax"]
    assert lmax == 675  # the 16' CAR map's own band limit, 180 deg / 16' (nside 256 carries 767)
    alm = curvedsky.map2alm(enmap.ndmap(maps["kappa"].astype(float), wcs), lmax=lmax)
    np.testing.assert_allclose(values, hp.alm2map(alm, 256, lmax=lmax), atol=1e-5 * np.abs(values).max())
    cached = list((group_path(root, "mmdl", 4, "car").parent / "alm").glob("car-kappa-*-l675-CC.zarr"))
    assert len(cached) == 1 and (cached[0] / "zarr.json").is_file()


def test_polarization_converts_as_spin_two(sky):
    root, maps, _shape, wcs = sky
    q = mmdl.open_product(4, "cmb", stokes="Q", pixelization="healpix", root=root).values
    tqu = enmap.ndmap(np.stack([maps["cmb_T"], maps["cmb_Q"], maps["cmb_U"]]).astype(float), wcs)
    alm = curvedsky.map2alm(tqu, lmax=675)
    ref = hp.alm2map(alm, 256, lmax=675, pol=True)
    np.testing.assert_allclose(q, ref[1], atol=1e-5 * np.abs(ref[1]).max())


def test_car_healpix_car_round_trip_recovers_band_limited_map(sky, tmp_path):
    root, maps, shape, wcs = sky
    hp_maps = {p.key: mmdl.open_product(4, p.component, p.frequency, pixelization="healpix", stokes=p.stokes,
                                        root=root).values for p in products.PRODUCTS}
    write_maps(tmp_path, 4, hp_maps, MapGeometry.healpix(256), release="hp", pixelization="healpix")
    back = mmdl.open_product(4, "kappa", pixelization="car", root=tmp_path, release="hp").values
    rel = np.sqrt(np.mean((back - maps["kappa"]) ** 2) / np.mean(maps["kappa"] ** 2))
    assert rel < 2e-3  # measured: see docs/data-model.md
    # point sources by pixel assignment: flux kept both ways
    area_car = np.asarray(enmap.pixsizemap(shape, wcs))
    src = maps["radio_148"]
    hp_src = hp_maps["radio_148"]
    assert hp_src.sum() * hp.nside2pixarea(256) == pytest.approx((src * area_car).sum(), rel=1e-6)
    car_src = mmdl.open_product(4, "radio", 148, pixelization="car", root=tmp_path, release="hp").values
    assert (car_src * area_car).sum() == pytest.approx(hp_src.sum() * hp.nside2pixarea(256), rel=1e-6)
    assert hp_src.min() >= 0  # no ringing


def test_total_is_the_sum_of_converted_parts(sky):
    root, _maps, _shape, _wcs = sky
    total = converted_product(root, "mmdl", 4, "total", 90, source="car", target="healpix").values
    parts = sum(mmdl.open_product(4, c, f, pixelization="healpix", stokes=s, root=root).values
                for c, f, s in (("cmb", None, "T"), ("ksz", None, None), ("tsz", 90, None),
                                ("cib", 90, None), ("radio", 90, None)))
    np.testing.assert_allclose(total, parts, rtol=1e-6, atol=1e-6)


def test_healpix_cutout_reads_only_touched_blocks(sky):
    root, _maps, _shape, _wcs = sky
    hmap = mmdl.open_product(4, "tsz", 148, pixelization="healpix", root=root)
    cut = mmdl.cutout(hmap, disc=(10.0, 5.0, 5.0))
    ipix = hp.query_disc(256, hp.ang2vec(10.0, 5.0, lonlat=True), np.radians(5.0))  # pixel centres
    np.testing.assert_array_equal(cut.pix.values, np.sort(ipix))
    np.testing.assert_allclose(cut.values, hmap.values[np.sort(ipix)])
    assert cut.data.npartitions < hmap.data.npartitions


def test_persist_writes_store_and_catalogue(sky):
    root, _maps, _shape, _wcs = sky
    path = persist(root, "mmdl", 4, "healpix")
    assert path == group_path(root, "mmdl", 4, "healpix")
    cat = mmdl.open_catalog(root)
    assert len(cat.search(seed=4, pixelization="healpix")) == 30  # and the derived y
    stored = mmdl.open_product(4, "ksz", pixelization="healpix", root=root)
    assert "conversion" not in stored.attrs
    lazy = converted_product(root, "mmdl", 4, "ksz", source="car", target="healpix")
    np.testing.assert_allclose(stored.values, lazy.values, rtol=1e-5,
                               atol=1e-6 * float(np.abs(lazy.values).max()))


def test_pixel_assignment_into_car_conserves_flux():
    from mmdl.geometry import fullsky_geometry

    nside = 64
    rng = np.random.default_rng(0)
    m = (rng.random(12 * nside**2) < 0.01) * rng.uniform(1, 9, 12 * nside**2)
    g = MapGeometry.car(*fullsky_geometry(60))
    car = healpix_to_car_pixels(lambda a, b: m[a:b], nside, g, 0, g.shape[0])
    area = np.asarray(enmap.pixsizemap(g.shape, g.wcs))
    assert (car * area).sum() == pytest.approx(m.sum() * hp.nside2pixarea(nside), rel=1e-9)
