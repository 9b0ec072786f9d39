import numpy as np
import pytest

from mmdl.pipeline import PRESETS, SEED_LAYOUT, load_preset, rng_for
from mmdl.pipeline.calibration import read_cosmikyu_transfer
from mmdl.pipeline.model import load_model


def test_shipped_presets():
    paper = load_preset("paper")
    assert ((paper.res_arcmin, paper.tile, paper.overlap, paper.lmax, paper.flux_cut_mjy)
            == (0.5, 128, 20, 10000, 7.0))
    demo = load_preset("demo")
    assert demo.res_arcmin == 4.0 and demo.tile == 64
    assert set(PRESETS) == {"demo", "paper"}
    assert paper.record()["name"] == "paper"


def test_preset_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown preset 'fast'"):
        load_preset("fast")
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n')
    with pytest.raises(ValueError, match="missing keys"):
        load_preset(str(bad))


def test_seed_layout_is_keyed_by_seed_and_purpose():
    a = rng_for(3, "kappa").standard_normal(4)
    np.testing.assert_array_equal(a, rng_for(3, "kappa").standard_normal(4))
    assert not np.array_equal(a, rng_for(3, "cmb").standard_normal(4))
    assert not np.array_equal(a, rng_for(4, "kappa").standard_normal(4))
    expected = np.random.default_rng(np.random.SeedSequence([3, SEED_LAYOUT["kappa"]])).standard_normal(4)
    np.testing.assert_array_equal(a, expected)
    with pytest.raises(ValueError, match="unknown random purpose"):
        rng_for(0, "dust")


def test_missing_models_say_how_to_get_them(tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError, match="generator_6.pt"):
        load_model("paper")
    with pytest.raises(FileNotFoundError, match="pass --model DIR"):
        load_model("no-such-model")
    # a model directory whose weights are missing is named as such
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "model.json").write_text('{"name": "broken", "pixgan": "pixgan.pt"}')
    monkeypatch.setenv("MMDL_MODELS", str(tmp_path))
    with pytest.raises(FileNotFoundError, match="pixgan file .* is missing"):
        load_model("broken")


def test_reference_transfer_functions_read(resources_dir):
    cal = read_cosmikyu_transfer(resources_dir / "033021_mlsims_transf_1dspec_final.npz",
                                 resources_dir / "033021_mlsims_transf_2dspec_final.npz")
    assert cal.transfer_1d["kappa"].shape == (10001,) and cal.transfer_2d["tsz"][1].shape == (43200,)
    assert cal.transfer_1d["kappa"][1000] == pytest.approx(0.951, abs=1e-3)  # the reference value at l = 1000
    assert cal.transfer_2d["kappa"][0].shape == (21600,)


def test_preset_inputs_are_named_and_checked(tmp_path):
    assert load_preset("paper").tile_extraction == "reference"
    assert load_preset("paper").kappa_spectrum == "reference"
    assert load_preset("demo").spectral_index_mode == "full"
    text = resources_text("demo").replace('tile_extraction = "sky"', 'tile_extraction = "nearest"')
    assert 'tile_extraction = "nearest"' in text
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    with pytest.raises(ValueError, match="tile_extraction = 'nearest'; valid: exact, sky, reference"):
        load_preset(str(bad))


def resources_text(name):
    from importlib import resources

    return resources.files("mmdl.data").joinpath(f"presets/{name}.toml").read_text()
