"""Optional products (issue 19 item 6): the unlensed CMB, the lensing potential phi, the lensed
CMB's E and B maps, stored when the preset's ``optional_products`` names them.

Checked against pixell and healpy on the stored maps: phi's Laplacian is kappa, the unlensed CMB
has the preset's spectra, lensing it with phi gives the stored lensed CMB, the E and B maps are
the E and B modes of the stored Q, U; a patch's unlensed CMB is the full sky's; products not
asked for are absent; unknown names are refused naming the valid ones.
"""

import itertools

import healpy as hp
import numpy as np
import pytest
from astropy.io import fits
from pixell import curvedsky, enmap, lensing
from skies import TINY_PRESET, tiny_model_and_preset

import mmdl
from mmdl import products
from mmdl.cli import main
from mmdl.interchange import export_seed
from mmdl.pipeline.presets import load_preset
from mmdl.pipeline.run import generate
from mmdl.sky.spectra import cmb_spectra
from mmdl.store import MapGeometry

SEED = 1
LMAX = 312  # the tiny preset's lmax_cmb
ALL = ["phi", "cmb_unlensed", "cmb_e", "cmb_b"]
BOX = (20.0, 60.0, -10.0, 10.0)  # a patch: RA0, RA1, DEC0, DEC1 [deg]


def with_optional(preset_path, names) -> None:
    text = preset_path.read_text().replace("optional_products = []", f"optional_products = {names!r}")
    preset_path.write_text(text.replace("'", '"'))


@pytest.fixture(scope="module")
def runs(module_tmp):
    """Seed 1 of the tiny preset on the full sky with every optional product, and on a patch with
    the unlensed CMB and the E map only."""
    base = module_tmp("optional")
    model, preset = tiny_model_and_preset(base)
    with_optional(preset, ALL)
    generate(SEED, preset=preset, root=base / "full", model=model, progress=False)
    patch_preset = base / "patch.toml"
    patch_preset.write_text(TINY_PRESET)
    with_optional(patch_preset, ["cmb_unlensed", "cmb_e"])
    generate(SEED, preset=patch_preset, root=base / "patch", model=model, patch=BOX, progress=False)
    return {"full": base / "full", "patch": base / "patch", "base": base}


def stored(root, component, stokes=None) -> enmap.ndmap:
    """A stored CAR product as a float64 enmap on its stored WCS."""
    da = mmdl.open_product(SEED, component, stokes=stokes, root=root)
    return enmap.ndmap(np.asarray(da.values, np.float64), MapGeometry.from_attrs(da.attrs["geometry"]).wcs)


def stored_stack(root, component, labels) -> enmap.ndmap:
    maps = [stored(root, component, s) for s in labels]
    return enmap.ndmap(np.array(maps), maps[0].wcs)


def test_catalogue_lists_the_asked_products_with_units(runs):
    df = mmdl.open_catalog(runs["full"]).search(seed=SEED)
    assert len(df) == 29 + 1 + 6  # the 29, y, unlensed T/Q/U, phi, E, B
    units = dict(zip(df.component, df.units))
    assert units["phi"] == "1" and units["cmb_unlensed"] == units["cmb_e"] == units["cmb_b"] == "uK_CMB"
    assert set(df[df.component == "cmb_unlensed"].stokes) == {"T", "Q", "U"}


def test_phi_is_the_potential_whose_laplacian_is_minus_twice_kappa(runs):
    """kappa = -1/2 nabla^2 phi, nabla^2 Y_lm = -l(l+1) Y_lm: kappa_lm = l(l+1)/2 phi_lm at every
    l >= 1, to the float32 precision of the phi map (relative 1e-7 of phi's rms, so ~l^2 1e-7 of
    each l's kappa); the kappa monopole has no potential: phi_00 = 0."""
    ell = np.arange(LMAX + 1.0)
    phi = curvedsky.map2alm(stored(runs["full"], "phi"), lmax=LMAX)
    kappa = curvedsky.map2alm(stored(runs["full"], "kappa"), lmax=LMAX)
    from_phi = -0.5 * curvedsky.almxfl(phi, -ell * (ell + 1))
    l_of = hp.Alm.getlm(LMAX)[0]
    for ll in range(1, LMAX + 1):
        at = l_of == ll
        error = np.linalg.norm(from_phi[at] - kappa[at]) / np.linalg.norm(kappa[at])
        assert error < 1e-3, (ll, error)
    assert np.abs(phi[l_of == 0]).max() < 1e-6 * np.abs(phi).max()


def test_unlensed_cmb_has_the_presets_spectra(runs):
    teb = curvedsky.map2alm(stored_stack(runs["full"], "cmb_unlensed", "TQU"), lmax=LMAX, spin=[0, 2])
    cl = hp.alm2cl(np.asarray(teb, np.complex128))  # TT, EE, BB, TE, EB, TB
    want = cmb_spectra("mmdl", LMAX)
    edges = np.arange(30, LMAX + 1, 40)
    for got, theory in ((cl[0], want["unlensed_tt"]), (cl[1], want["unlensed_ee"])):
        for a, b in itertools.pairwise(edges):
            ell = np.arange(a, b)
            modes = np.sum(2 * ell + 1)
            ratio = got[a:b].sum() / theory[a:b].sum()
            assert abs(ratio - 1) < 5 * np.sqrt(2 / modes), (a, b, ratio)
    # TE: the correlation coefficient of the bins follows the theory's
    ell = np.arange(30, LMAX + 1)
    r_got = cl[3][ell].sum() / np.sqrt(cl[0][ell].sum() * cl[1][ell].sum())
    tt, ee, te = (want[f"unlensed_{k}"][ell].sum() for k in ("tt", "ee", "te"))
    r_want = te / np.sqrt(tt * ee)
    assert abs(r_got - r_want) < 0.05
    # scalar perturbations only: no unlensed B beyond float32 round-off
    assert want["unlensed_bb"].max() == 0 and cl[2][2:].max() < 1e-8 * cl[1][2:].max()


@pytest.mark.filterwarnings("ignore:In the future, the default will be switched to lenspyx")
def test_lensing_the_unlensed_cmb_with_phi_gives_the_lensed_cmb(runs):
    root = runs["full"]
    unlensed = stored_stack(root, "cmb_unlensed", "TQU")
    teb = curvedsky.map2alm(unlensed, lmax=LMAX, spin=[0, 2])
    phi = curvedsky.map2alm(stored(root, "phi"), lmax=LMAX)
    (lensed,) = lensing.lens_map_curved(unlensed.shape, unlensed.wcs, phi, teb, output="l", method="pixell")
    have = stored_stack(root, "cmb", "TQU")
    for i, s in enumerate("TQU"):
        rms = have[i].std()
        assert np.abs(lensed[i] - have[i]).max() < 1e-3 * rms, s
        assert np.abs(unlensed[i] - have[i]).max() > 0.1 * rms, s  # lensing did move the CMB


def test_e_and_b_maps_are_the_modes_of_the_lensed_q_u(runs):
    root = runs["full"]
    eb = curvedsky.map2alm(stored_stack(root, "cmb", "QU"), lmax=LMAX, spin=2)
    scale = np.abs(eb[0]).max()
    for i, name in enumerate(("cmb_e", "cmb_b")):
        own = curvedsky.map2alm(stored(root, name), lmax=LMAX)
        np.testing.assert_allclose(own, eb[i], rtol=0, atol=1e-5 * scale, err_msg=name)
    # lensing makes B from E: small but present
    cl_e, cl_b = hp.alm2cl(np.asarray(eb[0], np.complex128)), hp.alm2cl(np.asarray(eb[1], np.complex128))
    assert 1e-4 < cl_b[100:].sum() / cl_e[100:].sum() < 0.1


def test_a_patch_stores_what_it_asked_for(runs):
    root = runs["patch"]
    comps = set(mmdl.open_catalog(root).df.component)
    assert {"cmb_unlensed", "cmb_e"} <= comps and not {"phi", "cmb_b"} & comps
    with pytest.raises(ValueError, match="'phi' .*optional product: stored only for a preset whose "
                                         "optional_products names it"):
        mmdl.open_product(SEED, "phi", root=root)
    # the unlensed CMB does not depend on kappa: the full sky's on the patch's pixels (to float32
    # round-off: the patch's rows are synthesised on their own band)
    for s in "TQU":
        patch = mmdl.open_product(SEED, "cmb_unlensed", stokes=s, root=root)
        full = mmdl.open_product(SEED, "cmb_unlensed", stokes=s, root=runs["full"])
        np.testing.assert_allclose(patch.values, full.sel(dec=patch.dec, ra=patch.ra).values, rtol=1e-5,
                                   atol=1e-5 * float(full.std()))
    # the patch's E map: the full sky's lensed (by the patch run's kappa) E; the same unlensed E
    patch_e = mmdl.open_product(SEED, "cmb_e", root=root)
    full_e = mmdl.open_product(SEED, "cmb_e", root=runs["full"]).sel(dec=patch_e.dec, ra=patch_e.ra)
    assert np.corrcoef(patch_e.values.ravel(), full_e.values.ravel())[0, 1] > 0.9


def test_the_29_products_need_no_optional_ones(runs, tmp_path):
    """Only what the preset asks for is stored: the patch run's 29 are unchanged by its optional
    products (the lensed CMB comes from the same lensing calls)."""
    model = runs["base"] / "model"
    preset = tmp_path / "plain.toml"
    preset.write_text(TINY_PRESET)
    generate(SEED, preset=preset, root=tmp_path, model=model, patch=BOX, progress=False)
    df = mmdl.open_catalog(tmp_path).df
    assert not set(products.OPTIONAL) & set(df.component)
    for p in products.PRODUCTS:
        a = mmdl.open_product(SEED, p.component, p.frequency, stokes=p.stokes, root=tmp_path).values
        b = mmdl.open_product(SEED, p.component, p.frequency, stokes=p.stokes, root=runs["patch"]).values
        np.testing.assert_array_equal(a, b, err_msg=p.key)


def test_export_writes_the_optional_products(runs, tmp_path):
    written = {p.name for p in export_seed(runs["full"], SEED, tmp_path)}
    want = {"phi_00001.fits", "lensed_cmb_E_00001.fits", "lensed_cmb_B_00001.fits",
            *(f"unlensed_cmb_{s}_00001.fits" for s in "TQU")}
    assert want <= written and len(written) == 29 + 1 + 6
    header = fits.getheader(tmp_path / "00001" / "unlensed_cmb_Q_00001.fits")
    assert header["PRODUCT"] == "cmb_unlensed_Q" and header["POLCCONV"] == "COSMO"
    np.testing.assert_array_equal(enmap.read_map(str(tmp_path / "00001" / "phi_00001.fits")),
                                  stored(runs["full"], "phi").astype(np.float32))


def test_unlensed_q_u_convert_to_healpix_with_spin_2(runs):
    """The lazy HEALPix conversion treats the unlensed Q, U as a spin-2 pair, like the lensed CMB."""
    root = runs["full"]
    teb = curvedsky.map2alm(stored_stack(root, "cmb_unlensed", "TQU"), lmax=LMAX, spin=[0, 2])
    q = mmdl.open_product(SEED, "cmb_unlensed", stokes="Q", pixelization="healpix", root=root, lmax=LMAX)
    nside = q.attrs["geometry"]["nside"]
    want = hp.alm2map(np.asarray(teb, np.complex128), nside, lmax=LMAX, pol=True)[1]
    assert np.abs(q.values - want).max() < 1e-3 * want.std()


def test_presets_refuse_unknown_optional_products(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(TINY_PRESET.replace("optional_products = []", 'optional_products = ["phi", "dust"]'))
    with pytest.raises(ValueError, match="unknown optional product.*'dust'; valid: cmb_unlensed, phi, cmb_e, "
                                         "cmb_b"):
        load_preset(bad)
    bad.write_text(TINY_PRESET.replace("optional_products = []", 'optional_products = "phi"'))
    with pytest.raises(ValueError, match="optional_products is a list of names"):
        load_preset(bad)
    # the key may be left out (none), other keys are still required and unknown ones refused
    plain = tmp_path / "plain.toml"
    plain.write_text(TINY_PRESET.replace("optional_products = []\n", ""))
    assert load_preset(plain).optional_products == ()
    plain.write_text(TINY_PRESET + "optional = []\n")
    with pytest.raises(ValueError, match=r"unknown keys \['optional'\]"):
        load_preset(plain)
    # asked in any order, recorded in the spec's
    plain.write_text(TINY_PRESET.replace("optional_products = []", 'optional_products = ["cmb_b", "phi"]'))
    assert load_preset(plain).optional_products == ("phi", "cmb_b")
    assert load_preset("demo").optional_products == () == load_preset("paper").optional_products


def test_mmdl_products_lists_the_optional_and_derived_ones(capsys):
    assert main(["products"]) == 0
    out = capsys.readouterr().out
    optional = out.split("optional, stored when a preset's optional_products names them:")[1]
    for p in products.OPTIONAL_PRODUCTS:
        assert p.key in optional and p.reference_filename(0) in optional
    assert "29 products" in out and "y_00000.fits" in out.split("derived on read:")[1]
