"""The paper path end to end (issue 16, item 6): the reference's networks imported, then a
paper-preset realization on a reduced sky, to the 29 products.

The networks are the paper's, at the paper's sizes (128-px tiles, the PIXGAN and VAEGAN widths of
``mmdl.nets.kinds``), with random weights, written in the reference's state-dict layout and
imported through ``mmdl.pipeline.reference_model.import_cosmikyu`` with the reference's own 1-D
transfer functions and normalisation (``tests/data/cosmikyu``, copies of its files, so that the test
runs on a clean clone). The preset is the paper's with every key kept (tile 128, overlap 20,
tile_extraction "reference", the reference inputs, the 7 mJy cut at 148 GHz) except the
resolution and band limit: 4' and lmax 2000, on a 5 x 5 deg patch (4 bands x 4 tile columns).

Why not 0.5': everything but the bands is full-sky in a patch run (the kappa draw, the transfer
functions, pixell's lensing grid at lmax 10000). Measured on this 2-core machine: a 2 x 2 deg patch
at 0.5' takes 697 s with a 10.5 GB peak (docs/pipeline.md), and the kappa stage alone of a
0.5 x 0.5 deg patch took 136 s with a 10 GB peak RSS and wrote a 3.7 GB full-sky map: a smaller
patch does not make it affordable. At 4' the whole run takes about a minute (1.3 GB peak).
Why the 2-D transfer function is left out: it is a filter on the 0.5' grid (py (21600,), px (43200,)),
and the pipeline refuses it on any other grid before any work (``check_model``; tested below where
the reference file is present). The importer's documented option ``keep_transfer_2d=False`` drops it
and records that in ``model.json``; the 1-D transfer functions (in ell) apply up to the preset's lmax.

With random weights nothing physical is asserted (the tSZ sign, spectra), only laws of the
pipeline: the totals are the sums of their parts pixel by pixel; the tSZ at nu is the 148 GHz tSZ
times f(x_nu)/f(x_148) (recomputed here with scipy's constants); the source maps are >= 0 at all six
frequencies and <= 7 mJy at 148 GHz; in the reference's spectral-index mode every source has one
normal deviate z, alpha_nu = mean_nu + z sigma_nu at all five frequencies (the tables read here
with numpy); the inputs record names the reference files with their sha256; the tile extraction
recorded is "reference", and an "exact" preset is refused before any work.
"""

import hashlib
import json
import time
from pathlib import Path

import numpy as np
import pytest
import scipy.constants as const
import torch
from conftest import DATA
from pixell import enmap

import mmdl
from mmdl import nets, products
from mmdl.catalog import records
from mmdl.pipeline.presets import load_preset
from mmdl.pipeline.reference_model import TRANSFER_2D_LEFT_OUT, import_cosmikyu
from mmdl.pipeline.run import generate

REFERENCE = Path(mmdl.__file__).parent / "data" / "reference"  # the package's reference files
COSMIKYU = DATA / "cosmikyu"  # the reference's transfer functions and normalisation
T1D = "033021_mlsims_transf_1dspec_final.npz"
T2D = "033021_mlsims_transf_2dspec_final.npz"
NORM = "281220_logz_normalization_info_validation.npz"
RES_ARCMIN, LMAX = 4.0, 2000
BOX = (10.0, 15.0, -2.5, 2.5)  # RA0, RA1, DEC0, DEC1 [deg]
SEED = 0
T_CMB_K = 2.726  # the reference code's CMB temperature
INDEX_FREQUENCIES_GHZ = (30, 90, 219, 277, 350)  # the columns of the spectral-index tables
TABLES = {"cib": "cib_spectra_indexv3.npz", "radio": "radio_spectra_indexv2.npz"}


def _sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _toml(record: dict) -> str:
    """A preset record as TOML (strings, numbers, booleans only)."""
    def value(v):
        return str(v).lower() if isinstance(v, bool) else json.dumps(v)
    return "".join(f"{k} = {value(v)}\n" for k, v in record.items())


def _reference_checkpoints(directory: Path) -> dict[str, Path]:
    """Paper-size PIXGAN and VAEGAN with random weights, as the reference saved them."""
    torch.manual_seed(0)
    out = {}
    for kind, module, name in (("pixgan", nets.UNetGenerator(), "generator_6.pt"),
                               ("vaegan", nets.VAEGANGenerator(), "generator_13.pt")):
        out[kind] = directory / name
        torch.save(nets.to_cosmikyu_state_dict(module.eval(), kind), out[kind])
    return out


def _preset(path: Path, model: Path, **changes) -> Path:
    record = load_preset("paper").record()
    record.update(name="paper-reduced", res_arcmin=RES_ARCMIN, lmax=LMAX, lmax_cmb=LMAX, model=str(model),
                  **changes)
    path.write_text(_toml(record))
    return path


@pytest.fixture(scope="module")
def paper(module_tmp):
    base = module_tmp("paper-path")
    t0 = time.perf_counter()
    ckpt = _reference_checkpoints(base)
    model, _ = import_cosmikyu(base / "models" / "paper", ckpt["pixgan"], ckpt["vaegan"], COSMIKYU / T1D,
                               None, COSMIKYU / NORM, keep_transfer_2d=False)
    preset = _preset(base / "paper-reduced.toml", model.path)
    t1 = time.perf_counter()
    summary = generate(SEED, preset=str(preset), root=base / "root", patch=BOX, progress=False)
    t2 = time.perf_counter()
    maps = {p.key: mmdl.open_product(SEED, p.component, p.frequency, stokes=p.stokes, root=base / "root")
            for p in products.PRODUCTS}
    print(f"paper path: import {t1 - t0:.1f} s, generate {t2 - t1:.1f} s\n{summary.table()}")
    return {"base": base, "root": base / "root", "model": model, "ckpt": ckpt, "preset": preset,
            "maps": maps, "values": {k: da.values for k, da in maps.items()}}


def test_the_reduced_preset_is_the_paper_preset_but_for_resolution(paper):
    ours, theirs = load_preset(paper["preset"]).record(), load_preset("paper").record()
    changed = {k for k in theirs if ours[k] != theirs[k]}
    assert changed == {"name", "res_arcmin", "lmax", "lmax_cmb", "model"}
    assert (ours["tile"], ours["overlap"], ours["flux_cut_mjy"], ours["tile_extraction"]) == (128, 20, 7.0,
                                                                                             "reference")
    for key in ("kappa_spectrum", "cmb_spectra", "spectral_index_tables", "spectral_index_mode"):
        assert ours[key] == "reference", key


def test_the_import_keeps_the_1d_transfer_functions_and_says_the_2d_was_left_out(paper):
    model = paper["model"]
    meta = json.loads((model.path / "model.json").read_text())
    assert meta["format"] == "cosmikyu"
    assert meta["imported"]["left_out"] == {"transfer_2d": TRANSFER_2D_LEFT_OUT}
    sources = meta["imported"]["reference_files"]
    assert set(sources) == {"pixgan", "vaegan", "transfer_1d", "normalization"}
    for role, path in (("pixgan", paper["ckpt"]["pixgan"]), ("vaegan", paper["ckpt"]["vaegan"]),
                       ("transfer_1d", COSMIKYU / T1D), ("normalization", COSMIKYU / NORM)):
        assert sources[role]["sha256"] == _sha256(path), role
    cal = model.calibration
    assert not cal.transfer_2d and cal.tile_extraction == "reference"
    with np.load(COSMIKYU / T1D) as f:
        assert set(cal.transfer_1d) == set(f.files) == {"kappa", "ksz", "tsz"}
        for comp, fl in cal.transfer_1d.items():
            np.testing.assert_array_equal(fl, f[comp])
    with np.load(model.path / "calibration.npz") as f:  # the file as numpy reads it
        assert str(f["tile_extraction"]) == "reference" and not any(k.startswith("tf2d") for k in f.files)
    with pytest.raises(ValueError, match="keep_transfer_2d=False"):
        import_cosmikyu(paper["base"] / "other", *paper["ckpt"].values(), COSMIKYU / T1D, COSMIKYU / T1D,
                        COSMIKYU / NORM, keep_transfer_2d=False)
    assert not (paper["base"] / "other").exists()


def test_the_29_products_are_in_the_store_and_the_catalogue(paper):
    df = mmdl.open_catalog(paper["root"]).search(seed=SEED)
    stored = df[df.derived_from.isna()]
    assert len(stored) == len(products.PRODUCTS) == 29
    keys = {products.product(r.component, None if r.frequency == "none" else int(r.frequency),
                             None if r.stokes == "none" else r.stokes).key for r in stored.itertuples()}
    assert keys == {p.key for p in products.PRODUCTS}
    assert [r["seed"] for r in records(paper["root"])] == [SEED]
    shape = None
    for key, m in paper["values"].items():
        assert np.isfinite(m).all() and m.dtype == np.float32, key
        shape = shape or m.shape
        assert m.shape == shape, key
    # the stored patch is the box at 4' (76 x 76 pixel centres inside it)
    assert shape == (76, 76)
    dec, ra = np.degrees(enmap.posmap(shape, mmdl.to_enmap(paper["maps"]["kappa"]).wcs))
    np.testing.assert_allclose([dec.min(), dec.max(), ra.min(), ra.max()], np.array(BOX)[[2, 3, 0, 1]],
                               atol=1e-9)


def test_the_inputs_record_names_the_reference_files_and_their_digests(paper):
    attrs = paper["maps"]["tsz_148"].attrs
    inputs = attrs["inputs"]
    for role, name in (("kappa_spectrum", "clkk_sim.npy"),
                       ("cmb_spectra", "bode_almost_wmap5_lmax_1e4_scalCls.dat"),
                       ("spectral_index_cib", TABLES["cib"]), ("spectral_index_radio", TABLES["radio"])):
        want = {"file": f"mmdl/data/reference/{name}", "sha256": _sha256(REFERENCE / name)}
        assert inputs[role] == want, role
    model_dir = paper["model"].path
    for role, name in (("pixgan", "generator_6.pt"), ("vaegan", "generator_13.pt"),
                       ("calibration", "calibration.npz"), ("normalization", "normalization.json"),
                       ("model.json", "model.json")):
        assert inputs[role] == {"file": f"model/{name}", "sha256": _sha256(model_dir / name)}, role
    # the checkpoints the products record are the ones written in the reference's layout
    assert inputs["pixgan"]["sha256"] == _sha256(paper["ckpt"]["pixgan"])
    assert inputs["vaegan"]["sha256"] == _sha256(paper["ckpt"]["vaegan"])
    assert attrs["preset"]["tile_extraction"] == "reference"
    assert attrs["preset"]["spectral_index_mode"] == "reference"
    assert attrs["model"]["format"] == "cosmikyu"


def test_totals_are_the_sums_of_their_parts(paper):
    m = paper["values"]
    for nu in products.FREQUENCIES_GHZ:
        parts = m["cmb_T"] + m["ksz"] + m[f"tsz_{nu:03d}"] + m[f"cib_{nu:03d}"] + m[f"radio_{nu:03d}"]
        np.testing.assert_array_equal(m[f"total_{nu:03d}"], parts, err_msg=f"{nu} GHz")


def _x(nu_ghz):
    return const.h * nu_ghz * 1e9 / (const.k * T_CMB_K)


def test_tsz_scales_as_f_of_x(paper):
    m = paper["values"]

    def f(nu):
        x = _x(nu)
        return x / np.tanh(x / 2) - 4.0

    assert np.abs(m["tsz_148"]).min() > 0
    for nu in products.FREQUENCIES_GHZ:
        np.testing.assert_allclose(m[f"tsz_{nu:03d}"], m["tsz_148"] * (f(nu) / f(148)), rtol=3e-7, atol=0,
                                   err_msg=f"{nu} GHz")


def _pixel_flux_mjy(temp_uk, nu_ghz, area_sr):
    """Flux per pixel [mJy] of a CMB-temperature map [uK_CMB]: dB_nu/dT at T_CMB times the area."""
    x = _x(nu_ghz)
    dbdt = 2 * const.k**3 * T_CMB_K**2 / (const.h * const.c) ** 2 * x**4 * np.exp(x) / np.expm1(x) ** 2
    return temp_uk * 1e-6 * dbdt / 1e-26 * area_sr * 1e3


def test_source_maps_are_non_negative_cut_at_148_and_scaled_with_one_deviate_per_source(paper):
    m = paper["values"]
    area = enmap.pixsizemap(m["kappa"].shape, mmdl.to_enmap(paper["maps"]["kappa"]).wcs)
    for comp, table in TABLES.items():
        s148 = m[f"{comp}_148"].astype(np.float64)
        for nu in products.FREQUENCIES_GHZ:
            assert m[f"{comp}_{nu:03d}"].min() >= 0, f"{comp} {nu} GHz"
        assert _pixel_flux_mjy(s148, 148, area).max() <= 7.0 * (1 + 1e-5), comp  # the paper's 7 mJy cut
        sources = s148 > 0
        assert sources.sum() > 100, comp  # with these random weights most pixels hold a source
        # every source is scaled at every frequency (the cut is at 148 GHz only in the paper)
        for nu in INDEX_FREQUENCIES_GHZ:
            np.testing.assert_array_equal(m[f"{comp}_{nu:03d}"] > 0, sources, err_msg=f"{comp} {nu} GHz")
        with np.load(REFERENCE / table) as f:
            mean, sigma = f["mean"], np.sqrt(np.diag(f["cov"]))
        z = []
        for i, nu in enumerate(INDEX_FREQUENCIES_GHZ):
            ratio = (_pixel_flux_mjy(m[f"{comp}_{nu:03d}"][sources].astype(np.float64), nu, 1.0)
                     / _pixel_flux_mjy(s148[sources], 148, 1.0))
            alpha = np.log(ratio) / np.log(nu / 148)
            z.append((alpha - mean[i]) / sigma[i])
        z = np.array(z)  # (5, n_sources)
        assert np.abs(z - z.mean(axis=0)).max() < 1e-4, comp  # one deviate per source ...
        assert 0.5 < z.mean(axis=0).std() < 2.0, comp  # ... drawn anew for each source


def test_an_exact_preset_is_refused_before_any_work(paper, tmp_path):
    exact = _preset(tmp_path / "paper-exact.toml", paper["model"].path, tile_extraction="exact")
    root = tmp_path / "root"
    refusal = "fitted with tile_extraction = 'reference'.*uses tile_extraction = 'exact'"
    with pytest.raises(ValueError, match=refusal):
        generate(SEED, preset=str(exact), root=root, patch=BOX, progress=False)
    assert not root.exists() and records(root) == []


def test_the_2d_transfer_function_is_refused_on_the_reduced_grid(paper, tmp_path):
    """Why the model above leaves it out: with it, the reduced preset is refused before any work."""
    model, _ = import_cosmikyu(tmp_path / "with-2d", *paper["ckpt"].values(), COSMIKYU / T1D, COSMIKYU / T2D,
                               COSMIKYU / NORM)
    assert model.calibration.transfer_2d["kappa"][0].shape == (21600,)
    preset = _preset(tmp_path / "paper-reduced.toml", model.path)
    root = tmp_path / "root"
    refusal = r"is for a \(21600, 43200\) map; the preset's map is \(2700, 5400\)"
    with pytest.raises(ValueError, match=refusal):
        generate(SEED, preset=str(preset), root=root, patch=BOX, progress=False)
    assert not root.exists()
