"""`mmdl model import-cosmikyu`: a model directory from the reference files (issue 16, item 4).

The reference checkpoints are not public here, so paper-size networks with random weights (and
random BatchNorm statistics) are written in the reference's layout as plain state dicts, as the
reference saved them; the transfer functions and the normalisation are the reference's own files.
Everything the import wrote is checked against the files read independently with numpy/hashlib."""

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import RESOURCES

from mmdl import nets
from mmdl.cli import main
from mmdl.pipeline.model import load_model
from mmdl.sky.normalization import NORMALIZATION

T1D = "033021_mlsims_transf_1dspec_final.npz"
T2D = "033021_mlsims_transf_2dspec_final.npz"
NORM = "281220_logz_normalization_info_validation.npz"


def _randomised(module):
    """Random BatchNorm running statistics, so that the buffers are checked too."""
    g = torch.Generator().manual_seed(3)
    for m in module.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(torch.randn(m.running_mean.shape, generator=g))
            m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) + 0.5)
    return module.eval()


@pytest.fixture(scope="module")
def ref(module_tmp):
    """A directory in the layout of the reference's resources/ and the networks it holds."""
    res = module_tmp("cosmikyu") / "resources"
    torch.manual_seed(0)
    pix, vae = _randomised(nets.UNetGenerator()), _randomised(nets.VAEGANGenerator())  # paper sizes
    for kind, module, name in (("pixgan", pix, "generator_6.pt"), ("vaegan", vae, "generator_13.pt")):
        (res / kind).mkdir(parents=True)
        torch.save(nets.to_cosmikyu_state_dict(module, kind), res / kind / name)
    for name in (T1D, T2D, NORM):
        shutil.copyfile(RESOURCES / name, res / name)
    return {"res": res, "pixgan": pix, "vaegan": vae}


def _import(capsys, *args):
    rc = main(["model", "import-cosmikyu", *map(str, args)])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _sha256(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def test_import_builds_a_model_directory_that_load_model_reads(ref, tmp_path, capsys, monkeypatch):
    out = tmp_path / "models" / "paper"
    rc, stdout, stderr = _import(capsys, "--from", ref["res"], "--out", out)
    assert rc == 0, stderr
    assert "41,833,484 parameters used (41,849,916 in the file)" in stdout
    assert "22,301,199 parameters used (22,309,439 in the file)" in stdout
    assert "a full sky 20.6 GB" in stdout  # run.memory_estimate("paper"), as docs/hpc.md states it
    assert f"export MMDL_MODELS={out.parent}" in stdout and "mmdl generate --preset paper" in stdout
    model = load_model(out)
    assert (model.format, model.name, model.pixgan.name, model.vaegan.name) == \
        ("cosmikyu", "paper", "generator_6.pt", "generator_13.pt")
    monkeypatch.setenv("MMDL_MODELS", str(out.parent))
    assert load_model("paper").path == out  # what --preset paper finds

    # the checksums recorded are the files', and the copied checkpoints are byte-identical
    sources = json.loads((out / "model.json").read_text())["imported"]["reference_files"]
    res = ref["res"]
    files = {"pixgan": res / "pixgan" / "generator_6.pt", "vaegan": res / "vaegan" / "generator_13.pt",
             "transfer_1d": res / T1D, "transfer_2d": res / T2D, "normalization": res / NORM}
    assert set(sources) == set(files)
    for role, path in files.items():
        assert sources[role]["sha256"] == _sha256(path) and sources[role]["bytes"] == path.stat().st_size
    assert _sha256(model.pixgan) == sources["pixgan"]["sha256"]
    assert _sha256(model.vaegan) == sources["vaegan"]["sha256"]

    # the transfer functions are the reference file's values, read here with numpy
    with np.load(RESOURCES / T1D) as f:
        assert set(model.calibration.transfer_1d) == {"kappa", "ksz", "tsz"}
        for comp, fl in model.calibration.transfer_1d.items():
            np.testing.assert_array_equal(fl, f[comp])
    with np.load(RESOURCES / T2D, allow_pickle=True) as f:
        assert set(model.calibration.transfer_2d) == {"kappa", "ksz", "tsz"}
        for comp, (py, px) in model.calibration.transfer_2d.items():
            d = f[comp].item()
            np.testing.assert_array_equal(py, d["py"])
            np.testing.assert_array_equal(px, d["px"])
    assert not (model.calibration.pixel_tables or model.calibration.source_tables or model.calibration.mixing)
    if hasattr(model.calibration, "tile_extraction"):
        assert model.calibration.tile_extraction == "reference"

    # the normalisation: the reference file's numbers, which are the paper table's
    with np.load(RESOURCES / NORM, allow_pickle=True) as f:
        for ours, theirs in (("kappa", "kappa"), ("tsz", "tsz"), ("cib", "ir_pts"), ("radio", "rad_pts")):
            d = f[theirs].item()
            assert model.normalization[ours].mean == d["znorm_mean"]
            assert model.normalization[ours].std == d["znorm_std"]
            assert model.normalization[ours].log_scale == d.get("lognorm_std")
    assert model.normalization == NORMALIZATION

    # the weights the pipeline's runner loads are the networks written above
    for kind in ("pixgan", "vaegan"):
        loaded = nets.load(getattr(model, kind), kind=kind).state_dict()
        for key, tensor in ref[kind].state_dict().items():
            assert torch.equal(loaded[key], tensor), f"{kind} {key}"

    # a second import into the same directory is refused, replaced with --force
    rc, _, stderr = _import(capsys, "--from", ref["res"], "--out", out)
    assert rc == 2 and "already holds a model" in stderr and "--force" in stderr
    rc, _, stderr = _import(capsys, "--from", ref["res"], "--out", out, "--force")
    assert rc == 0, stderr
    assert sorted(p.name for p in out.parent.iterdir()) == ["paper"]  # no build or replaced folders left


def test_a_missing_file_is_named(ref, tmp_path, capsys):
    partial = tmp_path / "resources"
    (partial / "pixgan").mkdir(parents=True)
    (partial / "pixgan" / "generator_6.pt").symlink_to(ref["res"] / "pixgan" / "generator_6.pt")
    for name in (T1D, T2D):
        (partial / name).symlink_to(ref["res"] / name)
    rc, _, stderr = _import(capsys, "--from", partial, "--out", tmp_path / "m")
    assert rc == 2
    assert "generator_13.pt" in stderr and NORM in stderr and "generator_6.pt" not in stderr
    assert "dwhan89/cosmikyu" in stderr and "git lfs pull" in stderr
    rc, _, stderr = _import(capsys, "--from", ref["res"], "--vaegan", tmp_path / "nothere.pt",
                            "--out", tmp_path / "m")
    assert rc == 2 and f"vaegan file {tmp_path / 'nothere.pt'} not found" in stderr
    assert not (tmp_path / "m").exists()
    # files given one by one complete what --from lacks
    rc, _, stderr = _import(capsys, "--from", partial, "--vaegan", ref["res"] / "vaegan" / "generator_13.pt",
                            "--normalization", ref["res"] / NORM, "--out", tmp_path / "m", "--name", "mine")
    assert rc == 0, stderr
    assert load_model(tmp_path / "m").name == "mine"


def _refused(capsys, ref, tmp_path, *override):
    rc, _, stderr = _import(capsys, "--from", ref["res"], *override, "--out", tmp_path / "m")
    assert rc == 2
    assert not (tmp_path / "m").exists()  # nothing written
    return stderr


def test_foreign_or_truncated_state_dicts_are_refused_naming_file_and_key(ref, tmp_path, capsys):
    pix_file, vae_file = ref["res"] / "pixgan" / "generator_6.pt", ref["res"] / "vaegan" / "generator_13.pt"
    # the VAEGAN file given as the PIXGAN: its first foreign key is named
    err = _refused(capsys, ref, tmp_path, "--pixgan", vae_file)
    assert f"pixgan file {vae_file} is not the reference's generator_6.pt" in err
    assert "missing key 'model_dict.down5.model.0.weight'" in err
    assert "unexpected key 'model_dict.LF.weight'" in err
    # a truncated state dict: the last entry dropped
    state = nets.to_cosmikyu_state_dict(ref["vaegan"], "vaegan")
    last = next(reversed(state))
    del state[last]
    truncated = tmp_path / "truncated.pt"
    torch.save(state, truncated)
    err = _refused(capsys, ref, tmp_path, "--vaegan", truncated)
    assert f"vaegan file {truncated}" in err and f"missing key {last!r}" in err
    # a mis-shaped tensor
    state = nets.to_cosmikyu_state_dict(ref["vaegan"], "vaegan")
    key = "model_dict.down0.model.0.weight"
    state[key] = state[key][:, :4]
    torch.save(state, truncated)
    err = _refused(capsys, ref, tmp_path, "--vaegan", truncated)
    assert f"vaegan file {truncated}" in err and f"key {key!r} has shape (64, 4, 4, 4)" in err
    # a file cut short, a Git LFS pointer, an mmdl checkpoint
    cut = tmp_path / "cut.pt"
    cut.write_bytes(pix_file.read_bytes()[:4096])
    assert "cannot be read as a torch file" in _refused(capsys, ref, tmp_path, "--pixgan", cut)
    pointer = tmp_path / "pointer.pt"
    pointer.write_text("version https://git-lfs.github.com/spec/v1\noid sha256:0\nsize 167465643\n")
    assert "Git LFS pointer" in _refused(capsys, ref, tmp_path, "--pixgan", pointer)
    ours = nets.save(tmp_path / "ours.pt", nets.UNetGenerator(base=8, depth=5, max_width=32, tile=32))
    assert "is an mmdl checkpoint" in _refused(capsys, ref, tmp_path, "--pixgan", ours)


def test_foreign_transfer_and_normalisation_files_are_refused(ref, tmp_path, capsys):
    err = _refused(capsys, ref, tmp_path, "--transfer-1d", ref["res"] / NORM)
    assert f"transfer_1d file {ref['res'] / NORM} is not the reference's {T1D}" in err
    err = _refused(capsys, ref, tmp_path, "--normalization", ref["res"] / T2D)
    assert f"normalization file {ref['res'] / T2D}" in err and "missing key 'ir_pts'" in err
    # the right keys at another band limit or grid
    short = tmp_path / "short_1d.npz"
    with np.load(RESOURCES / T1D) as f:
        np.savez(short, **{k: f[k][:5001] for k in f.files})
    err = _refused(capsys, ref, tmp_path, "--transfer-1d", short)
    assert f"transfer_1d file {short}: key 'kappa'" in err and "(5001,)" in err and "(10001,)" in err
    small = tmp_path / "small_2d.npz"
    with np.load(RESOURCES / T2D, allow_pickle=True) as f:
        entries = {k: f[k].item() for k in f.files}
    entries["tsz"] = {"py": entries["tsz"]["py"][:2700], "px": entries["tsz"]["px"][:5400]}
    np.savez(small, **{k: np.array(v, dtype=object) for k, v in entries.items()})
    err = _refused(capsys, ref, tmp_path, "--transfer-2d", small)
    assert f"transfer_2d file {small}: tsz['py'] has shape (2700,)" in err and "(21600, 43200)" in err


def test_the_2d_transfer_function_can_be_left_out(ref, tmp_path, capsys):
    rc, out, stderr = _import(capsys, "--from", ref["res"], "--no-transfer-2d", "--out", tmp_path / "m")
    assert rc == 0, stderr
    assert "1-D (the 2-D left out)" in out
    model = load_model(tmp_path / "m")
    assert not model.calibration.transfer_2d
    with np.load(RESOURCES / T1D) as f:
        np.testing.assert_array_equal(model.calibration.transfer_1d["kappa"], f["kappa"])
    rc, _, stderr = _import(capsys, "--from", ref["res"], "--no-transfer-2d", "--transfer-2d",
                            ref["res"] / T2D, "--out", tmp_path / "m2")
    assert rc == 2 and "contradict" in stderr and not (tmp_path / "m2").exists()
