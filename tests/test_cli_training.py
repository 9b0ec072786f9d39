"""The training-side commands: mmdl mock, prepare, train, calibrate (end to end at toy size)."""

import json

import numpy as np
import zarr

import mmdl
from mmdl.cli import main

RECIPE = """
primary = "{primary}"
step1 = "fresh"
fresh_patches = "{primary}"
ip1_count = 16
ip2_count = 16
gaussian_res_arcmin = 30.0
gaussian_lmax = 150
metrics_batch = 8
samples = {{"1" = 0, "2" = 16, "3" = 16}}
wgan = {{batch_size = 8, checkpoint_every = 8, metrics_every = 8}}
[nets]
tile = 16
critic_base = 4
critic_depth = 3
unet_base = 4
unet_depth = 4
unet_max_width = 16
vaegan_base = 4
vaegan_depth = 3
"""


def test_mock_prepare_train(tmp_path, capsys):
    root = tmp_path / "root"
    assert main(["mock", "--seeds", "1", "--res", "30", "--root", str(root), "--source-scale", "0.05", "--s10", str(tmp_path / "s10")]) == 0
    da = mmdl.open_product(1, "tsz", 148, root=root, release="mock")
    assert da.shape == (360, 720) and float(da.min()) < 0  # tSZ is a decrement at 148 GHz
    assert (tmp_path / "s10" / "148_tsz_healpix.fits").is_file() and (tmp_path / "s10" / "radio.cat").is_file()
    # the S10 files written by the mock go through prepare like the real ones
    out = tmp_path / "p.zarr"
    assert main(["prepare", "--s10", str(tmp_path / "s10"), "--full-sky-catalogs", "--res", "30", "--tile", "16",
                 "--rotations", "2", "--counts", "24,8,4", "--out", str(out)]) == 0
    g = zarr.open_group(str(out), mode="r")
    assert g["train"].shape == (24, 5, 16, 16) and g.attrs["complete"]
    cfg = tmp_path / "recipe.toml"
    cfg.write_text(RECIPE.format(primary=out))
    assert main(["train", "--config", str(cfg), "--dir", str(tmp_path / "recipe"), "--model", str(tmp_path / "model"),
                 "--trained-on", "the mock sky (test)"]) == 0
    meta = json.loads((tmp_path / "model" / "model.json").read_text())
    assert meta["normalization"] == "normalization.json" and meta["trained_on"] == "the mock sky (test)"
    lines = (tmp_path / "recipe" / "step2" / "metrics.jsonl").read_text().splitlines()
    rec = json.loads(lines[-1])
    assert rec["samples"] == 16 and np.isfinite(rec["distance"]) and "dr_tsz" in rec


def test_prepare_names_missing_inputs(tmp_path, capsys):
    assert main(["prepare", "--s10", str(tmp_path), "--out", str(tmp_path / "x.zarr")]) == 2
    assert "lacks kappa_healpix.fits" in capsys.readouterr().err
    assert main(["prepare", "--out", str(tmp_path / "x.zarr")]) == 2
    assert "--s10 DIR" in capsys.readouterr().err
