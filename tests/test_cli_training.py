"""The training-side commands: mmdl mock, prepare, train, calibrate (end to end at toy size)."""

import itertools
import json

import numpy as np
import pytest
import zarr

import mmdl
from mmdl import products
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
    assert main(["mock", "--seeds", "1", "--res", "30", "--root", str(root), "--source-scale", "0.05",
                 "--s10", str(tmp_path / "s10")]) == 0
    da = mmdl.open_product(1, "tsz", 148, root=root, release="mock")
    assert da.shape == (360, 720) and float(da.min()) < 0  # tSZ is a decrement at 148 GHz
    assert (tmp_path / "s10" / "148_tsz_healpix.fits").is_file()
    assert (tmp_path / "s10" / "radio.cat").is_file()
    # the S10 files written by the mock go through prepare like the real ones
    out = tmp_path / "p.zarr"
    assert main(["prepare", "--s10", str(tmp_path / "s10"), "--full-sky-catalogs", "--res", "30",
                 "--tile", "16", "--rotations", "2", "--counts", "24,8,4", "--out", str(out)]) == 0
    g = zarr.open_group(str(out), mode="r")
    assert g["train"].shape == (24, 5, 16, 16) and g.attrs["complete"]
    cfg = tmp_path / "recipe.toml"
    cfg.write_text(RECIPE.format(primary=out))
    assert main(["train", "--config", str(cfg), "--dir", str(tmp_path / "recipe"),
                 "--model", str(tmp_path / "model"), "--trained-on", "the mock sky (test)"]) == 0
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


def _r_and_power(maps, lmax, lo=30, hi=250):
    """Per component X of (kappa, ksz, tsz, cib, radio) maps: (r of kappa x X, sum C^XX) over lo..hi."""
    from pixell import curvedsky

    from mmdl.geometry import fullsky_geometry
    from mmdl.geometry.harmonics import car_alm
    from mmdl.store import MapGeometry

    geom = MapGeometry.car(*fullsky_geometry(16.0))
    alms = [car_alm(np.asarray(m, np.float32), geom.shape, geom.wcs, lmax) for m in maps]
    cl = [curvedsky.alm2cl(a)[lo:hi].sum() for a in alms]
    r = [curvedsky.alm2cl(alms[0], a)[lo:hi].sum() / np.sqrt(cl[0] * c)
         for a, c in zip(alms, cl, strict=True)]
    return np.array(r[1:]), np.array(cl)


def test_calibrate_against_mock_skies_and_an_s10_directory(tmp_path):
    import shutil
    from dataclasses import replace

    from pixell import curvedsky, enmap
    from skies import tiny_model_and_preset

    from mmdl.geometry import fullsky_geometry
    from mmdl.mock import MockConfig, mock_sky, write_s10
    from mmdl.pipeline.run import Realization
    from mmdl.sky import uk_to_mjy
    from mmdl.train.calibrate import calibrate_model

    model, preset = tiny_model_and_preset(tmp_path)
    shape, wcs = fullsky_geometry(16.0)
    cfg = MockConfig()
    cfg = replace(cfg, cib=replace(cfg.cib, density_deg2=cfg.cib.density_deg2 * 0.05),
                  radio=replace(cfg.radio, density_deg2=cfg.radio.density_deg2 * 0.2))
    skies = [mock_sky(s, shape, wcs, 312, cfg) for s in (10, 11)]
    refs = [s.network_maps(7.0) for s in skies]
    # unsmoothed filters (a random-weight network's spectra have sharp tile harmonics, which the
    # paper's sigma_l = 10 smooths over): the filters and the mixing are linear, so on the
    # calibration seeds the pipeline must give the references' mean kappa and ksz spectra exactly if
    # it applies what was fitted
    # (and no bound on the mixing's beta: a random network has a fraction of the mock's kSZ power)
    cal, report = calibrate_model(model, tmp_path / "work", 16.0, 312, seeds=(0, 1), preset=str(preset),
                                  references=refs, sigma_l=1e-3, mix_beta_bound=1e6)
    assert "kappa" in cal.transfer_1d and set(cal.mixing) == {"ksz", "tsz"}  # no source maps
    assert {"cib", "radio"} <= set(cal.source_tables) and "tsz" in cal.pixel_tables
    assert not cal.transfer_1d_applies("ksz") and report["radio"]["ref_nonzero_fraction"] > 0
    # the default: both source maps and -tSZ, each kept unless it adds grid-axis power
    assert all(report[c]["modulation"]["kept"] == (c in cal.modulation) for c in ("cib", "radio", "tsz"))
    assert all(len(cal.modulation[c].alpha) == len(report[c]["modulation"]["passes"]) == 3
               for c in cal.modulation)
    # the pipeline, run with the calibration, gives the calibration seeds the references' r and power
    calibrated = tmp_path / "calibrated"
    shutil.copytree(model, calibrated)
    cal.write(calibrated / "calibration.npz")
    meta = json.loads((calibrated / "model.json").read_text())
    meta["calibration"] = "calibration.npz"
    (calibrated / "model.json").write_text(json.dumps(meta))
    got, tsz = [], []
    for seed in (0, 1):
        real = Realization(seed, preset=str(preset), root=tmp_path / "run", model=str(calibrated))
        real.run(stop_after="corrections", progress=False)
        corrected = [a[:] for a in real.workdir.channels("corrected")]
        got.append(_r_and_power(corrected, 312))
        tsz.append(corrected[2])
    # the report's in-sample tSZ power, made from the fit's own maps, is what the pipeline's
    # corrected maps measure against the references (pixell's own transform, the report's bins)
    fitted = report["tsz"]["power_over_reference"]
    edges, ell = fitted["ell_edges"], np.arange(313)

    def band_power(maps):
        alms = [curvedsky.map2alm(enmap.ndmap(np.asarray(m, np.float64), wcs), lmax=312) for m in maps]
        cl = np.mean([curvedsky.alm2cl(a) for a in alms], axis=0)
        return np.array([np.sum((2 * ell[a:b] + 1) * cl[a:b]) for a, b in itertools.pairwise(edges)])

    np.testing.assert_allclose(fitted["ratio"], band_power(tsz) / band_power([r[2] for r in refs]), rtol=1e-3)
    np.testing.assert_allclose(report["kappa"]["power_over_reference"]["ratio"], 1.0, atol=0.01)
    # the physics the corrections keep, pixel by pixel, in the stored products of the last seed:
    # sources >= 0 at every frequency and cut at 148 GHz, tSZ a decrement at 148 GHz (the mock's
    # y >= 0, the pixel table and then a positive factor on -tSZ), totals the sum of their parts
    real.run(progress=False)
    prod = {p.key: mmdl.open_product(1, p.component, p.frequency, stokes=p.stokes,
                                     root=tmp_path / "run").values for p in products.PRODUCTS}
    for nu in products.FREQUENCIES_GHZ:
        assert prod[f"cib_{nu:03d}"].min() >= 0 and prod[f"radio_{nu:03d}"].min() >= 0, nu
        parts = (prod["cmb_T"] + prod["ksz"] + prod[f"tsz_{nu:03d}"] + prod[f"cib_{nu:03d}"]
                 + prod[f"radio_{nu:03d}"])
        np.testing.assert_allclose(prod[f"total_{nu:03d}"], parts, rtol=1e-5, atol=1e-3)
    assert prod["tsz_148"].max() <= 0.0 and prod["tsz_148"].min() < 0
    area = np.asarray(enmap.pixsizemap(shape, wcs))
    for comp in ("cib", "radio"):
        assert uk_to_mjy(prod[f"{comp}_148"], 148, area).max() <= 7.0 + 1e-4
    assert 0 < np.mean(prod["radio_148"] > 0) < 0.5  # sparse: no diffuse field added
    want = [_r_and_power(r, 312) for r in refs]
    r_got, r_want = np.mean([g[0] for g in got], 0), np.mean([w[0] for w in want], 0)
    p_got, p_want = np.mean([g[1] for g in got], 0), np.mean([w[1] for w in want], 0)
    # the linear corrections are exact: kappa's power, ksz's power and r (its mixing within bounds);
    # tSZ and the source maps end on a modulation with quantile tables (non-linear), so are not forced
    assert report["ksz"]["mix"]["clipped_fraction"] == 0
    np.testing.assert_allclose(r_got[0], r_want[0], atol=0.01)
    np.testing.assert_allclose(p_got[:2] / p_want[:2], 1.0, atol=0.01)
    # the command, against an S10 directory written from the first sky
    write_s10(skies[0], tmp_path / "s10")
    assert main(["calibrate", "--model", str(calibrated), "--preset", str(preset), "--seeds", "0-1",
                 "--work", str(tmp_path / "work"), "--s10", str(tmp_path / "s10"),
                 "--mix-beta-bound", "1e6"]) == 0
    with np.load(calibrated / "calibration.npz") as f:
        assert "mix_tsz_alpha" in f.files and not np.allclose(f["mix_tsz_beta"], cal.mixing["tsz"][1])
    # now the seeds carry the S10 sky's kappa and ksz power (its Jy/sr read back in uK) and its
    # kappa-ksz correlation (sigma_l = 10 here)
    got = []
    for seed in (0, 1):
        real = Realization(seed, preset=str(preset), root=tmp_path / "run-s10", model=str(calibrated))
        real.run(stop_after="corrections", progress=False)
        got.append(_r_and_power([a[:] for a in real.workdir.channels("corrected")], 312))
    r_s10, p_s10 = _r_and_power(refs[0], 312)
    assert np.mean([g[1][0] for g in got]) / p_s10[0] == pytest.approx(1.0, abs=0.05)
    # (sigma_l = 10 over a random network's tile harmonics leaves ~10 %; a units slip would be 1e2+)
    assert np.mean([g[1][1] for g in got]) / p_s10[1] == pytest.approx(1.0, abs=0.2)
    assert np.mean([g[0][0] for g in got]) == pytest.approx(r_s10[0], abs=0.05)
