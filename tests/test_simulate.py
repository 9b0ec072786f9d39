"""mmdl.simulate: a realization in memory equals, bit for bit, what generate stores for the same
seed, preset, model and patch; it writes nothing; bad input is refused before any work."""

import os

import numpy as np
import pytest
from skies import TINY_PRESET, tiny_calibration, tiny_model_and_preset

import mmdl
from mmdl import products
from mmdl.pipeline.bands import cached_runner
from mmdl.pipeline.run import generate
from mmdl.readers.derived import compton_y

WRAPPING = [350.0, 30.0, 40.0, 70.0]  # RA 350 -> 30 through 0, dec 40..70
EQUATOR = [10.0, 20.0, -5.0, 5.0]


@pytest.fixture(scope="module")
def tiny(module_tmp):
    """The regression test's calibrated tiny model (every kind of correction) and its preset."""
    base = module_tmp("simulate")
    model, preset = tiny_model_and_preset(base, tiny_calibration())
    return {"base": base, "model": str(model), "preset": str(preset)}


def stored_equals_simulated(root, seed, ds, keys=None):
    """Every product (or ``keys``) of ``seed`` in ``root`` equals the Dataset's, values, dec and ra."""
    for p in products.PRODUCTS:
        if keys is not None and p.key not in keys:
            continue
        stored = mmdl.open_product(seed, p.component, p.frequency, stokes=p.stokes, root=root)
        got = ds[p.component]
        got = got.sel(freq=p.frequency) if p.frequency else got
        got = got.sel(stokes=p.stokes) if p.stokes else got
        assert got.dtype == np.float32 and got.dims == stored.dims, p.key
        assert np.array_equal(stored.values, got.values), p.key
        assert np.array_equal(stored.dec.values, got.dec.values) and np.array_equal(stored.ra.values,
                                                                                    got.ra.values)
    for key in ("geometry", "preset", "model", "inputs", "seed_layout", "frame", "mmdl_version", "seed"):
        assert ds.attrs[key] == stored.attrs[key], key


@pytest.mark.parametrize("patch", [None, WRAPPING], ids=["full-sky", "wrapping-patch"])
def test_simulate_equals_generate(tiny, tmp_path, monkeypatch, patch):
    root = tmp_path / "generated"
    generate(3, preset=tiny["preset"], root=root, model=tiny["model"], patch=patch, progress=False)
    here = tmp_path / "cwd"
    here.mkdir()
    monkeypatch.chdir(here)
    monkeypatch.setenv("MMDL_ROOT", str(here))
    ds = mmdl.simulate(3, tiny["preset"], patch, model=tiny["model"])
    assert os.listdir(here) == []  # no store, no catalogue, no work directory
    assert set(ds.data_vars) == set(products.COMPONENTS)
    assert ds["tsz"].dims == ("freq", "dec", "ra") and list(ds.freq.values) == list(products.FREQUENCIES_GHZ)
    assert list(ds.stokes.values) == ["T", "Q", "U"] and ds.ra.attrs["units"] == "deg"
    assert ds.attrs["patch"] == patch
    assert ds["kappa"].shape == ((675, 1350) if patch is None else (114, 151))
    stored_equals_simulated(root, 3, ds)


def test_simulate_equals_generate_on_a_demo_patch(tmp_path):
    """The demo preset and its shipped model on a 5 x 5 deg patch."""
    box = [40.0, 45.0, -30.0, -25.0]
    generate(2, preset="demo", root=tmp_path, patch=box, progress=False)
    ds = mmdl.simulate(2, "demo", box)
    assert ds["kappa"].shape == (77, 76)
    stored_equals_simulated(tmp_path, 2, ds)


def test_a_batch_reuses_the_networks_and_each_seeds_kappa(tiny):
    """simulate_many over seeds x patches gives what one simulate call per pair gives."""
    first = mmdl.simulate(4, tiny["preset"], EQUATOR, model=tiny["model"], components=["kappa"])
    loads = cached_runner.cache_info().misses
    timings = []
    out = list(mmdl.simulate_many([4, 5], tiny["preset"], patches=[EQUATOR, WRAPPING], model=tiny["model"],
                                  timings=timings))
    assert cached_runner.cache_info().misses == loads and len(out) == 4  # no network loaded again
    assert [ds.attrs["seed"] for ds in out] == [4, 4, 5, 5]
    assert [ds.attrs["patch"] for ds in out] == [EQUATOR, WRAPPING] * 2
    assert "kappa" in timings[0] and "kappa" not in timings[1]  # the seed's kappa drawn once
    assert timings[0]["kappa"]["wall"] > 0 and timings[0]["bands"]["cpu"] > 0
    np.testing.assert_array_equal(out[0]["kappa"].values, first["kappa"].values)
    alone = mmdl.simulate(5, tiny["preset"], WRAPPING, model=tiny["model"])
    for comp in products.COMPONENTS:
        np.testing.assert_array_equal(out[3][comp].values, alone[comp].values, err_msg=comp)
    assert not np.array_equal(out[1]["kappa"].values, out[3]["kappa"].values)


def test_components_and_y(tiny, tmp_path):
    generate(6, preset=tiny["preset"], root=tmp_path, model=tiny["model"], patch=EQUATOR, progress=False)
    ds = mmdl.simulate(6, tiny["preset"], EQUATOR, components=["y", "kappa"], model=tiny["model"])
    assert list(ds.data_vars) == ["y", "kappa"]
    assert ds["y"].attrs["units"] == products.component("y").units and ds["y"].min() >= 0
    np.testing.assert_array_equal(ds["y"].values, mmdl.open_product(6, "y", root=tmp_path).values)
    tsz = mmdl.open_product(6, "tsz", 148, root=tmp_path).values
    np.testing.assert_array_equal(ds["y"].values, compton_y(tsz).astype(np.float32))
    stored_equals_simulated(tmp_path, 6, ds, keys={"kappa"})


@pytest.mark.parametrize("kwargs, message", [
    ({"components": ["tsz", "dust"]}, "unknown component 'dust'; valid: kappa, ksz, cmb"),
    ({"components": ["phi"]}, "'phi' is an optional product the preset 'tiny' does not make"),
    ({"components": []}, "no components asked for"),
    ({"patch": [10, 20, 80, 95]}, "-90 <= dec0 < dec1 <= 90"),
    ({"patch": [10, 20, 5, -5]}, "-90 <= dec0 < dec1 <= 90"),
    ({"patch": [10, 370, -5, 5]}, "a box of no width"),
    ({"patch": [10, 20, -5]}, "4 finite numbers"),
    ({"seed": -1}, "non-negative integers"),
    ({"seed": 1.5}, "non-negative integers"),
    ({"preset": "dem0"}, "unknown preset 'dem0'"),
])
def test_bad_input_is_refused_before_any_work(tiny, tmp_path, monkeypatch, kwargs, message):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MMDL_ROOT", str(tmp_path))
    args = {"seed": 0, "preset": tiny["preset"], "patch": EQUATOR, "model": tiny["model"], **kwargs}
    with pytest.raises(ValueError, match=message):
        mmdl.simulate(args.pop("seed"), args.pop("preset"), **args)
    with pytest.raises(ValueError, match=message):  # the batch checks every request first
        next(mmdl.simulate_many([0, kwargs.get("seed", 1)], kwargs.get("preset", tiny["preset"]),
                                patches=[EQUATOR, kwargs.get("patch", EQUATOR)], model=tiny["model"],
                                components=kwargs.get("components")))
    assert os.listdir(tmp_path) == []


def test_optional_products_too(tiny, tmp_path):
    """A preset's optional products are in the Dataset, equal to the stored ones."""
    preset = tmp_path / "optional.toml"
    preset.write_text(TINY_PRESET.replace("optional_products = []",
                                          'optional_products = ["cmb_unlensed", "phi", "cmb_e"]'))
    generate(7, preset=preset, root=tmp_path, model=tiny["model"], patch=EQUATOR, progress=False)
    ds = mmdl.simulate(7, preset, EQUATOR, model=tiny["model"])
    assert {"cmb_unlensed", "phi", "cmb_e"} <= set(ds.data_vars) and "cmb_b" not in ds
    for p in products.OPTIONAL_PRODUCTS:
        if p.component in ds:
            got = ds[p.component].sel(stokes=p.stokes) if p.stokes else ds[p.component]
            stored = mmdl.open_product(7, p.component, stokes=p.stokes, root=tmp_path).values
            assert np.array_equal(got.values, stored), p.key
