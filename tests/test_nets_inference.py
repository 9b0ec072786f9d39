"""Networks prepared for inference: batch norm folded into the convolutions, channels-last memory;
outputs equal to the modules as built (the reference's layer sequence) to float32 rounding."""

import numpy as np
import pytest
import torch
from torch import nn

from mmdl import nets
from mmdl.nets.inference import inference_copy
from mmdl.products import NETWORK_CHANNELS, SOURCE_MAPS
from mmdl.sky import normalization

SMALL = {"pixgan": {"base": 8, "depth": 5, "max_width": 32, "tile": 32},
         "vaegan": {"base": 8, "depth": 4, "tile": 32}}


def trained_like(module, seed):
    """``module`` in eval mode with batch-norm statistics and affine terms far from the identity, as
    after training (running means ~N(0, 0.5), variances in [0.2, 3], gains ~N(1, 0.3))."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, nn.BatchNorm2d):
                n = m.num_features
                m.running_mean.copy_(0.5 * torch.randn(n, generator=g))
                m.running_var.copy_(0.2 + 2.8 * torch.rand(n, generator=g))
                m.weight.copy_(1 + 0.3 * torch.randn(n, generator=g))
                m.bias.copy_(0.2 * torch.randn(n, generator=g))
    return module.eval()


def networks(seed=0):
    torch.manual_seed(seed)
    return (trained_like(nets.UNetGenerator(**SMALL["pixgan"]), seed),
            trained_like(nets.VAEGANGenerator(**SMALL["vaegan"]), seed + 1))


def kappa_tiles(n=6, seed=0):
    return np.random.default_rng(seed).normal(size=(n, 1, 32, 32)).astype(np.float32)


@pytest.mark.parametrize("kind", ["pixgan", "vaegan"])
def test_folded_copy_equals_the_module_and_leaves_it_alone(kind):
    pix, vae = networks()
    module = pix if kind == "pixgan" else vae
    before = {k: v.clone() for k, v in module.state_dict().items()}
    folded = inference_copy(module)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in folded.modules())
    n_bn = sum(isinstance(m, nn.BatchNorm2d) for m in module.modules())
    assert n_bn == (7 if kind == "pixgan" else 6)  # the copy folded them all, Up (transposed) ones too
    assert module.state_dict().keys() == before.keys()
    assert all(torch.equal(module.state_dict()[k], v) for k, v in before.items())
    cin = 1 if kind == "pixgan" else 5
    x = torch.from_numpy(np.random.default_rng(1).normal(size=(4, cin, 32, 32)).astype(np.float32))
    with torch.inference_mode():
        want = module(x)
        got = folded(x.contiguous(memory_format=torch.channels_last))
        assert got.is_contiguous(memory_format=torch.channels_last)
        assert (want - got).abs().max() <= 1e-4


def test_folding_a_transposed_convolution_against_its_batch_norm_by_hand():
    torch.manual_seed(3)
    up = trained_like(nets.blocks.Up(6, 5), 3)
    folded = inference_copy(up)
    x = torch.randn(2, 6, 8, 8)
    with torch.inference_mode():
        y = nn.functional.conv_transpose2d(x, up.conv.weight, up.conv.bias, stride=2, padding=1)
        bn = up.norm
        y = (y - bn.running_mean[:, None, None]) / torch.sqrt(bn.running_var[:, None, None] + bn.eps)
        y = torch.relu(y * bn.weight[:, None, None] + bn.bias[:, None, None])
        np.testing.assert_allclose(folded(x).numpy(), y.numpy(), rtol=0, atol=1e-5)


def test_folded_resize_generators_equal_the_modules():
    torch.manual_seed(4)
    pix = trained_like(nets.UNetGenerator(**SMALL["pixgan"], upsample="resize"), 4)
    vae = trained_like(nets.VAEGANGenerator(**SMALL["vaegan"], upsample="resize"), 5)
    kappa = kappa_tiles(5)
    run = nets.TileInference(pix, vae, device="cpu", batch_size=2, clip_sources=False)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in run.pixgan.modules())
    with torch.inference_mode():
        x = torch.from_numpy(kappa)
        z = vae(torch.cat([x, pix(x)], 1)).numpy()
    np.testing.assert_allclose(run.normalized(kappa), z, rtol=0, atol=1e-4)


def test_runner_equals_the_unfolded_modules_in_fp32():
    pix, vae = networks(5)
    kappa = kappa_tiles(7)
    run = nets.TileInference(pix, vae, device="cpu", batch_size=3, clip_sources=False)
    with torch.inference_mode():
        x = torch.from_numpy(kappa)
        z = vae(torch.cat([x, pix(x)], 1)).numpy()
    np.testing.assert_allclose(run.normalized(kappa), z, rtol=0, atol=1e-4)
    physical = run(kappa)
    for c, name in enumerate(NETWORK_CHANNELS):
        want = normalization.unnormalize(z[:, c], name)
        np.testing.assert_allclose(physical[:, c], want, rtol=1e-4, atol=1e-4 * np.abs(want).max(),
                                   err_msg=name)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in run.pixgan.modules())
    assert any(isinstance(m, nn.BatchNorm2d) for m in pix.modules())  # the caller's modules as they were
    clipped = nets.TileInference(pix, vae, device="cpu", batch_size=3)(kappa)
    for name in SOURCE_MAPS:
        c = NETWORK_CHANNELS.index(name)
        np.testing.assert_array_equal(clipped[:, c], np.maximum(physical[:, c], 0))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="half precision runs on CUDA only")
@pytest.mark.parametrize("precision", ["bf16", "fp16"])
def test_half_precision_keeps_the_products_statistics(precision):
    pix, vae = networks(7)
    kappa = kappa_tiles(32)
    ref = nets.TileInference(pix, vae, device="cuda", precision="fp32").normalized(kappa)
    half = nets.TileInference(pix, vae, device="cuda", precision=precision).normalized(kappa)
    for c in range(len(NETWORK_CHANNELS)):
        assert abs(half[:, c].mean() - ref[:, c].mean()) < 0.02 * ref[:, c].std()
        assert abs(half[:, c].std() / ref[:, c].std() - 1) < 0.02

