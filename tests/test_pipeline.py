import numpy as np
import pytest
from pixell import curvedsky, enmap
from skies import tiny_model_and_preset

import mmdl
from mmdl import products
from mmdl.catalog import records
from mmdl.pipeline.run import Realization, generate
from mmdl.sky import theory_spectra, uk_to_mjy


@pytest.fixture(scope="module")
def setup(module_tmp):
    base = module_tmp("pipe")
    model, preset = tiny_model_and_preset(base)
    root = base / "root"
    generate(1, preset=str(preset), root=root, model=str(model), progress=False)
    return {"base": base, "model": str(model), "preset": str(preset), "root": root}


def _maps(root, seed, release="mmdl"):
    return {p.key: mmdl.open_product(seed, p.component, p.frequency, stokes=p.stokes, root=root,
                                     release=release).values for p in products.PRODUCTS}


def test_twenty_nine_products_with_attributes(setup):
    root = setup["root"]
    df = mmdl.open_catalog(root).search(seed=1)
    assert len(df) == 30 and df.derived_from.notna().sum() == 1  # the 29 and y
    da = mmdl.open_product(1, "tsz", 148, root=root)
    assert da.shape == (675, 1350) and da.attrs["units"] == "uK_CMB"
    assert da.attrs["model"]["name"] == "tiny-random" and da.attrs["preset"]["res_arcmin"] == 16.0
    assert da.attrs["seed_layout"]["codes"]["kappa"] == 1
    for key, m in _maps(root, 1).items():
        assert np.isfinite(m).all(), key


def test_physics_of_the_products(setup):
    maps = _maps(setup["root"], 1)
    # tSZ null: 219 GHz is ~0 relative to 148 (f ratio -0.0228)
    assert np.abs(maps["tsz_219"]).max() <= 0.03 * np.abs(maps["tsz_148"]).max()
    # total = lensed T + ksz + tsz + cib + radio, exactly (float32, same order)
    for nu in products.FREQUENCIES_GHZ:
        parts = (maps["cmb_T"] + maps["ksz"] + maps[f"tsz_{nu:03d}"] + maps[f"cib_{nu:03d}"]
                 + maps[f"radio_{nu:03d}"])
        np.testing.assert_array_equal(maps[f"total_{nu:03d}"], parts)
    # no 148 GHz source pixel above the 7 mJy cut
    from mmdl.geometry import fullsky_geometry

    shape, wcs = fullsky_geometry(16.0)
    area = np.asarray(enmap.pixsizemap(shape, wcs))
    for comp in ("cib", "radio"):
        mjy = uk_to_mjy(maps[f"{comp}_148"], 148, area)
        assert mjy.max() <= 7.0 + 1e-4 and mjy.min() >= 0


def test_lensed_cmb_matches_the_lensed_theory_spectrum(setup):
    maps = _maps(setup["root"], 1)
    from mmdl.geometry import fullsky_geometry

    _shape, wcs = fullsky_geometry(16.0)
    alm = curvedsky.map2alm(enmap.ndmap(maps["cmb_T"].astype(float), wcs), lmax=312)
    cl = curvedsky.alm2cl(alm)
    theory = theory_spectra(312)["lensed_tt"]
    ell = np.arange(313)
    for lo, hi in ((30, 100), (100, 200), (200, 280)):
        sel = (ell >= lo) & (ell < hi)
        ratio = cl[sel].sum() / theory[sel].sum()
        assert abs(ratio - 1) < 0.06, (lo, hi, ratio)


def test_same_seed_same_arrays_other_seed_differs(setup, tmp_path):
    generate(1, preset=setup["preset"], root=tmp_path, model=setup["model"], progress=False)
    a, b = _maps(setup["root"], 1), _maps(tmp_path, 1)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    generate(2, preset=setup["preset"], root=tmp_path, model=setup["model"], progress=False)
    c = _maps(tmp_path, 2)
    assert not np.array_equal(a["kappa"], c["kappa"]) and not np.array_equal(a["cmb_Q"], c["cmb_Q"])


def test_resume_after_interruption_gives_identical_arrays(setup, tmp_path):
    s = generate(1, preset=setup["preset"], root=tmp_path, model=setup["model"], stop_after="stitch",
                 progress=False)
    assert set(s.stages) == {"kappa", "bands", "stitch"}
    assert records(tmp_path) == []  # nothing visible yet
    s = generate(1, preset=setup["preset"], root=tmp_path, model=setup["model"], progress=False)
    assert s.stages["bands"]["skipped"] and not s.stages["cmb"]["skipped"]
    a, b = _maps(setup["root"], 1), _maps(tmp_path, 1)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    assert generate(1, preset=setup["preset"], root=tmp_path, model=setup["model"], progress=False).skipped


def test_bands_on_a_dask_cluster_equal_the_serial_run(setup, tmp_path):
    from dask.distributed import Client, LocalCluster

    with (LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as cluster,
          Client(cluster) as client):
        real = Realization(1, setup["preset"], tmp_path, setup["model"])
        real.run(client=client, progress=False)
    np.testing.assert_array_equal(_maps(tmp_path, 1)["radio_090"], _maps(setup["root"], 1)["radio_090"])


def test_patch_equals_full_sky_away_from_its_edges(setup, tmp_path):
    box = (20.0, 60.0, -10.0, 10.0)  # RA0, RA1, DEC0, DEC1 [deg]
    generate(1, preset=setup["preset"], root=tmp_path, model=setup["model"], patch=box, progress=False)
    patch = mmdl.open_product(1, "tsz", 148, root=tmp_path)
    full = mmdl.open_product(1, "tsz", 148, root=setup["root"])
    cut = full.sel(dec=patch.dec, ra=patch.ra)
    margin = 32 * 16 / 60  # one tile [deg]
    inner = (np.abs(patch.dec) < 10 - margin).values[:, None] & \
            ((patch.ra > 20 + margin) & (patch.ra < 60 - margin)).values[None, :]
    assert inner.sum() > 100
    np.testing.assert_allclose(patch.values[inner], cut.values[inner], rtol=1e-5, atol=1e-6)


def test_bad_input_fails_before_work(setup, tmp_path):
    kappa = np.zeros((675, 1350), np.float32)
    kappa[3, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        generate(0, preset=setup["preset"], root=tmp_path, model=setup["model"], kappa=kappa, progress=False)
    with pytest.raises(ValueError, match=r"kappa map has shape \(10, 10\)"):
        generate(0, preset=setup["preset"], root=tmp_path, model=setup["model"], kappa=np.zeros((10, 10)),
                 progress=False)
    with pytest.raises(FileNotFoundError, match="model 'paper' not found.*generator_6.pt"):
        generate(0, preset="paper", root=tmp_path, progress=False)
    from mmdl.pipeline.model import load_model

    demo = load_model("demo")  # shipped in the package, labelled with its training sky
    assert "mock sky" in demo.trained_on and "NOT the Sehgal" in demo.trained_on
    assert demo.normalization is not None and "kappa" in demo.calibration.transfer_1d
    with pytest.raises(ValueError, match="unknown preset 'huge'"):
        generate(0, preset="huge", root=tmp_path, model=setup["model"], progress=False)
    assert records(tmp_path) == [] and not (tmp_path / "store").exists()


def test_user_kappa_skipping_vaegan(setup, tmp_path):
    from mmdl.geometry import fullsky_geometry

    shape, _wcs = fullsky_geometry(16.0)
    kappa = 0.05 * np.random.default_rng(0).standard_normal(shape).astype(np.float32)
    generate(0, preset=setup["preset"], root=tmp_path, model=setup["model"], kappa=kappa, skip_vaegan=True,
             progress=False)
    out = mmdl.open_product(0, "kappa", root=tmp_path).values
    # without VAEGAN the kappa channel is the input, resampled through the tiles and back
    eq = slice(250, 425)
    rel = np.sqrt(np.mean((out[eq] - kappa[eq]) ** 2) / np.mean(kappa[eq] ** 2))
    assert rel < 0.5  # white-noise input at the pixel scale is smoothed by the interpolations


def _tiny_geometry():
    from mmdl.geometry import fullsky_geometry

    return fullsky_geometry(16.0)


def test_a_source_modulation_keeps_sources_positive_and_their_zeros(tmp_path):
    """A model whose calibration modulates the CIB and the tSZ decrement: every source pixel stays
    >= 0 at all six frequencies, the tSZ <= 0, and the modulation (a positive factor) adds no
    source where the same model without it has none, in a full-sky run and in a patch run."""
    from skies import modulation_arrays, tiny_calibration

    tsz_table = {k: v for k, v in modulation_arrays(components=("tsz",)).items() if k.startswith("pix_")}
    plain, preset = tiny_model_and_preset(tmp_path / "plain", tiny_calibration() | tsz_table)
    modulated, _ = tiny_model_and_preset(tmp_path / "mod", tiny_calibration()
                                         | modulation_arrays(components=("cib", "tsz")))
    # no flux cut: with one, a source above it that the modulation dims below it is kept (rightly)
    preset.write_text(preset.read_text().replace("flux_cut_mjy = 7.0", "flux_cut_mjy = 1e9"))
    box = (20.0, 80.0, -20.0, 20.0)
    runs = {}
    for name, model, patch in (("plain", plain, None), ("mod", modulated, None), ("patch", modulated, box),
                               ("plain-patch", plain, box)):
        generate(2, preset=str(preset), root=tmp_path / name / "root", model=str(model), patch=patch,
                 progress=False)
        runs[name] = _maps(tmp_path / name / "root", 2)
    for maps in runs.values():
        for nu in products.FREQUENCIES_GHZ:
            for comp in ("cib", "radio"):
                assert maps[f"{comp}_{nu:03d}"].min() >= 0
        assert maps["tsz_148"].max() <= 0
    lit_plain, lit_mod = runs["plain"]["cib_148"] > 0, runs["mod"]["cib_148"] > 0
    assert np.all(lit_plain[lit_mod]) and lit_mod.mean() > 0.9 * lit_plain.mean()
    assert not np.allclose(runs["mod"]["cib_148"], runs["plain"]["cib_148"])  # it does modulate
    dec_plain, dec_mod = runs["plain"]["tsz_148"] < 0, runs["mod"]["tsz_148"] < 0
    assert np.all(dec_plain[dec_mod]) and dec_mod.mean() > 0.9 * dec_plain.mean() > 0.05
    assert not np.allclose(runs["mod"]["tsz_148"], runs["plain"]["tsz_148"])
    np.testing.assert_array_equal(runs["mod"]["radio_148"], runs["plain"]["radio_148"])  # radio: none
    patch = mmdl.open_product(2, "cib", 148, root=tmp_path / "patch" / "root").values
    plain_patch = mmdl.open_product(2, "cib", 148, root=tmp_path / "plain-patch" / "root").values
    assert np.all(plain_patch[patch > 0] > 0)  # no new sources in the patch either
    assert patch.shape[0] < 675 and (patch > 0).mean() > 0.01
    assert not np.allclose(patch, plain_patch)  # the patch is modulated too
    # with the preset's 7 mJy cut the modulated sources end below it (the cut follows the modulation)
    preset.write_text(preset.read_text().replace("flux_cut_mjy = 1e9", "flux_cut_mjy = 7.0"))
    generate(2, preset=str(preset), root=tmp_path / "cut" / "root", model=str(modulated), progress=False)
    area = np.asarray(enmap.pixsizemap(*_tiny_geometry()))
    cib = mmdl.open_product(2, "cib", 148, root=tmp_path / "cut" / "root").values
    assert uk_to_mjy(cib, 148, area).max() <= 7.0 + 1e-4 and (cib > 0).mean() > 0.01
