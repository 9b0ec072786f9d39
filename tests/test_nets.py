import json
import pickle

import numpy as np
import pytest
import torch
from conftest import DATA

from mmdl import nets
from mmdl.nets.blocks import LinearChannel, ScaledArcTanh, ScaledTanh
from mmdl.sky import normalization

REFERENCE_KEYS = json.loads((DATA / "cosmikyu_state_dict_keys.json").read_text())
# numel of the parameters in the reference files (paper / torchsummary / LFS sizes), unused modules included
REFERENCE_TOTALS = {"pixgan": 41_849_916, "vaegan": 22_309_439, "dcgan": 15_361_871, "critic": 11_164_609}


def small(kind):
    return {
        "pixgan": {"base": 8, "depth": 5, "max_width": 32, "tile": 32},
        "vaegan": {"base": 8, "depth": 4, "tile": 32},
        "dcgan": {"latent": 16, "base": 8, "depth": 4, "tile": 32},
        "critic": {"base": 8, "depth": 4, "tile": 32},
    }[kind]


@pytest.mark.parametrize("cls, count", [
    (nets.Critic, 11_164_609), (nets.DCGANGenerator, 15_361_871),
    (nets.UNetGenerator, 41_833_484), (nets.VAEGANGenerator, 22_301_199),
])
def test_paper_parameter_counts(cls, count):
    assert nets.count_parameters(cls()) == count


def test_output_shapes_paper_and_small():
    torch.manual_seed(0)
    with torch.inference_mode():
        assert nets.UNetGenerator().eval()(torch.randn(2, 1, 128, 128)).shape == (2, 4, 128, 128)
        assert nets.VAEGANGenerator().eval()(torch.randn(2, 5, 128, 128)).shape == (2, 5, 128, 128)
        assert nets.DCGANGenerator().eval()(torch.randn(2, 256)).shape == (2, 5, 128, 128)
        assert nets.Critic()(torch.randn(2, 5, 128, 128)).shape == (2, 1)
        assert nets.UNetGenerator(**small("pixgan")).eval()(torch.randn(3, 1, 32, 32)).shape == (3, 4, 32, 32)
        vaegan = nets.VAEGANGenerator(**small("vaegan")).eval()
        assert vaegan(torch.randn(3, 5, 32, 32)).shape == (3, 5, 32, 32)
        assert nets.DCGANGenerator(**small("dcgan")).eval()(torch.randn(3, 16)).shape == (3, 5, 32, 32)
        assert nets.Critic(**small("critic"))(torch.randn(3, 5, 32, 32)).shape == (3, 1)
    with pytest.raises(ValueError, match="divisible by 2\\^depth"):
        nets.UNetGenerator(tile=96)


def test_resize_up_block_has_no_checkerboard_and_transpose_does():
    """On a constant input a stride-2 transposed convolution gives even and odd pixels different
    tap sums (a 2-pixel period); nearest doubling + a 3x3 convolution gives a constant output away
    from the border (Odena et al. 2016)."""
    torch.manual_seed(0)
    x = torch.ones(1, 4, 8, 8)
    for mode, periodic in (("transpose", True), ("resize", False)):
        up = nets.blocks.Up(4, 3, norm=False, act="none", upsample=mode)
        torch.nn.init.normal_(up.conv.weight, 0.0, 0.02)
        with torch.inference_mode():
            y = up(x)[0, :, 2:-2, 2:-2]
        assert y.shape == (3, 12, 12)
        spread = (y.amax(dim=(1, 2)) - y.amin(dim=(1, 2))).max().item()
        assert (spread > 1e-3) if periodic else (spread < 1e-6), (mode, spread)
    with pytest.raises(ValueError, match="unknown upsampling 'bilinear'"):
        nets.blocks.Up(4, 3, upsample="bilinear")


@pytest.mark.parametrize("kind", ["pixgan", "vaegan", "dcgan"])
def test_resize_generators_keep_shapes_and_round_trip(kind, tmp_path):
    torch.manual_seed(1)
    net = nets.build(kind, **small(kind), upsample="resize").eval()
    x = torch.randn(2, 16) if kind == "dcgan" else torch.randn(2, 1 if kind == "pixgan" else 5, 32, 32)
    with torch.inference_mode():
        y = net(x)
    assert y.shape == (2, 4 if kind == "pixgan" else 5, 32, 32)
    ups = [m for m in net.modules() if isinstance(m, nets.blocks.Up)]
    assert ups and all(isinstance(m.conv, torch.nn.Conv2d) and m.conv.kernel_size == (3, 3) for m in ups)
    back = nets.load(nets.save(tmp_path / "net.pt", net))
    assert back.config == net.config and back.config["upsample"] == "resize"
    with torch.inference_mode():
        torch.testing.assert_close(back(x), y)


def test_scaled_tanh_range_slope_and_inverse():
    st, inv = ScaledTanh(), ScaledArcTanh()
    x = torch.linspace(-1e4, 1e4, 10001, dtype=torch.float64)
    y = st(x)
    assert y.abs().max() <= 15 and y.max() > 14.99
    assert st.a == 15 and st.b == pytest.approx(2 / 15)
    eps = 1e-6
    e = torch.tensor(eps, dtype=torch.float64)
    slope = (st(e) - st(-e)) / (2 * eps)
    assert slope.item() == pytest.approx(2.0, rel=1e-9)
    z = torch.linspace(-14.9, 14.9, 101, dtype=torch.float64)
    torch.testing.assert_close(st(inv(z)), z, rtol=1e-12, atol=1e-12)


def test_linear_channel_is_a_per_channel_affine_map():
    lc = LinearChannel(5)
    x = torch.randn(4, 5, 8, 8)
    # independent formulation of the reference: diagonal matrix times the channel vector, plus bias
    diag = torch.diag(lc.weight)
    expected = torch.einsum("cd,ndhw->nchw", diag, x) + lc.bias[None, :, None, None]
    torch.testing.assert_close(lc(x), expected)
    torch.manual_seed(0)
    big = LinearChannel(100_000)
    assert big.weight.mean().item() == pytest.approx(1.0, abs=1e-3)
    assert big.weight.std().item() == pytest.approx(0.02, rel=0.02)
    assert big.bias.mean().item() == pytest.approx(0.0, abs=1e-3)


def test_vaegan_with_zero_decoder_returns_its_input():
    net = nets.VAEGANGenerator(**small("vaegan")).double().eval()
    with torch.no_grad():
        net.head.weight.zero_()
        net.head.bias.zero_()
    x = 14.0 * torch.tanh(torch.randn(4, 5, 32, 32, dtype=torch.float64))
    with torch.inference_mode():
        torch.testing.assert_close(net(x), x, rtol=1e-12, atol=1e-12)


def test_weight_initialisation_as_reference():
    torch.manual_seed(1)
    net = nets.UNetGenerator()
    w = net.down[3].conv.weight
    assert w.mean().item() == pytest.approx(0.0, abs=1e-3) and w.std().item() == pytest.approx(0.02, rel=0.01)
    bn = net.down[3].norm
    assert bn.weight.std().item() == pytest.approx(0.02, rel=0.2) and bn.bias.abs().max().item() == 0


@pytest.mark.parametrize("kind", ["pixgan", "vaegan", "dcgan", "critic"])
def test_reference_layout_is_the_derived_key_list(kind):
    layout = nets.cosmikyu_layout(kind)
    assert [[k, list(s)] for k, s in layout] == REFERENCE_KEYS[kind]
    params = sum(int(np.prod(s)) for k, s in REFERENCE_KEYS[kind]
                 if not k.endswith(("running_mean", "running_var", "num_batches_tracked")))
    assert params == REFERENCE_TOTALS[kind]


def _reference_state_dict(kind, seed=0):
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for key, shape in REFERENCE_KEYS[kind]:
        if key.endswith("num_batches_tracked"):
            sd[key] = torch.tensor(100, dtype=torch.long)
        elif key.endswith("running_var"):
            sd[key] = 0.5 + torch.rand(shape, generator=g)
        else:
            sd[key] = 0.02 * torch.randn(shape, generator=g)
    return sd


@pytest.mark.parametrize("kind", ["pixgan", "vaegan", "dcgan", "critic"])
def test_reference_state_dict_loads_strictly_and_round_trips(kind):
    sd = _reference_state_dict(kind)
    net = nets.from_cosmikyu_state_dict(sd, kind)
    assert not net.training
    back = nets.to_cosmikyu_state_dict(net, kind)
    assert list(back) == [k for k, _ in REFERENCE_KEYS[kind]]
    for key, _ in REFERENCE_KEYS[kind]:
        if ".up7." in key or (kind == "vaegan" and ".up5." in key):
            continue  # modules the reference builds but never calls
        torch.testing.assert_close(back[key], sd[key])


def test_reference_weights_drive_the_forward():
    sd = _reference_state_dict("pixgan", seed=3)
    net = nets.from_cosmikyu_state_dict(sd, "pixgan")
    x = torch.randn(2, 1, 128, 128)
    with torch.inference_mode():
        y = net(x)
    # the first convolution holds the reference's weights: check one activation by hand
    conv = torch.nn.functional.conv2d(x, sd["model_dict.down0.model.0.weight"],
                                      sd["model_dict.down0.model.0.bias"], stride=2, padding=1)
    torch.testing.assert_close(net.down[0].conv(x), conv)
    # the output layer is Linear Channel then Scaled Tanh with the reference's LC weights
    pre = net.output(torch.zeros(1, 128, 64, 64))
    weight, bias = sd["model_dict.final.0.weight"], sd["model_dict.final.0.bias"]
    lc = weight[None, :, None, None] * pre + bias[None, :, None, None]
    torch.testing.assert_close(net.squash(net.head(pre)), 15 * torch.tanh(2 / 15 * lc))
    assert y.shape == (2, 4, 128, 128)


def test_reference_state_dict_errors_name_the_key():
    sd = _reference_state_dict("pixgan")
    missing = dict(sd)
    del missing["model_dict.up3.model.1.running_var"]
    with pytest.raises(KeyError, match="missing key 'model_dict.up3.model.1.running_var'"):
        nets.from_cosmikyu_state_dict(missing, "pixgan")
    unused_missing = dict(sd)
    del unused_missing["model_dict.up7.model.0.weight"]
    with pytest.raises(KeyError, match="model_dict.up7.model.0.weight"):
        nets.from_cosmikyu_state_dict(unused_missing, "pixgan")
    bad = dict(sd)
    bad["model_dict.down2.model.0.weight"] = torch.zeros(256, 128, 3, 3)
    with pytest.raises(ValueError, match=r"'model_dict.down2.model.0.weight' has shape \(256, 128, 3, 3\)"):
        nets.from_cosmikyu_state_dict(bad, "pixgan")
    with pytest.raises(KeyError, match="not a cosmikyu pixgan state dict"):
        nets.from_cosmikyu_state_dict(_reference_state_dict("vaegan"), "pixgan")
    with pytest.raises(ValueError, match="unknown network kind 'resunet'"):
        nets.from_cosmikyu_state_dict(sd, "resunet")


def test_own_checkpoint_is_self_describing(tmp_path):
    net = nets.UNetGenerator(**small("pixgan")).eval()
    path = nets.save(tmp_path / "pixgan.pt", net, metadata={"trained_on": "test"})
    back = nets.load(path)
    assert isinstance(back, nets.UNetGenerator) and back.config == net.config
    x = torch.randn(2, 1, 32, 32)
    with torch.inference_mode():
        torch.testing.assert_close(back(x), net(x))
    assert nets.read_metadata(path) == {"trained_on": "test"}
    with pytest.raises(ValueError, match="holds a pixgan network, not a vaegan"):
        nets.load(path, kind="vaegan")
    # a bare reference state dict needs its kind
    ref = tmp_path / "generator_6.pt"
    torch.save(_reference_state_dict("critic"), ref)
    assert isinstance(nets.load(ref, kind="critic"), nets.Critic)
    with pytest.raises(ValueError, match="pass kind="):
        nets.load(ref)
    with pytest.raises(FileNotFoundError, match="checkpoint file not found"):
        nets.load(tmp_path / "absent.pt")


class Payload:
    def __reduce__(self):
        return (print, ("this would run at load time",))


def test_checkpoint_needing_arbitrary_unpickling_is_refused(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"state_dict": Payload()}, path)
    with pytest.raises(nets.UnsafeCheckpointError, match="needs arbitrary unpickling"):
        nets.load(path, kind="pixgan")
    with open(tmp_path / "plain.pkl", "wb") as fh:
        pickle.dump(Payload(), fh)
    with pytest.raises(nets.UnsafeCheckpointError):
        nets.load(tmp_path / "plain.pkl")


def _runner(vaegan=True, **kw):
    torch.manual_seed(0)
    pix = nets.UNetGenerator(**small("pixgan")).eval()
    vae = nets.VAEGANGenerator(**small("vaegan")).eval() if vaegan else None
    return nets.TileInference(pix, vae, device="cpu", **kw)


def test_tile_inference_shapes_units_and_batching():
    kappa = np.random.default_rng(0).normal(size=(7, 32, 32)).astype(np.float32)
    a = _runner(batch_size=3)(kappa)
    b = _runner(batch_size=7)(kappa[:, None])
    assert a.shape == (7, 5, 32, 32) and a.dtype == np.float32
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)
    assert (a[:, 3:] >= 0).all()  # sources clipped
    # without VAEGAN the kappa channel is the input, un-normalised
    out = _runner(vaegan=False)(kappa)
    np.testing.assert_allclose(out[:, 0], normalization.unnormalize(kappa, "kappa"), rtol=1e-6)
    # un-normalisation applied per channel: matches the runner's normalised output
    run = _runner(vaegan=False, clip_sources=False)
    z = run.normalized(kappa)
    np.testing.assert_allclose(run(kappa)[:, 2], normalization.unnormalize(z[:, 2], "tsz"), rtol=1e-5)


def test_tile_inference_bad_input():
    run = _runner()
    with pytest.raises(ValueError, match=r"must be \(N, 1, 32, 32\)"):
        run(np.zeros((2, 2, 32, 32), np.float32))
    with pytest.raises(ValueError, match=r"must be \(N, 1, 32, 32\)"):
        run(np.zeros((2, 1, 64, 64), np.float32))
    bad = np.zeros((2, 32, 32), np.float32)
    bad[0, 1, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        run(bad)
    with pytest.raises(ValueError, match="PIXGAN must map 1 channel to 4"):
        nets.TileInference(nets.UNetGenerator(in_channels=2, **small("pixgan")))
    with pytest.raises(ValueError, match="for CUDA devices"):
        _runner(precision="bf16")


def test_tile_inference_sets_threads():
    before = torch.get_num_threads()
    try:
        _runner(threads=1)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
