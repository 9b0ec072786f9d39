import os

import healpy as hp
import numpy as np
import pytest
from astropy.io import fits
from pixell import enmap
from skies import realization_maps, write_realization

import mmdl
from mmdl import products
from mmdl.catalog import commit, records
from mmdl.interchange import export_seed, ingest_tree, parse_reference_name
from mmdl.store import GroupWriter, MapGeometry, component_axis, group_path


@pytest.fixture(scope="module")
def exported(module_tmp):
    root = module_tmp("root")
    maps, _shape, _wcs = write_realization(root, 8)
    out = module_tmp("fits")
    files = export_seed(root, 8, out)
    return root, maps, out, files


def test_reference_names_parse():
    assert parse_reference_name("tsz_090ghz_00042.fits") == ("tsz", 90, None, 42)
    assert parse_reference_name("lensed_cmb_Q_00001.fits") == ("cmb", None, "Q", 1)
    assert parse_reference_name("combined_T_350ghz_00002.fits") == ("total", 350, None, 2)
    assert parse_reference_name("notes.txt") is None


def test_export_is_readable_by_pixell_and_healpy(exported, tmp_path):
    root, maps, out, files = exported
    assert len(files) == 30 and (out / "00008" / "ir_pts_148ghz_00008.fits") in files
    m = enmap.read_map(str(out / "00008" / "rad_pts_030ghz_00008.fits"))
    np.testing.assert_array_equal(np.asarray(m), maps["radio_030"])
    assert m.wcs.wcs.ctype[0] == "RA---CAR"
    # HEALPix export of the lazily converted maps
    hp_files = export_seed(root, 8, tmp_path, pixelization="healpix")
    h = hp.read_map(str(tmp_path / "00008" / "kappa_00008.fits"), dtype=np.float32)
    np.testing.assert_array_equal(h, mmdl.open_product(8, "kappa", pixelization="healpix", root=root).values)
    assert len(hp_files) == 30  # the 29 and y
    # HEALPix headers: the map's identity, Q and U columns named Q and U
    for stokes in "QU":
        q, header = hp.read_map(str(tmp_path / "00008" / f"lensed_cmb_{stokes}_00008.fits"), h=True)
        header = dict(header)
        assert header["TTYPE1"] == stokes and header["STOKES"] == stokes and header["POLCCONV"] == "COSMO"
        assert header["COORDSYS"] == "C" and header["ORDERING"] == "RING" and header["SEED"] == 8
        np.testing.assert_array_equal(
            q, mmdl.open_product(8, "cmb", stokes=stokes, pixelization="healpix", root=root).values)
    header = fits.getheader(tmp_path / "00008" / "tsz_219ghz_00008.fits", 1)
    assert (header["TTYPE1"], header["FREQ"], header["PRODUCT"], header["BUNIT"]) == ("TSZ", 219, "tsz_219",
                                                                                      "uK_CMB")
    with pytest.raises(FileExistsError, match="exists"):
        export_seed(root, 8, tmp_path, pixelization="healpix")


@pytest.mark.parametrize("copy", [False, True])
def test_ingest_of_an_exported_tree_gives_the_same_rows_and_data(exported, tmp_path, copy):
    root, maps, out, _ = exported
    recs = ingest_tree(out, root=tmp_path, release="mmdl", copy=copy)
    assert recs == [{"release": "mmdl", "seed": 8, "pixelization": "car", "products": 29, "copied": copy,
                     "missing": []}]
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


def test_car_fits_headers_say_what_they_are(exported):
    _root, maps, out, _ = exported
    for name, want in [("lensed_cmb_Q_00008.fits", {"PRODUCT": "cmb_Q", "COMPNT": "cmb", "STOKES": "Q",
                                                   "POLCCONV": "COSMO", "BUNIT": "uK_CMB"}),
                       ("ir_pts_277ghz_00008.fits", {"PRODUCT": "cib_277", "COMPNT": "cib", "FREQ": 277}),
                       ("kappa_00008.fits", {"PRODUCT": "kappa", "BUNIT": ""})]:
        header = fits.getheader(out / "00008" / name)
        assert {k: header[k] for k in want} == want
        assert header["SEED"] == 8 and header["RELEASE"] == "mmdl" and header["MODEL"] == "test sky"
        assert header["COORDSYS"] == "C" and header["RADESYS"] == "ICRS" and header["MMDLVERS"] == "0.1.0"
        assert "MODELSHA" not in header  # the test sky records no input files
    assert "POLCCONV" not in fits.getheader(out / "00008" / "kappa_00008.fits")
    m = enmap.read_map(str(out / "00008" / "lensed_cmb_Q_00008.fits"))  # POLCCONV: no sign flip
    np.testing.assert_array_equal(np.asarray(m), maps["cmb_Q"])


def test_fits_headers_carry_the_model_and_its_checksums(tmp_path):
    maps, shape, wcs = realization_maps(9)
    inputs = {"model.json": {"file": "model/model.json", "sha256": "a" * 64},
              "pixgan": {"file": "model/pixgan.pt", "sha256": "b" * 64},
              "cmb_spectra": {"file": "mmdl/data/cmb_spectra.npz", "sha256": "c" * 64}}
    attrs = {"model": {"name": "demo", "format": "mmdl"}, "inputs": inputs}
    writer = GroupWriter(tmp_path / "root", "mmdl", 9, MapGeometry.car(shape, wcs), attrs=attrs)
    for p in products.PRODUCTS:
        axis, labels = component_axis(p.component)
        writer.write(p.component, maps[p.key],
                     index=labels.index(p.frequency if axis == "freq" else p.stokes) if axis else None)
    writer.commit()
    commit(tmp_path / "root", "mmdl", 9, "car")
    export_seed(tmp_path / "root", 9, tmp_path / "out")
    header = fits.getheader(tmp_path / "out" / "00009" / "ksz_00009.fits")
    assert header["MODEL"] == "demo" and header["MODELSHA"] == "a" * 64
    listed = {header[f"INPUT{i}"]: header[f"INSHA{i}"] for i in range(1, 4)}
    assert listed == {"cmb_spectra: mmdl/data/cmb_spectra.npz": "c" * 64,
                      "model.json: model/model.json": "a" * 64, "pixgan: model/pixgan.pt": "b" * 64}


def test_ingest_warns_naming_the_components_a_tree_lacks(exported, tmp_path):
    _root, maps, out, _ = exported
    tree = tmp_path / "tree"
    (tree / "00008").mkdir(parents=True)
    for f in (out / "00008").iterdir():
        if not f.name.startswith(("kappa_", "lensed_cmb_")):
            os.link(f, tree / "00008" / f.name)
    with pytest.warns(UserWarning, match=r"lacks kappa, cmb \(4 file\(s\): kappa_00008.fits, "
                                         r"lensed_cmb_T_00008.fits, .*registering the other 25 products"):
        recs = ingest_tree(tree, root=tmp_path / "r", release="part")
    assert recs[0]["missing"] == ["kappa", "cmb"] and recs[0]["products"] == 25
    np.testing.assert_array_equal(mmdl.open_product(8, "ksz", root=tmp_path / "r", release="part").values,
                                  maps["ksz"])
    with pytest.raises(ValueError, match="seed 8 of release 'part' has no 'kappa'; it holds ksz, tsz"):
        mmdl.open_product(8, "kappa", root=tmp_path / "r", release="part")


def test_ingest_refuses_a_header_that_contradicts_the_file_name(exported, tmp_path):
    _root, _maps, out, _ = exported
    tree = tmp_path / "tree"
    (tree / "00008").mkdir(parents=True)
    with fits.open(out / "00008" / "ksz_00008.fits") as hdul:
        hdul[0].header["SEED"] = 3
        hdul.writeto(tree / "00008" / "ksz_00008.fits")
    with pytest.raises(ValueError, match=r"header SEED = 3 disagrees with the file name \(8\)"):
        ingest_tree(tree, root=tmp_path / "r")
