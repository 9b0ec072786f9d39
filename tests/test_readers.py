import dask.array as dsa
import numpy as np
import pytest

import mmdl
from mmdl.readers import converted, fits
from mmdl.readers.api import open_product
from mmdl.readers.stored import GroupReader, open_stored, reader_for, seed_rows


def test_open_product_is_lazy_and_stacks_seeds(two_seeds):
    root, maps = two_seeds
    assert mmdl.open_product is open_product
    da = mmdl.open_product([0, 1], "cib", 277, root=root)
    assert isinstance(da.data, dsa.Array)
    assert da.dims == ("seed", "dec", "ra") and list(da.seed.values) == [0, 1]
    np.testing.assert_array_equal(da.sel(seed=1).values, maps[1]["cib_277"])
    q = mmdl.open_product(0, "cmb", stokes="Q", root=root)
    np.testing.assert_array_equal(q.values, maps[0]["cmb_Q"])


def test_open_product_errors_name_the_valid_values(two_seeds):
    root, _ = two_seeds
    with pytest.raises(ValueError, match="committed seeds: 0-1"):
        mmdl.open_product(5, "kappa", root=root)
    with pytest.raises(ValueError, match=r"one of \[30, 90, 148, 219, 277, 350\]"):
        mmdl.open_product(0, "tsz", 100, root=root)
    with pytest.raises(ValueError, match="unknown pixelization 'mollweide'; valid: car, healpix"):
        mmdl.open_product(0, "kappa", pixelization="mollweide", root=root)


def test_the_catalogue_rows_pick_the_reader(two_seeds):
    root, maps = two_seeds
    rows = seed_rows(mmdl.open_catalog(root), "mmdl", 0, "tsz")
    assert len(rows) == 6 and reader_for(rows, "car") is GroupReader and reader_for(rows, "healpix") is None
    assert not fits.can_open(rows, "car")
    da = converted.open_array(root, rows, "tsz", 90, None, "healpix")
    assert da.attrs["converted_from"] == "car" and da.dims == ("pix",)
    stored = open_stored(root, "mmdl", 0, "tsz", 90, None, "car")
    np.testing.assert_array_equal(stored.values, maps[0]["tsz_090"])
    with pytest.raises(ValueError, match=r"not stored as healpix \(stored: car\)"):
        open_stored(root, "mmdl", 0, "kappa", pixelization="healpix")
