"""The inputs a preset names (spectra, spectral-index tables and mode) and the provenance record.

A tiny run with every "reference" input choice (16', random weights) is generated once; the
stage-level checks use the same preset on a fresh Realization. Every expectation comes from the
data files themselves (parsed here with numpy or plain Python), not from mmdl's readers.
"""

import hashlib
import json
import os
import pathlib
import re
import tomllib

import healpy as hp
import numpy as np
import pytest
import zarr
from astropy import units as u
from pixell import curvedsky, enmap
from skies import TINY_PRESET, tiny_model_and_preset

import mmdl
from mmdl.geometry import fullsky_geometry
from mmdl.pipeline import kappa as kappa_stage
from mmdl.pipeline.cmb import write_lensed_cmb
from mmdl.pipeline.kappa import write_kappa
from mmdl.pipeline.presets import Preset, load_preset
from mmdl.pipeline.provenance import inputs_record, portable_kappa_input, portable_preset_record
from mmdl.pipeline.run import Realization, generate
from mmdl.pipeline.seeds import rng_for
from mmdl.sky import T_CMB_K, draw_spectral_indices, spectral_index_table
from mmdl.sky.spectra import cmb_spectra, data_file, kappa_spectrum, white_alm
from mmdl.sky.spectral_index import block_indices, scale_source_temperature

REFERENCE = data_file("reference")
SHIPPED = ("clkk_sim.npy", "bode_almost_wmap5_lmax_1e4_scalCls.dat", "cib_spectra_indexv3.npz",
           "radio_spectra_indexv2.npz")
INDEX_FILES = {"cib": "cib_spectra_indexv3.npz", "radio": "radio_spectra_indexv2.npz"}
FREQS = (30, 90, 219, 277, 350)
LMAX = 312


def _reference_preset_text():
    text = TINY_PRESET.replace('name = "tiny"', 'name = "tiny-reference"')
    for key in ("kappa_spectrum", "cmb_spectra", "spectral_index_tables"):
        text = text.replace(f'{key} = "mmdl"', f'{key} = "reference"')
    return text.replace('spectral_index_mode = "full"', 'spectral_index_mode = "reference"')


@pytest.fixture(scope="module")
def ref_run(module_tmp):
    """A tiny run with the reference inputs: {"base", "model", "preset", "root", "group"}."""
    base = module_tmp("inputs")
    model, _ = tiny_model_and_preset(base)
    preset = base / "tiny_reference.toml"
    preset.write_text(_reference_preset_text())
    root = base / "root"
    summary = generate(2, preset=str(preset), root=root, model=str(model), progress=False)
    return {"base": base, "model": model, "preset": preset, "root": root, "group": summary.path}


def _realization(ref_run, seed, name):
    return Realization(seed, str(ref_run["preset"]), ref_run["base"] / name, str(ref_run["model"]))


def _file_spectra():
    """TT [uK^2] on ell = 0..10000 parsed from the S10 file (D_l 2 pi / l(l+1)), and C_L^kk of clkk_sim."""
    tt = np.zeros(10001)
    with open(REFERENCE / "bode_almost_wmap5_lmax_1e4_scalCls.dat") as fh:
        for line in fh:
            cols = line.split()
            ell = int(float(cols[0]))
            if ell <= 10000:
                tt[ell] = float(cols[1]) * 2 * np.pi / (ell * (ell + 1))
    return tt, np.load(REFERENCE / "clkk_sim.npy")[:, 1]


# ------------------------------------------------------------------ the shipped files


def test_reference_files_are_the_upstream_files_with_their_recorded_digests(resources_dir):
    readme = (REFERENCE / "README.md").read_text()
    for name in SHIPPED:
        digest = hashlib.sha256((REFERENCE / name).read_bytes()).hexdigest()
        assert f"`{name}` | `{digest}`" in readme, name
        assert (REFERENCE / name).read_bytes() == (resources_dir / name).read_bytes(), name
    licence = (REFERENCE / "LICENSE").read_text()
    assert "Apache License" in licence and "Version 2.0, January 2004" in licence
    assert "927c56f" in (REFERENCE / "NOTICE").read_text()


def test_package_data_globs_cover_every_reference_file():
    pyproject = tomllib.loads((pathlib.Path(__file__).parents[1] / "pyproject.toml").read_text())
    globs = pyproject["tool"]["setuptools"]["package-data"]["mmdl.data"]
    for f in REFERENCE.iterdir():
        assert any(re.fullmatch(g.replace(".", r"\.").replace("*", "[^/]*"), f"reference/{f.name}")
                   for g in globs), f.name


# ------------------------------------------------------------------ spectra


def test_reference_spectra_equal_a_direct_parse_of_the_files():
    tt, clkk = _file_spectra()
    np.testing.assert_array_equal(kappa_spectrum("reference", 10000), clkk)
    got = cmb_spectra("reference", 10000)
    for ell in (2, 10, 100, 1000, 3000, 5000, 9000):
        assert got["unlensed_tt"][ell] == pytest.approx(tt[ell], rel=1e-12)
    assert not got["unlensed_bb"].any() and (got["unlensed_ee"] >= 0).all()
    assert (got["unlensed_te"] ** 2 <= got["unlensed_tt"] * got["unlensed_ee"] * (1 + 1e-12)).all()
    # the paper preset's inputs differ from mmdl's as the review measured (from the files, not our draws)
    with np.load(data_file("theory_spectra.npz")) as f:
        ours_kk, ours_tt = f["kk"][:10001], f["unlensed_tt"][:10001]
    ell = np.arange(10001)
    assert ours_kk[2:101].sum() / clkk[2:101].sum() == pytest.approx(1.089, abs=0.002)
    assert ours_kk[6000:].sum() / clkk[6000:].sum() == pytest.approx(1.123, abs=0.002)
    assert ours_kk[10] / clkk[10] == pytest.approx(1.58, abs=0.01)
    assert np.mean((ours_tt / np.where(tt > 0, tt, 1))[(ell >= 3000) & (ell <= 5000)]) < 0.985


def test_spectra_beyond_the_files_are_refused_with_their_reach():
    with pytest.raises(ValueError, match="clkk_sim.npy reaches L = 10000; asked for lmax = 12000"):
        kappa_spectrum("reference", 12000)
    with pytest.raises(ValueError, match="cmb_spectra = 'reference'.*reach only 10000"):
        cmb_spectra("reference", 12000)
    with pytest.raises(ValueError, match="kappa_spectrum = 'camb'; valid: mmdl, reference"):
        kappa_spectrum("camb", 100)


def test_the_kappa_stage_refuses_a_preset_its_cmb_file_cannot_reach(ref_run, tmp_path):
    text = _reference_preset_text().replace("lmax_cmb = 312", "lmax_cmb = 12000")
    (tmp_path / "long.toml").write_text(text)
    real = Realization(0, str(tmp_path / "long.toml"), tmp_path, str(ref_run["model"]))
    real.workdir.state()
    with pytest.raises(ValueError, match="reach only 10000; asked for lmax=12000"):
        write_kappa(real)
    assert not real.workdir.kappa_path.exists()


def test_gaussian_kappa_of_a_reference_preset_has_the_clkk_sim_spectrum(ref_run):
    real = _realization(ref_run, 5, "kappa")
    real.workdir.state()
    write_kappa(real)
    kmap = enmap.ndmap(np.load(real.workdir.kappa_path).astype(np.float64), real.wcs)
    cl_map = hp.alm2cl(curvedsky.map2alm(kmap, lmax=LMAX))
    _, clkk = _file_spectra()
    # the draw is the kappa stream's white alm times sqrt(C_L): per L, the power ratio is C_L itself
    cl_white = hp.alm2cl(white_alm(rng_for(5, "kappa"), LMAX))
    np.testing.assert_allclose(cl_map[2:] / cl_white[2:], clkk[2:LMAX + 1], rtol=2e-4)
    with np.load(data_file("theory_spectra.npz")) as f:
        ours = f["kk"][: LMAX + 1]
    assert np.all(np.abs(cl_map[2:30] / cl_white[2:30] / ours[2:30] - 1) > 0.05)  # not mmdl's spectrum
    # and the map's power is within cosmic variance of the file's spectrum, band by band
    ell = np.arange(LMAX + 1)
    for lo, hi in ((2, 30), (30, 100), (100, 200), (200, LMAX + 1)):
        w = 2 * ell[lo:hi] + 1
        ratio = np.sum(w * cl_map[lo:hi] / clkk[lo:hi]) / w.sum()
        assert abs(ratio - 1) < 4 * np.sqrt(2 / w.sum()), (lo, hi, ratio)


def test_gaussian_kappa_written_in_bands_of_rows_equals_one_whole_map_synthesis(monkeypatch):
    shape, wcs = fullsky_geometry(16.0)  # 675 rows: bands of 100 and a last one of 75
    monkeypatch.setattr(kappa_stage, "KAPPA_BAND_ROWS", 100)
    banded = kappa_stage.gaussian_kappa(7, shape, wcs, 300)
    cl = kappa_spectrum("mmdl", 300)
    alm = curvedsky.almxfl(white_alm(rng_for(7, "kappa"), 300), np.sqrt(cl))
    whole = curvedsky.alm2map(alm, enmap.zeros(shape, wcs, dtype=np.float64))  # pixell, one call, float64
    assert np.abs(banded - whole).max() < 1e-5 * whole.std()


def test_unlensed_cmb_of_a_reference_preset_follows_the_s10_tt(ref_run):
    real = _realization(ref_run, 6, "cmb")
    real.workdir.state()
    real.workdir.channels("corrected", real.shape)  # zero kappa: the lensed CMB is the unlensed one
    write_lensed_cmb(real)
    t_map = enmap.ndmap(np.asarray(real.workdir.array("cmb")[0], np.float64), real.wcs)
    cl_map = hp.alm2cl(curvedsky.map2alm(t_map, lmax=LMAX))
    cl_white = hp.alm2cl(white_alm(rng_for(6, "cmb"), LMAX))  # the T draw's white alm (the first)
    tt, _ = _file_spectra()
    ratio = cl_map[2:] / cl_white[2:] / tt[2:LMAX + 1]
    assert np.abs(ratio - 1).max() < 2e-3
    with np.load(data_file("theory_spectra.npz")) as f:
        ours = f["unlensed_tt"][2:LMAX + 1]
    assert np.abs(cl_map[2:] / cl_white[2:] / ours - 1).max() > 0.01  # mmdl's TT is 1-1.4 % off


# ------------------------------------------------------------------ spectral indices


def _npz_table(comp):
    with np.load(REFERENCE / INDEX_FILES[comp]) as f:
        return np.asarray(f["mean"], float), np.asarray(f["cov"], float)


def test_reference_mode_reuses_one_normal_at_every_frequency():
    n = 200_000
    for comp in ("cib", "radio"):
        mean, cov = _npz_table(comp)
        got_mean, got_cov = spectral_index_table(comp, "reference")
        np.testing.assert_array_equal(got_mean, mean)
        np.testing.assert_array_equal(got_cov, cov)
        sigma = np.sqrt(np.diag(cov))
        a = draw_spectral_indices(n, comp, np.random.default_rng(3), mean, cov, mode="reference")
        z = (a - mean) / sigma
        np.testing.assert_allclose(z, np.repeat(z[:, :1], 5, axis=1), atol=1e-9)
        assert np.all(np.abs(a.mean(0) - mean) < 5 * sigma / np.sqrt(n))
        np.testing.assert_allclose(a.var(0), np.diag(cov), rtol=5 * np.sqrt(2 / n))
    with pytest.raises(ValueError, match="spectral_index_mode = 'diag'; valid: full, reference"):
        draw_spectral_indices(3, "cib", np.random.default_rng(0), mode="diag")


def test_full_mode_keeps_the_correlation_matrix():
    n = 200_000
    mean, cov = _npz_table("cib")
    a = draw_spectral_indices(n, "cib", np.random.default_rng(4), mean, cov, mode="full")
    corr = cov / np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
    np.testing.assert_allclose(np.corrcoef(a.T), corr, atol=5 / np.sqrt(n))  # se(r) ~ (1 - r^2) / sqrt(n)
    assert corr[0, 2] == pytest.approx(-0.46, abs=0.01)  # cib 30 vs 219 GHz: anti-correlated, not +1


def _flux_jysr(t_uk, nu):
    """uK_CMB -> Jy/sr through astropy's thermodynamic-temperature equivalency."""
    eq = u.thermodynamic_temperature(nu * u.GHz, T_cmb=T_CMB_K * u.K)
    return t_uk * (1 * u.uK).to_value(u.Jy / u.sr, equivalencies=eq)


def test_products_of_a_reference_preset_scale_each_source_with_one_normal(ref_run):
    seed, root = 2, ref_run["root"]
    for comp in ("cib", "radio"):
        mean, cov = _npz_table(comp)
        sigma = np.sqrt(np.diag(cov))
        s148 = np.asarray(mmdl.open_product(seed, comp, 148, root=root).values, np.float64)
        mask = s148 != 0
        assert mask.sum() > 20_000
        alpha = []
        for nu in FREQS:
            s_nu = np.asarray(mmdl.open_product(seed, comp, nu, root=root).values, np.float64)[mask]
            alpha.append(np.log(_flux_jysr(s_nu, nu) / _flux_jysr(s148[mask], 148)) / np.log(nu / 148))
        alpha = np.array(alpha).T
        z = (alpha - mean) / sigma
        # one normal per source: the log-ratios at two frequencies lie on a line of slope sigma ratio
        np.testing.assert_allclose(z, np.repeat(z[:, :1], 5, axis=1), atol=1e-4)
        slope = np.polyfit(alpha[:, 0], alpha[:, 4], 1)[0]
        assert slope == pytest.approx(sigma[4] / sigma[0], rel=1e-3)
        n = len(alpha)
        assert np.all(np.abs(alpha.mean(0) - mean) < 5 * sigma / np.sqrt(n))
        np.testing.assert_allclose(alpha.var(0), np.diag(cov), rtol=5 * np.sqrt(2 / n))


def test_block_indices_and_their_scaling_in_full_mode_follow_the_covariance():
    cov = spectral_index_table("radio")[1]
    n = 100_000
    alphas = block_indices(0, "radio", (0, 0), n, "mmdl", "full")
    src = np.full(n, 50.0, np.float32)
    ratios = [np.log(scale_source_temperature(src, nu, alphas) * _flux_jysr(1.0, nu)
                     / (50.0 * _flux_jysr(1.0, 148))) / np.log(nu / 148) for nu in FREQS]
    got = np.cov(np.array(ratios))
    se = np.sqrt((cov**2 + np.outer(np.diag(cov), np.diag(cov))) / n)
    assert np.all(np.abs(got - cov) < 5 * se + 1e-6)


# ------------------------------------------------------------------ provenance


def _strings(obj):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield str(k)
            yield from _strings(v)
    elif isinstance(obj, list | tuple):
        for v in obj:
            yield from _strings(v)
    elif isinstance(obj, str):
        yield obj


def test_product_attributes_record_inputs_by_digest_and_no_machine_path(ref_run):
    group = zarr.open_group(ref_run["group"], mode="r")
    attrs = json.loads(json.dumps(dict(group.attrs)))
    arrays = [dict(group[name].attrs) for name in group.array_keys()]
    forbidden = {str(ref_run["base"]), os.getcwd(), str(ref_run["root"])}
    for s in _strings([attrs, arrays]):
        assert not any(f in s for f in forbidden), s
        assert not s.startswith("/"), s
    inputs = attrs["inputs"]
    model = ref_run["model"]
    expect = {"kappa_spectrum": "mmdl/data/reference/clkk_sim.npy",
              "cmb_spectra": "mmdl/data/reference/bode_almost_wmap5_lmax_1e4_scalCls.dat",
              "spectral_index_cib": "mmdl/data/reference/cib_spectra_indexv3.npz",
              "spectral_index_radio": "mmdl/data/reference/radio_spectra_indexv2.npz",
              "normalization": "mmdl/data/normalization.json",
              "model.json": "model/model.json", "pixgan": "model/pixgan.pt", "vaegan": "model/vaegan.pt"}
    assert {k: v["file"] for k, v in inputs.items()} == expect
    for role, name in expect.items():
        path = data_file(name.removeprefix("mmdl/data/")) if name.startswith("mmdl/") else model / name[6:]
        assert inputs[role]["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest(), role
    assert attrs["model"]["name"] == "tiny-random" and "path" not in attrs["model"]
    # the reader carries the record to the user
    assert mmdl.open_product(2, "kappa", root=ref_run["root"]).attrs["inputs"] == inputs


def test_a_user_kappa_file_and_a_model_path_are_recorded_by_name(ref_run, tmp_path):
    kappa = tmp_path / "my_kappa.fits"
    real = _realization(ref_run, 0, "k")
    enmap.write_map(str(kappa), enmap.zeros(real.shape, real.wcs, dtype=np.float32))
    fields = load_preset(str(ref_run["preset"])).record() | {"model": str(ref_run["model"])}
    real = Realization(0, Preset(**fields), tmp_path, str(ref_run["model"]), kappa=str(kappa))
    rec = inputs_record(real)
    digest = hashlib.sha256(kappa.read_bytes()).hexdigest()
    assert rec["kappa_map"] == {"file": "my_kappa.fits", "sha256": digest}
    assert "kappa_spectrum" not in rec
    assert re.fullmatch(r"my_kappa\.fits \(crc32 [0-9a-f]{8}\)", portable_kappa_input(real))
    assert portable_preset_record(real)["model"] == "model"
