import numpy as np
import pytest
import yaml

import mmdl
from mmdl import products
from mmdl.catalog import record_path, seed_ranges


def test_search_by_every_facet(two_seeds):
    root, _ = two_seeds
    cat = mmdl.open_catalog(root)
    assert len(cat.df) == 58
    assert len(cat.search(seed=1)) == 29
    assert len(cat.search(component="tsz")) == 12
    assert len(cat.search(frequency=148)) == 2 * 4
    assert len(cat.search(frequency="none")) == 2 * 5
    assert len(cat.search(stokes="Q")) == 2
    assert len(cat.search(pixelization="car")) == 58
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


def test_car_cutouts_read_only_touched_chunks(two_seeds):
    root, maps = two_seeds
    da = mmdl.open_product(0, "kappa", root=root)
    cut = mmdl.cutout(da, box=((-5, 20), (5, 30)))
    dec, ra = da.dec.values, np.mod(da.ra.values, 360)
    rows = (dec >= -5) & (dec <= 5)
    cols = (ra >= 20) & (ra <= 30)
    np.testing.assert_array_equal(cut.values, maps[0]["kappa"][rows][:, cols])
    assert cut.data.npartitions <= 2  # of 1 x 2 chunks in the 16' test map
    # a box through RA = 0 is stitched from both ends
    wrap = mmdl.cutout(da, box=((0, 355), (10, 5)))
    assert wrap.sizes["ra"] == int(((ra >= 355) | (ra <= 5)).sum())
    disc = mmdl.cutout(da, disc=(45.0, 30.0, 2.0))
    assert abs(float(disc.dec.min()) - 28) < 0.3 and abs(float(disc.dec.max()) - 32) < 0.3


def test_plain_intake_reads_the_catalogue(two_seeds):
    import intake

    root, maps = two_seeds
    path = root / "catalog" / "mmdl.yaml"
    text = path.read_text()
    assert "func(" not in text and "pickle" not in text and "import(" not in text
    yaml.safe_load(text)
    old = intake.conf.get("allow_import")
    intake.conf["allow_import"] = False
    try:
        cat = intake.from_yaml_file(str(path))
        assert {f"{p.key}_car" for p in products.PRODUCTS} <= set(cat.entries)
        ds = cat(seed=1)["tsz_090_car"].read()
        meta = cat.entries["tsz_090_car"].metadata
        assert meta["select"] == {"freq": 90} and list(ds.data_vars) == ["tsz"]
        np.testing.assert_array_equal(ds["tsz"].sel(**meta["select"]).values, maps[1]["tsz_090"])
    finally:
        intake.conf["allow_import"] = old
