import os

import healpy as hp
import numpy as np
import pytest
from astropy.io import fits
from pixell import enmap
from skies import write_realization

import mmdl
from mmdl import products
from mmdl.catalog import records
from mmdl.interchange import export_seed, ingest_tree, parse_reference_name
from mmdl.store import group_path


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("root")
    maps, _shape, _wcs = write_realization(root, 8)
    out = tmp_path_factory.mktemp("fits")
    files = export_seed(root, 8, out)
    return root, maps, out, files


def test_reference_names_parse():
    assert parse_reference_name("tsz_090ghz_00042.fits") == ("tsz", 90, None, 42)
    assert parse_reference_name("lensed_cmb_Q_00001.fits") == ("cmb", None, "Q", 1)
    assert parse_reference_name("combined_T_350ghz_00002.fits") == ("total", 350, None, 2)
    assert parse_reference_name("notes.txt") is None


def test_export_is_readable_by_pixell_and_healpy(exported, tmp_path):
    root, maps, out, files = exported
    assert len(files) == 29 and (out / "00008" / "ir_pts_148ghz_00008.fits") in files
    m = enmap.read_map(str(out / "00008" / "rad_pts_030ghz_00008.fits"))
    np.testing.assert_array_equal(np.asarray(m), maps["radio_030"])
    assert m.wcs.wcs.ctype[0] == "RA---CAR"
    # HEALPix export of the lazily converted maps
    hp_files = export_seed(root, 8, tmp_path, pixelization="healpix")
    h = hp.read_map(str(tmp_path / "00008" / "kappa_00008.fits"), dtype=np.float32)
    np.testing.assert_array_equal(h, mmdl.open_product(8, "kappa", pixelization="healpix", root=root).values)
    assert len(hp_files) == 29
    with pytest.raises(FileExistsError, match="exists"):
        export_seed(root, 8, tmp_path, pixelization="healpix")


@pytest.mark.parametrize("copy", [False, True])
def test_ingest_of_an_exported_tree_gives_the_same_rows_and_data(exported, tmp_path, copy):
    root, maps, out, _ = exported
    recs = ingest_tree(out, root=tmp_path, release="mmdl", copy=copy)
    assert recs == [{"release": "mmdl", "seed": 8, "pixelization": "car", "products": 29, "copied": copy}]
    facets = ["release", "seed", "component", "frequency", "stokes", "pixelization", "units"]
    a = mmdl.open_catalog(root).df[facets].reset_index(drop=True)
    b = mmdl.open_catalog(tmp_path).df[facets].reset_index(drop=True)
    assert a.equals(b)
    for p in products.PRODUCTS:
        da = mmdl.open_product(8, p.component, p.frequency, stokes=p.stokes, root=tmp_path)
        np.testing.assert_array_equal(da.values, maps[p.key])
    assert group_path(tmp_path, "mmdl", 8, "car").exists() == copy
    with pytest.raises(FileExistsError, match="already committed"):
        ingest_tree(out, root=tmp_path, release="mmdl", copy=copy)
    ingest_tree(out, root=tmp_path, release="mmdl", copy=copy, force=True)


def test_ingest_refuses_symlinks_and_escapes(exported, tmp_path):
    _root, _maps, out, _ = exported
    tree = tmp_path / "tree"
    (tree / "00008").mkdir(parents=True)
    os.symlink(out / "00008" / "kappa_00008.fits", tree / "00008" / "kappa_00008.fits")
    with pytest.raises(ValueError, match="refusing to follow symlink"):
        ingest_tree(tree, root=tmp_path / "r")
    assert records(tmp_path / "r") == []
    tree2 = tmp_path / "tree2"
    tree2.mkdir()
    os.symlink(out / "00008", tree2 / "00008")
    with pytest.raises(ValueError, match="refusing to follow symlink"):
        ingest_tree(tree2, root=tmp_path / "r")


def test_ingest_bad_files_write_nothing(exported, tmp_path):
    _root, _maps, out, _ = exported
    tree = tmp_path / "tree"
    (tree / "00008").mkdir(parents=True)
    fits.PrimaryHDU(np.zeros((10, 20), np.float32)).writeto(tree / "00008" / "kappa_00008.fits")
    with pytest.raises(ValueError, match="no CAR image with a WCS header"):
        ingest_tree(tree, root=tmp_path / "r")
    m = enmap.read_map(str(out / "00008" / "ksz_00008.fits"))
    (tree / "00008" / "kappa_00008.fits").unlink()
    enmap.write_map(str(tree / "00008" / "ksz_00008.fits"), m, extra={"BUNIT": "Jy/sr"})
    with pytest.raises(ValueError, match="units 'Jy/sr' disagree with the product spec"):
        ingest_tree(tree, root=tmp_path / "r")
    assert records(tmp_path / "r") == []
    assert not (tmp_path / "r" / "store").exists() or not any((tmp_path / "r" / "store").rglob("zarr.json"))
