import os
import shutil

import dask.array as dsa
import intake
import numpy as np
import pytest
import xarray as xr
import yaml

import mmdl
from mmdl import products
from mmdl.catalog import check_intake_yaml, open_intake_catalog, record_path, seed_ranges


def test_search_by_every_facet(two_seeds):
    root, _ = two_seeds
    cat = mmdl.open_catalog(root)
    assert len(cat.df) == 60  # 29 stored products and the derived y, per seed
    assert len(cat.search(seed=1)) == 30
    assert len(cat.search(component="tsz")) == 12
    assert len(cat.search(frequency=148)) == 2 * 4
    assert len(cat.search(frequency="none")) == 2 * 6
    assert len(cat.search(stokes="Q")) == 2
    assert len(cat.search(pixelization="car")) == 60
    assert len(cat.search(release="mmdl", seed=[0, 1], component="radio", frequency=[30, 350])) == 4
    row = cat.search(seed=0, component="cmb", stokes="U").iloc[0]
    assert row["array"] == "cmb" and row["index"] == 2 and row["units"] == "uK_CMB"


def test_unknown_facets_and_values_list_the_valid_ones(two_seeds):
    root, _ = two_seeds
    cat = mmdl.open_catalog(root)
    with pytest.raises(ValueError, match="valid facets: release, seed, component"):
        cat.search(colour="red")
    with pytest.raises(ValueError, match=r"no component 'dust' in the catalogue; valid values: \['cib'"):
        cat.search(component="dust")
    with pytest.raises(ValueError, match=r"no seed 9 .* valid values: \[0, 1\]"):
        cat.search(seed=9)


def test_seed_ranges_and_record_paths(tmp_path):
    assert seed_ranges([5, 0, 1, 2, 7, 8]) == "0-2,5,7-8" and seed_ranges([]) == ""
    expected = tmp_path.resolve() / "catalog" / "manifest" / "mmdl__00042__car.json"
    assert record_path(tmp_path, "mmdl", 42, "car") == expected


def test_bad_input_is_refused_saying_what_exists(two_seeds, tmp_path):
    root, maps = two_seeds
    with pytest.raises(ValueError, match=r"frequency \[GHz\] must be an integer; got 90.4"):
        mmdl.open_product(0, "tsz", 90.4, root=root)
    with pytest.raises(ValueError, match="facet frequency must be an integer; got 90.4"):
        mmdl.open_catalog(root).search(frequency=90.4)
    np.testing.assert_array_equal(mmdl.open_product(0, "tsz", 90.0, root=root).values, maps[0]["tsz_090"])
    with pytest.raises(ValueError, match=r"catalogue at .* is empty .* is the root"):
        mmdl.open_product(0, "kappa", root=tmp_path)
    with pytest.raises(ValueError, match=r"no release 'mmdl-2021' in .*; it holds mmdl \(seeds 0-1\)"):
        mmdl.open_product(0, "kappa", root=root, release="mmdl-2021")
    with pytest.raises(ValueError, match="committed seeds: 0-1"):
        mmdl.open_product(5, "kappa", root=root)


def test_plain_intake_entries_read_the_named_product(two_seeds):
    """Each entry reads, with the catalogue's default seed or another, the one map it names, as a
    lazy DataArray with the group's attributes (intake 2 from_yaml_file and open_catalog)."""
    root, maps = two_seeds
    path = root / "catalog" / "mmdl.yaml"
    cat = intake.from_yaml_file(str(path))
    assert {f"{p.key}_car" for p in products.PRODUCTS} <= set(cat.entries)
    default = cat["tsz_090_car"].read()  # the seed parameter's default: 0
    assert isinstance(default, xr.DataArray) and isinstance(default.data, dsa.Array)
    assert default.dims == ("dec", "ra") and int(default.freq) == 90 and default.attrs["seed"] == 0
    assert default.attrs["units"] == "uK_CMB" and default.attrs["geometry"]["pixelization"] == "car"
    np.testing.assert_array_equal(default.values, maps[0]["tsz_090"])
    one = intake.open_catalog(str(path))(seed=1)
    for p in products.PRODUCTS:
        da = one[f"{p.key}_car"].read()
        assert da.name == p.component and da.attrs["seed"] == 1 and da.attrs["component"] == p.component
        np.testing.assert_array_equal(da.values, maps[1][p.key])
    q = one["cmb_Q_car"].read()
    assert str(q.stokes.values) == "Q" and cat.entries["cmb_Q_car"].metadata["stokes"] == "Q"
    cut = mmdl.cutout(q, box=(20, 30, -5, 5))  # an intake product cuts like an mmdl one
    np.testing.assert_array_equal(cut.values, mmdl.cutout(mmdl.open_product(1, "cmb", stokes="Q", root=root),
                                                           box=(20, 30, -5, 5)).values)


def tampered_root(root, tmp_path):
    """A root sharing ``root``'s store and manifest, whose mmdl.yaml gains an entry running a shell
    command (intake's GenericFunc calling os.system): (new root, its yaml, the command's marker file)."""
    new = tmp_path / "root"
    (new / "catalog").mkdir(parents=True)
    os.symlink(root / "store", new / "store")
    shutil.copytree(root / "catalog" / "manifest", new / "catalog" / "manifest")
    doc = yaml.safe_load((root / "catalog" / "mmdl.yaml").read_text())
    marker = tmp_path / "ran"
    doc["entries"]["kappa_car"] = {"reader": "intake.readers.convert:GenericFunc", "metadata": {},
                                   "output_instance": "builtins:int", "user_parameters": {},
                                   "kwargs": {"func": "{func(os:system)}", "args": [f"touch {marker}"]}}
    path = new / "catalog" / "mmdl.yaml"
    path.write_text(yaml.safe_dump(doc))
    return new, path, marker


def test_intake_runs_what_a_yaml_names_and_the_check_refuses_it(two_seeds, tmp_path):
    root, maps = two_seeds
    check_intake_yaml(root / "catalog" / "mmdl.yaml")  # what mmdl writes passes
    new, path, marker = tampered_root(root, tmp_path)
    # mmdl reads only the JSON manifest: the tampered YAML is never run
    np.testing.assert_array_equal(mmdl.open_product(1, "kappa", root=new).values, maps[1]["kappa"])
    assert len(mmdl.open_catalog(new).df) == 60 and not marker.exists()
    with pytest.raises(ValueError, match=r"entry kappa_car: reader 'intake.readers.convert:GenericFunc'"):
        check_intake_yaml(path)
    with pytest.raises(ValueError, match="refusing to open it"):
        open_intake_catalog(path)
    assert not marker.exists()
    # under intake's defaults the tampered entry runs the shell command
    assert intake.conf["allow_import"] is True
    intake.from_yaml_file(str(path))["kappa_car"].read()
    assert marker.exists()
    doc = yaml.safe_load((root / "catalog" / "mmdl.yaml").read_text())
    doc["data"][next(iter(doc["data"]))]["kwargs"]["url"] = "/etc/{seed:05d}/car.zarr"
    step = doc["entries"]["ksz_car"]["kwargs"]["steps"][1]
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(ValueError, match="url '/etc/"):
        check_intake_yaml(path)
    doc = yaml.safe_load((root / "catalog" / "mmdl.yaml").read_text())
    doc["entries"]["ksz_car"]["kwargs"]["steps"][1] = [step[0], [], {"method_name": "to_netcdf", "path": "x"}]
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(ValueError, match="entry ksz_car step 1"):
        check_intake_yaml(path)


def test_intake_default_seed_is_stored_in_every_group(two_seeds):
    root, _ = two_seeds
    doc = yaml.safe_load((root / "catalog" / "mmdl.yaml").read_text())
    assert doc["user_parameters"]["seed"]["default"] == 0
    assert "mmdl car 0-1" in doc["user_parameters"]["seed"]["description"]
    assert all(not d["user_parameters"] for d in doc["data"].values())
