"""Compton-y, derived on read from the 148 GHz tSZ: the formula against astropy's constants, y >= 0
pixel by pixel on a mock store and a generated realization, the catalogue and FITS export."""

import astropy.constants as const
import numpy as np
import pytest
from astropy.io import fits
from pixell import enmap
from skies import tiny_model_and_preset

import mmdl
from mmdl.catalog import open_intake_catalog
from mmdl.geometry import fullsky_geometry, row_pixel_area
from mmdl.interchange import export_seed
from mmdl.mock import MockConfig, SourceModel, mock_sky, store_mock
from mmdl.pipeline.run import generate
from mmdl.readers.derived import Y_PER_UK_148
from mmdl.sky.units import T_CMB_K

FAST = MockConfig(cib=SourceModel(60.0, 0.05, 300.0, 2.5, 1.5))


@pytest.fixture(scope="module")
def mock_root(module_tmp):
    root = module_tmp("y-mock")
    shape, wcs = fullsky_geometry(16.0)
    sky = mock_sky(2, shape, wcs, 312, FAST)
    store_mock(sky, root)
    return root, sky


def test_y_per_uk_from_astropy_constants():
    x = (const.h * 148e9 / (const.k_B * T_CMB_K)).value
    f = x / np.tanh(x / 2) - 4
    assert f < 0
    assert Y_PER_UK_148 == pytest.approx(1 / (T_CMB_K * 1e6 * f), rel=1e-12)


def test_mock_y_is_the_tsz_ratio_and_the_haloes_integral(mock_root):
    root, sky = mock_root
    y = mmdl.open_product(2, "y", root=root, release="mock")
    tsz = mmdl.open_product(2, "tsz", 148, root=root, release="mock")
    assert y.chunks is not None  # lazy
    assert y.attrs["units"] == "1" and y.attrs["derived_from"] == "tsz_148" and y.name == "y"
    values = y.values
    assert values.dtype == np.float32 and (values >= 0).all()
    assert (tsz.values <= 0).all()  # the mock's tSZ is a decrement everywhere: nothing is clipped
    np.testing.assert_allclose(values, tsz.values * Y_PER_UK_148, rtol=1e-6, atol=0)
    # the painted profiles carry each halo's integrated y [sr]
    area = row_pixel_area(sky.shape, sky.wcs)[:, None]
    y_sr = sky.haloes["tsz_int"] * Y_PER_UK_148  # [uK_CMB sr] -> [sr]
    assert float((values * area).sum()) == pytest.approx(float(np.sum(y_sr)), rel=2e-3)
    hp_y = mmdl.open_product(2, "y", root=root, release="mock", pixelization="healpix", nside=64)
    assert hp_y.shape == (12 * 64**2,) and (hp_y.values >= 0).all()


def test_y_in_the_catalogue_and_not_in_the_intake_yaml(mock_root):
    root, _ = mock_root
    cat = mmdl.open_catalog(root)
    row = cat.search(component="y")
    assert len(row) == 1 and row.iloc[0]["derived_from"] == "tsz_148" and row.iloc[0]["units"] == "1"
    entries = set(open_intake_catalog(root / "catalog" / "mmdl.yaml").entries)
    assert "mock_tsz_148_car" in entries and not any(e.startswith("mock_y") for e in entries)
    with pytest.raises(ValueError, match="no frequency axis"):
        mmdl.open_product(2, "y", 148, root=root, release="mock")


def test_y_exported_with_its_cards(tmp_path, two_seeds):
    root, maps = two_seeds
    maps = maps[0]
    files = export_seed(root, 0, tmp_path)
    path = tmp_path / "00000" / "y_00000.fits"
    assert path in files and len(files) == 30
    header = fits.getheader(path)
    cards = (header["PRODUCT"], header["COMPNT"], header["DERIVED"], header["BUNIT"])
    assert cards == ("y", "y", "tsz_148", "")
    got = np.asarray(enmap.read_map(str(path)))
    np.testing.assert_allclose(got, np.maximum(maps["tsz_148"] * np.float32(Y_PER_UK_148), 0), rtol=1e-6)
    assert (got >= 0).all() and (maps["tsz_148"] > 0).any()  # this test sky's tSZ has both signs


def test_generated_y_is_nonnegative_everywhere(tmp_path):
    model, preset = tiny_model_and_preset(tmp_path)
    root = tmp_path / "root"
    generate(3, preset=str(preset), root=root, model=str(model), progress=False)
    tsz = mmdl.open_product(3, "tsz", 148, root=root).values
    y = mmdl.open_product(3, "y", root=root).values
    assert (y >= 0).all() and np.isfinite(y).all()
    np.testing.assert_allclose(y, np.maximum(tsz * np.float32(Y_PER_UK_148), 0), rtol=1e-6, atol=0)
    assert (y > 0).any()
    hp_y = mmdl.open_product(3, "y", root=root, pixelization="healpix")
    assert (hp_y.values >= 0).all()
