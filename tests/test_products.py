import pytest

from mmdl import products


def test_twenty_nine_products_with_design_counts():
    assert len(products.PRODUCTS) == 29
    by_comp = {}
    for p in products.PRODUCTS:
        by_comp[p.component] = by_comp.get(p.component, 0) + 1
    assert by_comp == {"kappa": 1, "ksz": 1, "cmb": 3, "tsz": 6, "cib": 6, "radio": 6, "total": 6}
    assert len({p.key for p in products.PRODUCTS}) == 29
    assert products.FREQUENCIES_GHZ == (30, 90, 148, 219, 277, 350)
    assert products.NETWORK_CHANNELS == ("kappa", "ksz", "tsz", "cib", "radio")


def test_units_and_rules():
    assert products.component("kappa").units == "1"
    assert all(p.units == "uK_CMB" for p in products.PRODUCTS if p.component != "kappa")
    assert products.component("tsz").scaling == "tsz"
    assert products.component("cib").conversion == "pixel"
    assert products.component("total").sum_of == ("cmb", "ksz", "tsz", "cib", "radio")


def test_reference_file_names():
    assert products.product("tsz", 90).reference_filename(42) == "tsz_090ghz_00042.fits"
    assert products.product("cib", 148).reference_filename(7) == "ir_pts_148ghz_00007.fits"
    assert products.product("radio", 30).reference_filename(0) == "rad_pts_030ghz_00000.fits"
    assert products.product("cmb", stokes="Q").reference_filename(3) == "lensed_cmb_Q_00003.fits"
    assert products.product("total", 350).reference_filename(1) == "combined_T_350ghz_00001.fits"
    assert products.product("kappa").reference_filename(12) == "kappa_00012.fits"


def test_bad_lookups_name_the_valid_values():
    with pytest.raises(ValueError, match="valid components: kappa, ksz, cmb"):
        products.product("dust")
    with pytest.raises(ValueError, match=r"\[30, 90, 148, 219, 277, 350\]"):
        products.product("tsz", 100)
    with pytest.raises(ValueError, match="no frequency axis"):
        products.product("kappa", 148)
    with pytest.raises(ValueError, match=r"stokes in \['T', 'Q', 'U'\]"):
        products.product("cmb", stokes="V")
