"""mmdl.open_ensemble and the catalogue's model facet: many seeds as one lazy array along a sorted
integer seed dimension; realizations of two models side by side in one store, looked up by model."""

import shutil

import dask.array as dsa
import numpy as np
import pytest
import torch
from skies import TINY_PRESET, write_realization

import mmdl
from mmdl import nets
from mmdl.catalog import UNKNOWN_MODEL, check_intake_yaml, commit
from mmdl.cli import main
from mmdl.pipeline.model import save_model_dir
from mmdl.pipeline.run import generate

BOX = [10.0, 20.0, -5.0, 5.0]


@pytest.fixture(scope="module")
def three_seeds(module_tmp):
    root = module_tmp("ensemble")
    maps = {s: write_realization(root, s)[0] for s in (0, 1, 2)}
    return root, maps


def test_an_ensemble_is_the_stack_of_its_seeds(three_seeds):
    root, maps = three_seeds
    ens = mmdl.open_ensemble([2, 0, 1], "tsz", 90, root=root)
    assert isinstance(ens.data, dsa.Array) and ens.dims == ("seed", "dec", "ra")
    assert ens.seed.dtype == np.int64 and ens.seed.values.tolist() == [0, 1, 2]
    stacked = np.stack([mmdl.open_product(s, "tsz", 90, root=root).values for s in (0, 1, 2)])
    np.testing.assert_array_equal(ens.values, stacked)
    np.testing.assert_array_equal(stacked[2], maps[2]["tsz_090"])
    assert ens.attrs["units"] == "uK_CMB" and "seed" not in ens.attrs  # only what all members share
    cmb_q = mmdl.open_ensemble(range(3), "cmb", stokes="Q", root=root)
    np.testing.assert_array_equal(cmb_q.sel(seed=1).values, maps[1]["cmb_Q"])
    y = mmdl.open_ensemble([1, 0], "y", root=root)  # derived on read, per member
    np.testing.assert_array_equal(y.sel(seed=0).values, mmdl.open_product(0, "y", root=root).values)
    assert set(mmdl.open_catalog(root).df.model) == {UNKNOWN_MODEL}  # a store without model records


@pytest.mark.parametrize("args, kwargs, message", [
    (([0, 7, 9], "tsz", 90), {}, (r"seeds 7,9 \(release 'mmdl'\) are not in the catalogue with 'tsz'; "
                                  r"it holds model 'unknown' in release 'mmdl' \(seeds 0-2\)")),
    (([0, 1], "dust"), {}, "unknown component 'dust'; valid components: kappa, ksz"),
    (([0, 1], "tsz", 100), {}, "100"),
    (([0, 1], "tsz", 90.5), {}, "frequency .GHz. must be an integer"),
    (([0, 1, 0], "kappa"), {}, r"seeds \[0\] are given more than once"),
    (([], "kappa"), {}, "no seeds given"),
    (([0, 1], "kappa"), {"release": "nope"}, "seeds 0-1 .release 'nope'. are not in the catalogue"),
    (([0, 1], "kappa"), {"model": "nope"}, "seeds 0-1 .model 'nope'. are not in the catalogue"),
])
def test_bad_requests_name_what_exists(three_seeds, args, kwargs, message):
    root, _ = three_seeds
    with pytest.raises(ValueError, match=message):
        mmdl.open_ensemble(*args, root=root, **kwargs)


def _model(base, name, seed):
    torch.manual_seed(seed)
    pix = nets.UNetGenerator(base=8, depth=5, max_width=32, tile=32).eval()
    vae = nets.VAEGANGenerator(base=8, depth=4, tile=32).eval()
    return save_model_dir(base / name, pix, vae, name=name, trained_on="nothing: random weights")


def test_two_models_side_by_side(tmp_path, capsys):
    preset = tmp_path / "tiny.toml"
    preset.write_text(TINY_PRESET)
    root = tmp_path / "root"
    model_a, model_b = _model(tmp_path, "tiny-a", 0), _model(tmp_path, "tiny-b", 1)
    for seed in (0, 1):
        generate(seed, preset=preset, root=root, model=model_a, patch=BOX, release="a", progress=False)
    # the second model through the command line, as a user would put it beside the first
    capsys.readouterr()
    assert main(["generate", "--preset", str(preset), "--root", str(root), "--model", str(model_b),
                 "--seed", "0", "--patch", *map(str, BOX), "--release", "b", "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "bands:" not in err and "stage/s" not in err  # --no-progress: no bars
    write_realization(root, 5)  # a record without a model, as stores written before the facet
    cat = mmdl.open_catalog(root)
    assert sorted(set(cat.search(model="tiny-b").release)) == ["b"]
    assert sorted(set(cat.search(model="tiny-a").seed)) == [0, 1]
    assert set(cat.search(seed=5).model) == {UNKNOWN_MODEL}
    a = mmdl.open_product(0, "kappa", root=root, model="tiny-a")
    b = mmdl.open_product(0, "kappa", root=root, model="tiny-b")
    assert a.attrs["model"]["name"] == "tiny-a" and b.attrs["model"]["name"] == "tiny-b"
    np.testing.assert_array_equal(b.values, mmdl.open_product(0, "kappa", root=root, release="b").values)
    assert not np.array_equal(a.values, b.values)
    np.testing.assert_array_equal(mmdl.open_product(5, "kappa", root=root).values,
                                  mmdl.open_product(5, "kappa", root=root, model=UNKNOWN_MODEL).values)
    ens = mmdl.open_ensemble([1, 0], "tsz", 148, root=root, model="tiny-a")
    assert ens.seed.values.tolist() == [0, 1] and ens.attrs["model"]["name"] == "tiny-a"
    np.testing.assert_array_equal(ens.sel(seed=0).values,
                                  mmdl.open_product(0, "tsz", 148, root=root, release="a").values)
    with pytest.raises(ValueError, match=r"seeds 1 \(model 'tiny-b'\) are not in the catalogue with 'tsz'; "
                                         r"it holds .*model 'tiny-b' in release 'b' \(seeds 0\)"):
        mmdl.open_ensemble([0, 1], "tsz", 148, root=root, model="tiny-b")
    with pytest.raises(ValueError, match="no model 'nope' in the catalogue at .*; it holds model 'tiny-a'"):
        mmdl.open_product(0, "kappa", root=root, model="nope")
    with pytest.raises(ValueError, match="seed 0 of model 'tiny-b' in release 'a' is not in the catalogue"):
        mmdl.open_product(0, "kappa", root=root, model="tiny-b", release="a")
    with pytest.raises(ValueError, match="seeds 0 .model 'tiny-a', release 'b'. are not in the catalogue"):
        mmdl.open_ensemble([0], "kappa", root=root, model="tiny-a", release="b")
    # a full-sky seed recorded beside model a's patch seeds: its grid does not stack with theirs
    shutil.copytree(root / "store" / "mmdl" / "00005", root / "store" / "a" / "00005")
    commit(root, "a", 5, "car", provenance={"model": "tiny-a"})
    with pytest.raises(ValueError, match=r"different grids, which do not stack: seeds \[\[0\], \[5\]\]"):
        mmdl.open_ensemble([0, 5], "kappa", root=root, model="tiny-a")
    # the same model's seed in a second release: a lookup by model alone must be told which
    shutil.copytree(root / "store" / "a" / "00000", root / "store" / "a2" / "00000")
    commit(root, "a2", 0, "car", provenance={"model": "tiny-a"})
    with pytest.raises(ValueError, match=r"seed 0 of model 'tiny-a' is in releases \['a', 'a2'\]: pass"):
        mmdl.open_product(0, "kappa", root=root, model="tiny-a")
    meta = check_intake_yaml(root / "catalog" / "mmdl.yaml")["entries"]
    assert any((e.get("metadata") or {}).get("models") == ["tiny-b"] for e in meta.values())

