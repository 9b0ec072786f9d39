"""Cutouts: pixel selection against independent computations (healpy pixel centres, astropy
separations, the map's own coordinates), the --patch coordinate order, saving (netCDF, Zarr) and the
hand-over to pixell and healpy."""

import json

import healpy as hp
import intake
import numpy as np
import pytest
import xarray as xr
from astropy import units as u
from astropy.coordinates import SkyCoord
from pixell import enmap
from skies import write_maps

import mmdl
from mmdl import products
from mmdl.cutouts import healpix_box_pixels, healpix_disc_pixels, to_enmap, to_healpy
from mmdl.geometry import patch_selection, tiling_for
from mmdl.store import MapGeometry

NSIDE = 64


def centres_in_box(nside, ra0, ra1, dec0, dec1):
    """RING pixels whose healpy centres lie in the box, tested directly on every pixel of the sky."""
    ra, dec = hp.pix2ang(nside, np.arange(12 * nside**2), lonlat=True)
    lo, hi = np.mod(ra0, 360), np.mod(ra1, 360)
    if ra1 - ra0 >= 360:
        in_ra = np.ones(ra.shape, bool)
    elif lo <= hi:
        in_ra = (ra >= lo) & (ra <= hi)
    else:  # through RA = 0
        in_ra = (ra >= lo) | (ra <= hi)
    return np.flatnonzero(in_ra & (dec >= dec0) & (dec <= dec1))


@pytest.mark.parametrize("box", [(20, 30, 30, 40), (0, 90, 30, 40), (20, 60, 60, 80), (0, 170, 60, 80),
                                 (350, 10, -5, 5), (-30, 30, -90, -60), (0, 360, 80, 90),
                                 (45, 225, -41.8103149, 41.8103149), (100.3, 280.7, -12.25, 3.5)])
@pytest.mark.parametrize("nside", [NSIDE, 512])
def test_healpix_box_is_exactly_the_pixel_centres_inside(box, nside):
    mine = healpix_box_pixels(nside, box)
    np.testing.assert_array_equal(mine, centres_in_box(nside, *box))
    # ring by ring: every selected ring is a strip of whole rings (query_strip), cut in RA
    dec0, dec1 = box[2:]
    strip = hp.query_strip(nside, np.radians(90 - dec1), np.radians(90 - dec0), inclusive=False)
    assert np.isin(mine, strip).all()


def test_healpix_disc_is_exactly_the_pixel_centres_inside():
    for ra, dec, r in [(10.0, 5.0, 5.0), (200.0, -85.0, 12.0), (0.0, 90.0, 30.0), (123.0, 40.0, 0.5)]:
        vec = np.array(hp.pix2vec(NSIDE, np.arange(12 * NSIDE**2)))
        want = np.flatnonzero(hp.ang2vec(ra, dec, lonlat=True) @ vec >= np.cos(np.radians(r)))
        np.testing.assert_array_equal(healpix_disc_pixels(NSIDE, (ra, dec, r)), want)


def test_bad_boxes_and_discs_are_refused(two_seeds):
    root, _ = two_seeds
    da = mmdl.open_product(0, "kappa", root=root)
    with pytest.raises(ValueError, match="radius must satisfy 0 < radius"):
        mmdl.cutout(da, disc=(10, 5, -1))
    with pytest.raises(ValueError, match=r"box=\(ra0, ra1, dec0, dec1\)"):
        mmdl.cutout(da, box=((-5, 20), (5, 30)))  # the old nested (dec, ra) form
    with pytest.raises(ValueError, match="dec0 < dec1"):
        mmdl.cutout(da, box=(20, 30, 5, -5))
    with pytest.raises(ValueError, match="is empty"):
        mmdl.cutout(da, box=(20, 20, -5, 5))
    with pytest.raises(ValueError, match="exactly one of"):
        mmdl.cutout(da)
    with pytest.raises(ValueError, match="-90 <= dec <= 90"):
        mmdl.cutout(da, disc=(10, 95, 1))


def test_car_box_and_its_own_geometry(two_seeds):
    root, maps = two_seeds
    da = mmdl.open_product(0, "kappa", root=root)
    dec, ra = da.dec.values, np.mod(da.ra.values, 360)
    for box in [(20, 30, -5, 5), (170, 190, 0, 10), (355, 5, -60, -40), (0, 360, 80, 90)]:
        ra0, ra1, dec0, dec1 = box
        cut = mmdl.cutout(da, box=box)
        rows = (dec >= dec0) & (dec <= dec1)
        cols = ((ra >= ra0) & (ra <= ra1)) if ra0 < ra1 else ((ra >= ra0) | (ra <= ra1))
        if ra1 - ra0 == 360:
            cols[:] = True
        assert cut.shape == (rows.sum(), cols.sum())
        np.testing.assert_array_equal(np.sort(cut.values, axis=None),
                                      np.sort(maps[0]["kappa"][rows][:, cols], axis=None))
        # the cutout's own WCS puts every pixel where its coordinates say (RA wraps continuously)
        m = to_enmap(cut)
        pos = np.degrees(m.posmap())
        np.testing.assert_allclose(pos[0][:, 0], cut.dec.values, atol=1e-9)
        np.testing.assert_allclose(np.mod(pos[1][0] - cut.ra.values + 180, 360) - 180, 0, atol=1e-9)
        geom = json.loads(cut.attrs["geometry"])
        assert geom["shape"] == list(cut.shape)
        # the same pixels as the full map, looked up by sky position
        y, x = enmap.sky2pix(da.shape, MapGeometry.from_attrs(da.attrs["geometry"]).wcs,
                             np.radians([pos[0].ravel(), pos[1].ravel()]))
        full = maps[0]["kappa"][np.rint(y).astype(int), np.mod(np.rint(x).astype(int), da.shape[1])]
        np.testing.assert_array_equal(m.ravel(), full)
    assert mmdl.cutout(da, box=(20, 30, -5, 5)).data.npartitions <= 2  # of 1 x 2 chunks in the 16' map


def test_car_disc_masks_what_lies_beyond_the_radius(two_seeds):
    root, maps = two_seeds
    da = mmdl.open_product(0, "ksz", root=root)
    for ra, dec, r in [(45.0, 30.0, 3.0), (180.0, 0.0, 5.0), (10.0, 85.0, 8.0)]:
        cut = mmdl.cutout(da, disc=(ra, dec, r))
        grid_ra, grid_dec = np.meshgrid(cut.ra.values, cut.dec.values)
        sep = SkyCoord(grid_ra * u.deg, grid_dec * u.deg).separation(SkyCoord(ra * u.deg, dec * u.deg)).deg
        inside = ~np.isnan(cut.values)
        np.testing.assert_array_equal(inside, sep <= r)
        # every pixel centre of the map within the radius is in the cutout
        fra, fdec = np.meshgrid(da.ra.values, da.dec.values)
        fsep = SkyCoord(fra * u.deg, fdec * u.deg).separation(SkyCoord(ra * u.deg, dec * u.deg)).deg
        assert inside.sum() == (fsep <= r).sum()
        np.testing.assert_array_equal(np.sort(cut.values[inside]), np.sort(maps[0]["ksz"][fsep <= r]))


def test_box_and_patch_share_one_coordinate_order(two_seeds):
    """``--patch RA0 RA1 DEC0 DEC1`` and ``box=(ra0, ra1, dec0, dec1)`` name the same sky: the patch
    pixels are the box's plus at most one row or column of margin at each edge."""
    root, _ = two_seeds
    da = mmdl.open_product(0, "kappa", root=root)
    geom = MapGeometry.from_attrs(da.attrs["geometry"])
    box = (20.0, 50.0, -10.0, 15.0)
    tiling = tiling_for(geom.shape, geom.wcs, 32, 5)
    _, _, (y0, y1, xs, _) = patch_selection(tiling, geom.shape, geom.wcs, box)
    cut = mmdl.cutout(da, box=box)
    rows = np.flatnonzero(np.isin(da.dec.values, cut.dec.values))
    cols = np.flatnonzero(np.isin(da.ra.values, cut.ra.values))
    assert y0 <= rows[0] <= y0 + 1 and y1 - 2 <= rows[-1] <= y1 - 1
    assert set(cols) <= set(xs.tolist()) and len(xs) - len(cols) <= 2


@pytest.fixture(scope="module")
def healpix_root(module_tmp):
    """A stored HEALPix group (nside 64) of seed 3: (root, {product key: map})."""
    root = module_tmp("hproot")
    rng = np.random.default_rng(3)
    maps = {p.key: rng.normal(size=12 * NSIDE**2).astype(np.float32) for p in products.PRODUCTS}
    write_maps(root, 3, maps, MapGeometry.healpix(NSIDE), pixelization="healpix")
    return root, maps


def test_healpix_cutouts_of_a_stored_group(healpix_root):
    root, maps = healpix_root
    da = mmdl.open_product(3, "cmb", stokes="U", pixelization="healpix", root=root)
    box = (350, 10, -20, 20)
    cut = mmdl.cutout(da, box=box)
    want = centres_in_box(NSIDE, *box)
    np.testing.assert_array_equal(cut.pix.values, want)
    np.testing.assert_array_equal(cut.values, maps["cmb_U"][want])
    geom = json.loads(cut.attrs["geometry"])
    assert geom["nside"] == NSIDE and geom["fits"]["OBJECT"] == "PARTIAL"
    assert geom["npix_selected"] == len(want)
    # a cutout of a cutout keeps only what both select
    inner = mmdl.cutout(cut, disc=(0.0, 0.0, 8.0))
    disc = healpix_disc_pixels(NSIDE, (0, 0, 8))
    np.testing.assert_array_equal(inner.pix.values, np.intersect1d(want, disc))
    full = to_healpy(cut)
    assert full.shape == (12 * NSIDE**2,)
    np.testing.assert_array_equal(full[want], maps["cmb_U"][want])
    assert (full[np.setdiff1d(np.arange(full.size), want)] == hp.UNSEEN).all()
    np.testing.assert_array_equal(to_healpy(da), maps["cmb_U"])
    # the intake entry of a HEALPix group reads the same map, and cuts the same
    entry = intake.from_yaml_file(str(root / "catalog" / "mmdl.yaml"))["cmb_U_healpix"].read()
    np.testing.assert_array_equal(mmdl.cutout(entry, box=box).values, cut.values)


def test_cutouts_save_to_netcdf_and_zarr_and_read_back(two_seeds, healpix_root, tmp_path):
    root, _ = two_seeds
    car = mmdl.cutout(mmdl.open_product(1, "tsz", 148, root=root), box=(170, 200, -30, 40))
    hroot, hmaps = healpix_root
    hpx = mmdl.cutout(mmdl.open_product(3, "radio", 90, pixelization="healpix", root=hroot),
                      disc=(40, 10, 15))
    for name, cut in (("car", car), ("healpix", hpx)):
        cut.to_netcdf(tmp_path / f"{name}.nc")
        cut.to_zarr(tmp_path / f"{name}.zarr")
        for back in (xr.open_dataarray(tmp_path / f"{name}.nc"),
                     xr.open_dataset(tmp_path / f"{name}.zarr", engine="zarr")[cut.name]):
            np.testing.assert_array_equal(back.values, cut.values)
            for c in cut.coords:
                np.testing.assert_array_equal(back[c].values, cut[c].values)
            assert back.attrs == cut.attrs
    back = xr.open_dataarray(tmp_path / "car.nc")
    np.testing.assert_array_equal(np.asarray(to_enmap(back)), np.asarray(to_enmap(car)))
    assert to_enmap(back).wcs.to_header() == to_enmap(car).wcs.to_header()
    assert json.loads(back.attrs["cutout"]) == {"box": [170.0, 200.0, -30.0, 40.0]}
    back = xr.open_dataarray(tmp_path / "healpix.nc")
    np.testing.assert_array_equal(to_healpy(back), to_healpy(hpx))
    assert (to_healpy(back)[back.pix.values] == hmaps["radio_090"][back.pix.values]).all()
