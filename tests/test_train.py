"""WGAN-GP trainer, the recipe at toy size, and calibration of the corrections."""

import importlib.util
import itertools
from pathlib import Path

import numpy as np
import pytest
import torch
from pixell import curvedsky, enmap
from scipy.stats import wasserstein_distance
from torch import nn

from mmdl import nets
from mmdl.geometry import fullsky_geometry, row_pixel_area
from mmdl.pipeline.corrections import apply_transfer_1d, apply_transfer_2d
from mmdl.products import NETWORK_CHANNELS
from mmdl.sky import mjy_to_uk, theory_spectra
from mmdl.sky.normalization import NormParams, normalize
from mmdl.sky.sources import map_fluxes
from mmdl.store import MapGeometry
from mmdl.train import calibrate
from mmdl.train.recipe import PHYSICAL_SIGNS, RecipeConfig, network_builders, tsz_curriculum
from mmdl.train.wgan import (
    PhysicalUnits,
    Trainer,
    WGANConfig,
    gradient_penalty,
    pdf_loss,
    spectrum_bins,
    spectrum_loss,
    variance_loss,
)

T = 16


def _pixgan_trainer(data, workdir=None, seed=0, units=None, **kw):
    torch.manual_seed(seed)
    G = nets.UNetGenerator(base=4, depth=4, max_width=16, tile=T)
    D = nets.Critic(5, base=4, depth=3, tile=T)
    cfg = WGANConfig(batch_size=8, variance_penalty=100.0, seed=3, checkpoint_every=16, metrics_every=16,
                     **kw)
    return Trainer("pixgan", G, D, data, cfg, workdir=workdir, units=units)


def _data(n=32, seed=0):
    return np.random.default_rng(seed).standard_normal((n, 5, T, T)).astype(np.float32)


class Linear(nn.Module):
    def __init__(self, n):
        super().__init__()
        self.w = nn.Parameter(torch.linspace(-1, 2, n))

    def forward(self, x):
        return x.flatten(1) @ self.w + 0.3


class Quadratic(nn.Module):
    def forward(self, x):
        return 0.5 * (x.flatten(1) ** 2).sum(1)


def test_gradient_penalty_by_hand():
    g = torch.Generator().manual_seed(0)
    real, fake = torch.randn(6, 2, 3, 3, generator=g), torch.randn(6, 2, 3, 3, generator=g)
    eps = torch.rand(6, 1, 1, 1, generator=g)
    lin = Linear(18)
    # D = w.x + b: the gradient is w at every x_hat, so the penalty is (|w| - 1)^2
    want = (torch.linalg.norm(lin.w.detach()) - 1) ** 2
    torch.testing.assert_close(gradient_penalty(lin, real, fake, eps), want)
    # D = |x|^2 / 2: the gradient is x_hat itself
    x_hat = eps * real + (1 - eps) * fake
    want = ((x_hat.flatten(1).norm(dim=1) - 1) ** 2).mean()
    torch.testing.assert_close(gradient_penalty(Quadratic(), real, fake, eps), want)
    # the penalty is differentiable in the critic's parameters (it trains the critic)
    gp = gradient_penalty(lin, real, fake, eps)
    gp.backward()
    w = lin.w.detach()
    torch.testing.assert_close(lin.w.grad, 2 * (w.norm() - 1) * w / w.norm())


def test_variance_loss_is_the_mean_absolute_variance_difference():
    a = torch.zeros(2, 2, 4, 4)
    b = torch.zeros(2, 2, 4, 4)
    b[:, 0, 0, 0] = 4.0  # variance (unbiased) of one 4 among 15 zeros: 16/16 - (4/16)^2 * 16/15
    v = torch.var(b[0, 0])
    torch.testing.assert_close(variance_loss(a, b), v / 2)


def test_spectrum_loss_measures_power_ratios_and_lost_correlation():
    gen = torch.Generator().manual_seed(0)
    kappa = torch.randn(16, 1, 32, 32, generator=gen)
    fg = 0.6 * kappa + 0.8 * torch.randn(16, 1, 32, 32, generator=gen)
    real = torch.cat([kappa, fg], 1)
    bins = spectrum_bins(32)
    k = np.fft.fftfreq(32) * 32
    kr = np.hypot(k[:, None], k[None, :])
    # disjoint bins covering 1 <= |k| <= T/2
    assert bins.sum(0).max() == 1 and bins.sum() == ((kr >= 1) & (kr <= 16)).sum()
    assert spectrum_loss(real, real, bins).item() == 0.0
    # a fake with 3x the amplitude of every channel: |ln 9| per bin, same correlation
    ln9 = torch.tensor(np.log(9.0), dtype=torch.float32)
    torch.testing.assert_close(spectrum_loss(real, 3 * real, bins), ln9)
    # a fake whose foreground has the sign flipped: same power, r -> -r, so |dr| = 2 |r| per bin
    flipped = torch.cat([kappa, -fg], 1)
    f = torch.fft.fft2(real - real.mean(dim=(-2, -1), keepdim=True))
    p0, p1, c = f[:, 0].abs() ** 2, f[:, 1].abs() ** 2, (f[:, 1] * f[:, 0].conj()).real
    r = [(c * b).sum() / torch.sqrt((p1 * b).sum() * (p0 * b).sum()) for b in bins]
    torch.testing.assert_close(spectrum_loss(real, flipped, bins), 2 * torch.stack(r).abs().mean())
    # the r part scales with r_weight and vanishes at 0; the power part does not move
    torch.testing.assert_close(spectrum_loss(real, flipped, bins, r_weight=0.25),
                               0.5 * torch.stack(r).abs().mean())
    assert spectrum_loss(real, flipped, bins, r_weight=0.0).item() < 1e-6
    torch.testing.assert_close(spectrum_loss(real, 3 * flipped, bins, r_weight=0.0), ln9)
    # power moved onto the grid axes with every annulus's total kept: radial bins cannot see it
    radial = spectrum_bins(32, axis_width=None)
    on = (k[:, None] == 0) | (k[None, :] == 0)
    gain = torch.ones(32, 32)
    p = (f.abs() ** 2).sum((0, 1))
    for ring in radial.bool():
        p_on, p_off = p[ring & torch.from_numpy(on)].sum(), p[ring & ~torch.from_numpy(on)].sum()
        if p_off > p_on > 0:
            gain[ring & torch.from_numpy(on)] = 2.0
            gain[ring & ~torch.from_numpy(on)] = (p_off - p_on) / p_off
    anisotropic = torch.fft.ifft2(f * gain.sqrt()).real
    assert spectrum_loss(real, anisotropic, radial) < 0.05
    assert spectrum_loss(real, anisotropic, bins) > 0.15
    assert spectrum_loss(real[:, :1], 3 * real[:, :1], bins) == pytest.approx(np.log(9.0))  # kappa alone



def test_spectrum_loss_channel_weights_leave_out_and_weigh_channels():
    gen = torch.Generator().manual_seed(1)
    kappa = torch.randn(8, 1, 32, 32, generator=gen)
    fgs = [0.5 * kappa + torch.randn(8, 1, 32, 32, generator=gen) for _ in range(2)]
    real = torch.cat([kappa, *fgs], 1)
    bins = spectrum_bins(32)
    ln9 = float(np.log(9.0))
    # channel 2 three times too bright and anti-correlated; channels 0 and 1 exact
    wrong = torch.cat([kappa, fgs[0], -3 * fgs[1]], 1)
    # kappa and channel 2 alone: (0 + ln 9) / 2 for the power, 2 |r| of channel 2 for r
    alone = spectrum_loss(real[:, [0, 2]], wrong[:, [0, 2]], bins).item()
    assert alone > ln9 / 2 + 0.3
    # weight 0 on channel 2: nothing is wrong elsewhere
    assert spectrum_loss(real, wrong, bins, channel_weights=(1, 1, 0)).item() < 1e-6
    # weight only on kappa and channel 2: the two-channel loss; unweighted, channel 1 dilutes both parts
    weighted = spectrum_loss(real, wrong, bins, channel_weights=(1, 0, 1)).item()
    assert weighted == pytest.approx(alone, rel=1e-5)
    dr = alone - ln9 / 2
    assert spectrum_loss(real, wrong, bins).item() == pytest.approx(ln9 / 3 + dr / 2, rel=1e-5)
    # equal weights are the unweighted loss
    torch.testing.assert_close(spectrum_loss(real, wrong, bins, channel_weights=(2, 2, 2)),
                               spectrum_loss(real, wrong, bins))
    for bad in ((1, 1), (1, -1, 1), (0, 0, 0)):
        with pytest.raises(ValueError, match="channel_weights"):
            spectrum_loss(real, wrong, bins, channel_weights=bad)

def test_pdf_loss_is_the_one_point_wasserstein_distance():
    gen = torch.Generator().manual_seed(0)
    real = torch.randn(8, 3, 16, 16, generator=gen)
    assert pdf_loss(real, real).item() == 0.0
    # one-point only: the same pixel values in other places and other samples cost nothing
    perm = torch.randperm(real[:, 0].numel(), generator=gen)
    shuffled = real.transpose(0, 1).flatten(1)[:, perm].reshape(3, 8, 16, 16).transpose(0, 1)
    assert pdf_loss(real, shuffled).item() == 0.0
    # a shift by c_i in channel i: the mean of |c_i|
    c = torch.tensor([0.5, -1.5, 0.0]).view(1, 3, 1, 1)
    torch.testing.assert_close(pdf_loss(real, real + c, floor=False), torch.tensor(2.0 / 3))
    torch.testing.assert_close(pdf_loss(real, real + c.abs()), torch.tensor(2.0 / 3))
    # a scale by a: |a - 1| E|x|, exactly, since sort(a x) = a sort(x)
    torch.testing.assert_close(pdf_loss(real, 3 * real, floor=False), 2 * real.abs().mean())
    # against scipy's W1 of two different samples, per channel
    fake = 0.5 + 2 * torch.randn(8, 3, 16, 16, generator=gen).exp()
    want = np.mean([wasserstein_distance(real[:, i].ravel().numpy(), fake[:, i].ravel().numpy())
                    for i in range(3)])
    assert pdf_loss(real, fake, floor=False).item() == pytest.approx(want, rel=1e-5)
    # a sparse map (95 % zeros, 5 % ones) against a diffuse one of the same mean (0.05 everywhere)
    sparse = torch.zeros(1, 1, 20, 20)
    sparse.view(-1)[:20] = 1.0
    assert pdf_loss(sparse, torch.full_like(sparse, 0.05)).item() == pytest.approx(0.95 * 0.05 + 0.05 * 0.95)
    # with the floor, values below the real minimum (a negative flux: zero once clipped) cost nothing
    below = sparse.clone()
    below.view(-1)[20:] = -torch.rand(380, generator=gen)
    assert pdf_loss(sparse, below).item() == 0.0
    assert pdf_loss(sparse, below, floor=False).item() > 0.4
    # within tiles: offsets of whole tiles cost nothing, the shape of a tile's distribution does
    offsets = torch.randn(8, 3, 1, 1, generator=gen)
    assert pdf_loss(real, real + offsets, floor=False, within_tile=True).item() < 1e-6
    assert pdf_loss(real, real + offsets, floor=False).item() > 0.1
    assert pdf_loss(sparse, torch.full_like(sparse, 0.05), within_tile=True).item() == pytest.approx(
        0.95 * 0.05 + 0.05 * 0.95)  # the sparse tile minus its mean 0.05 against a flat 0
    # the gradient is finite: sign(fake - real) / (pixels per channel x channels) after sorting
    x = (real + c).requires_grad_(True)
    pdf_loss(real, x, floor=False).backward()
    n = real[:, 0].numel() * 3
    torch.testing.assert_close(x.grad, torch.sign(c).expand_as(real) / n)
    with pytest.raises(ValueError, match="one shape"):
        pdf_loss(real, real[:4])


def test_trainer_adds_the_pdf_term_only_when_asked():
    data = _data()
    paper = _pixgan_trainer(data).step()
    assert "pdf_w1" not in paper
    out = _pixgan_trainer(data, pdf_penalty=5.0).step()
    assert out["pdf_w1"] > 0
    # the generator loss carries 5 x the term on top of the paper's (same seed, same first batch)
    assert out["generator"] == pytest.approx(paper["generator"] + 5.0 * out["pdf_w1"], rel=1e-5)


TABLE = {"kappa": NormParams(None, 0.0, 0.05), "ksz": NormParams(None, 0.0, 2.0),
         "tsz": NormParams(2.9, -0.03, 0.19), "cib": NormParams(0.62, 0.35, 0.37),
         "radio": NormParams(0.46, 0.07, 0.28)}


def test_physical_units_invert_the_normalisation_and_keep_the_signs():
    rng = np.random.default_rng(0)
    phys = np.stack([rng.normal(0, 0.05, (4, 8, 8)), rng.normal(0, 2, (4, 8, 8)),
                     -rng.exponential(3, (4, 8, 8)), rng.exponential(1, (4, 8, 8)),
                     rng.exponential(0.5, (4, 8, 8)) * (rng.random((4, 8, 8)) < 0.1)], axis=1)
    z = np.stack([normalize(phys[:, c], n, TABLE) for c, n in enumerate(NETWORK_CHANNELS)], axis=1)
    units = PhysicalUnits.from_table(TABLE, NETWORK_CHANNELS, PHYSICAL_SIGNS)
    back = units(torch.from_numpy(z.astype(np.float64))).numpy()
    np.testing.assert_allclose(back, phys, rtol=1e-10, atol=1e-14)
    # values past zero flux (sources < 0, tSZ > 0 at 148 GHz) come back as zero, as the pipeline clips
    wrong = torch.from_numpy(np.stack([normalize(np.full((1, 2, 2), v), n, TABLE)
                                       for n, v in zip(NETWORK_CHANNELS, (0.1, -3, 5, -1, -1), strict=True)],
                                      axis=1))
    assert units(wrong)[0, :, 0, 0].tolist() == pytest.approx([0.1, -3, 0, 0, 0])


def test_trainer_adds_the_physical_spectrum_term_only_when_asked():
    data = _data()
    units = PhysicalUnits.from_table(TABLE, NETWORK_CHANNELS, PHYSICAL_SIGNS)
    paper = _pixgan_trainer(data, spectrum_penalty=2.0).step()
    assert "spectrum_physical" not in paper
    out = _pixgan_trainer(data, units=units, spectrum_penalty=2.0, physical_spectrum_penalty=3.0).step()
    assert out["spectrum_physical"] > 0 and out["spectrum"] == pytest.approx(paper["spectrum"])
    assert out["generator"] == pytest.approx(paper["generator"] + 3.0 * out["spectrum_physical"], rel=1e-5)
    with pytest.raises(ValueError, match="needs the normalisation"):
        _pixgan_trainer(data, physical_spectrum_penalty=3.0)
    # a weight per channel: the kSZ's weight 0 changes the term; bad weights fail before training
    weighted = _pixgan_trainer(data, units=units, spectrum_penalty=2.0, physical_spectrum_penalty=3.0,
                               physical_channel_weights=(1, 0, 1, 1, 1)).step()
    assert weighted["spectrum_physical"] != pytest.approx(out["spectrum_physical"])
    with pytest.raises(ValueError, match="channel_weights must be 5"):
        _pixgan_trainer(data, units=units, physical_spectrum_penalty=3.0, physical_channel_weights=(1, 0, 1))


def test_one_critic_step_decreases_the_critic_loss_on_a_fixed_batch():
    data = _data(8)
    tr = _pixgan_trainer(data, flips=False)
    tr.batch = 1  # not a generator batch, so the fakes stay fixed
    x = tr.load_batch(1)
    real, fake = tr._real_fake(x)
    fake = fake.detach()
    eps = torch.rand(8, 1, 1, 1, generator=torch.Generator().manual_seed(5))

    def loss():
        return (tr.D(fake).mean() - tr.D(real).mean() + 10 * gradient_penalty(tr.D, real, fake, eps)).item()

    before = loss()
    g_before = [p.clone() for p in tr.G.parameters()]
    tr.step()
    assert loss() < before
    assert all(torch.equal(a, b) for a, b in zip(g_before, tr.G.parameters(), strict=True))


def test_resuming_from_a_checkpoint_equals_training_straight_through(tmp_path):
    data = _data(32)
    straight = _pixgan_trainer(data, tmp_path / "a")
    straight.fit(96, progress=False)
    first = _pixgan_trainer(data, tmp_path / "b")
    first.fit(48, progress=False)
    resumed = _pixgan_trainer(data, tmp_path / "b", seed=99)  # other initial weights: the checkpoint wins
    resumed.fit(96, progress=False)
    assert resumed.batch == straight.batch == 12
    for a, b in zip(straight.G.state_dict().values(), resumed.G.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    for a, b in zip(straight.D.parameters(), resumed.D.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    lines = (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 6  # every 16 samples


def test_learning_rate_halving_restart(tmp_path):
    data = _data(32)
    distances = iter([1.0, 0.5, 2.0, 0.4, 0.3, 0.2, 0.1, 0.1])
    tr = _pixgan_trainer(data, tmp_path, halve_lr_on_degradation=1.5)
    tr.metrics = lambda t: {"distance": next(distances)}
    recs = tr.fit(64, progress=False)
    events = [r["event"] for r in recs if "event" in r]
    assert len(events) == 1 and tr.lr == pytest.approx(5e-5)


def test_demo_recipe_template_carries_the_extra_terms(tmp_path):
    spec = importlib.util.spec_from_file_location(
        "train_demo", Path(__file__).resolve().parents[1] / "scripts" / "train_demo.py")
    train_demo = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(train_demo)
    path = tmp_path / "recipe.toml"
    path.write_text(train_demo.RECIPE.format(primary="p.zarr", fresh="f.zarr", s2=1000, s3=2000,
                                             spectrum=10.0, physical=4.0, physical_r=0.25, pdf=150.0,
                                             within="true",
                                             split=0.16,
                                             upsample="resize", channel_weights=""))
    cfg = RecipeConfig.from_toml(path)
    wc = WGANConfig(**cfg.wgan)
    assert (wc.spectrum_penalty, wc.physical_spectrum_penalty, wc.physical_r_weight, wc.pdf_penalty,
            wc.pdf_within_tile, wc.physical_channel_weights) == (10.0, 4.0, 0.25, 150.0, True, None)
    weighted = tmp_path / "weighted.toml"
    weighted.write_text(train_demo.RECIPE.format(primary="p.zarr", fresh="f.zarr", s2=1000, s3=2000,
                                                 spectrum=10.0, physical=4.0, physical_r=0.25, pdf=0.0,
                                                 within="false", split=0.5, upsample="transpose",
                                                 channel_weights=train_demo.channel_weights_line(
                                                     [1.0, 0.0, 1.0, 1.0, 1.0])))
    assert WGANConfig(**RecipeConfig.from_toml(weighted).wgan).physical_channel_weights == [1, 0, 1, 1, 1]
    assert cfg.curriculum_split == 0.16 and cfg.samples == {"1": 0, "2": 1000, "3": 2000}
    assert cfg.nets.upsample == "resize"
    pixgan = network_builders(cfg.nets)["pixgan"]()
    assert pixgan.config["upsample"] == "resize" and isinstance(pixgan.output.conv, torch.nn.Conv2d)
    path.write_text(path.read_text().replace('upsample = "resize"', 'upsample = "pixelshuffle"'))
    with pytest.raises(ValueError, match="nets.upsample must be one of transpose, resize"):
        RecipeConfig.from_toml(path)


def test_tsz_curriculum_takes_the_bottom_fraction():
    x = np.zeros((10, 5, 4, 4))
    for i in range(10):
        x[i, 2, 0, 0] = 10 - i  # decreasing tSZ variance
    np.testing.assert_array_equal(tsz_curriculum(x, 0.8), np.arange(2, 10))


def test_calibration_restores_a_known_power_suppression():
    shape, wcs = fullsky_geometry(60.0)
    lmax = 80
    cl = theory_spectra(lmax)["kk"]
    ell = np.arange(lmax + 1)
    suppression = np.exp(-((ell / 50.0) ** 2))  # the "network" loses power on small scales
    refs, nets_ = [], []
    for s in range(6):
        alm = curvedsky.rand_alm(cl, lmax=lmax, seed=s)
        refs.append(np.asarray(curvedsky.alm2map(alm, enmap.zeros(shape, wcs))))
        suppressed = curvedsky.almxfl(alm, suppression)
        nets_.append(np.asarray(curvedsky.alm2map(suppressed, enmap.zeros(shape, wcs))))
    # alone, the 1-D transfer function is sqrt(C_ref / C_net) = 1 / suppression (smoothed, sigma_l = 10)
    from scipy.ndimage import gaussian_filter1d

    tf = calibrate.transfer_1d(cl, cl * suppression**2)
    ok = (ell >= 20) & (ell <= 60)
    want = gaussian_filter1d(1 / suppression[2:], 10, mode="nearest")[ok[2:]]
    np.testing.assert_allclose(tf[ok], want, rtol=1e-3)
    # a monopole the reference lacks is removed; one it has is rescaled
    offset = calibrate.transfer_1d(np.r_[0.0, 0.0, cl[2:]], np.r_[4.0, 1.0, cl[2:]])
    assert offset[0] == 0 and offset[1] == 0
    assert calibrate.transfer_1d(np.r_[1.0, 0.0, cl[2:]], np.r_[4.0, 0.0, cl[2:]])[0] == 0.5
    # the 2-D filter (the anisotropy: none here), then the 1-D one on the 2-D-corrected maps, restore
    # the power of a new realization (sigma_l = 3: smoothing this steep 1 / suppression with the
    # default 10 biases it high by 13 % at l = 10-30)
    fit = calibrate.fit_smooth_transfer(nets_, refs, wcs, lmax, sigma_l=3.0)
    geom = MapGeometry.car(shape, wcs)
    alm = curvedsky.rand_alm(cl, lmax=lmax, seed=100)  # a new realization
    m = np.asarray(curvedsky.alm2map(curvedsky.almxfl(alm, suppression), enmap.zeros(shape, wcs)))
    filtered = apply_transfer_2d(m.astype(np.float32), fit["py"], fit["px"])
    fixed = apply_transfer_1d(filtered, geom.shape, geom.wcs, fit["tf1d"], lmax)
    got = curvedsky.alm2cl(curvedsky.map2alm(enmap.ndmap(fixed.astype(float), wcs), lmax=lmax))
    want = curvedsky.alm2cl(alm)
    for lo, hi in ((10, 30), (30, 50), (50, 70)):
        assert got[lo:hi].sum() / want[lo:hi].sum() == pytest.approx(1.0, abs=0.1), (lo, hi)


def test_source_table_maps_network_counts_onto_the_reference():
    rng = np.random.default_rng(0)
    ref = np.where(rng.uniform(size=400_000) < 0.1, rng.pareto(1.5, 400_000) + 0.1, 0.0)
    net = np.where(rng.uniform(size=400_000) < 0.3, 2.0 * rng.pareto(2.5, 400_000) ** 0.7 + 0.02, 0.0)
    tin, tout = calibrate.source_table([net], [ref])
    assert np.all(np.diff(tin) > 0) and np.all(np.diff(tout) >= 0)
    fresh = np.where(rng.uniform(size=400_000) < 0.3, 2.0 * rng.pareto(2.5, 400_000) ** 0.7 + 0.02, 0.0)
    mapped = map_fluxes(fresh, tin, tout)
    for q in (0.93, 0.97, 0.99, 0.995):
        assert np.quantile(mapped, q) == pytest.approx(np.quantile(ref, q), rel=0.05)
    assert map_fluxes(np.zeros(3), tin, tout).tolist() == [0, 0, 0]


@pytest.mark.parametrize("lit", [0.3, 0.05])  # the network lights more pixels than the reference, or fewer
def test_source_table_keeps_the_reference_gap_below_its_faintest_source(lit):
    """A reference whose sources start at s_min = 0.1 has no pixel in (0, s_min); mapped network
    fluxes must not fill that gap, so the counts just above s_min are the reference's."""
    rng = np.random.default_rng(1)
    n = 400_000
    ref = np.where(rng.uniform(size=n) < 0.1, 0.1 * (1 + rng.pareto(1.0, n)), 0.0)

    def network():
        return np.where(rng.uniform(size=n) < lit, rng.lognormal(-1.0, 1.0, n), 0.0)

    tables = calibrate.source_table([network()], [ref])
    resampled = calibrate.resample_table(*tables)
    assert len(resampled[0]) == calibrate.TABLE_POINTS and np.all(np.diff(resampled[0]) > 0)
    fresh = network()
    for tin, tout in (tables, resampled):
        mapped = map_fluxes(fresh, tin, tout)
        assert np.mean((mapped > 0) & (mapped < 0.1)) < 5 / n
        if lit > 0.1:  # with pixels enough to fill them, the reference's faintest counts
            first = [np.sum((m >= 0.1) & (m < 0.11)) for m in (mapped, ref)]
            assert first[0] == pytest.approx(first[1], rel=0.1)


def test_recipe_step1_trains_a_dcgan_and_writes_intermediate_product_1(tmp_path):
    import zarr

    from mmdl.train.patches import band_geometry, prepare_patches
    from mmdl.train.recipe import Recipe, RecipeConfig

    shape, _ = band_geometry(16.0, 10.0)
    rng = np.random.default_rng(0)

    def sky(i):  # any 5-channel band in physical units will do for the mechanics
        x = rng.standard_normal((5,) + shape).astype(np.float32)
        x[3:] = np.abs(x[3:]) * 5
        return x

    counts = {"train": 16, "validation": 8, "test": 0}
    primary = prepare_patches(tmp_path / "p.zarr", sky, [(0,), (1,)], counts, tile=16, res_arcmin=16.0,
                              progress=False)
    cfg = tmp_path / "r.toml"
    cfg.write_text(f'primary = "{primary}"\nip1_count = 20\nmetrics_batch = 8\n'
                   'samples = {"1" = 16, "2" = 0, "3" = 0}\nwgan = {batch_size = 8, metrics_every = 8}\n'
                   "[nets]\ntile = 16\nlatent = 8\ndcgan_base = 4\ndcgan_depth = 3\n"
                   "critic_base = 4\ncritic_depth = 3\n")
    recipe = Recipe(tmp_path / "recipe", RecipeConfig.from_toml(cfg), progress=False)
    ip1 = recipe.step1()
    x = zarr.open_array(f"{ip1}/train", mode="r")[:]
    assert x.shape == (20, 5, 16, 16) and np.isfinite(x).all()
    assert (tmp_path / "recipe" / "step1" / "generator.pt").is_file()
    assert len((tmp_path / "recipe" / "step1" / "metrics.jsonl").read_text().splitlines()) == 2
    # a run recorded before nets.upsample existed resumes (it used transposed convolutions)
    import json

    saved = tmp_path / "recipe" / "config.json"
    record = json.loads(saved.read_text())
    del record["nets"]["upsample"]
    saved.write_text(json.dumps(record))
    Recipe(tmp_path / "recipe", RecipeConfig.from_toml(cfg), progress=False)
    with pytest.raises(ValueError, match="another configuration"):
        cfg.write_text(cfg.read_text().replace("ip1_count = 20", "ip1_count = 30"))
        Recipe(tmp_path / "recipe", RecipeConfig.from_toml(cfg), progress=False)


def test_kappa_mixing_gives_the_reference_auto_and_cross_spectra():
    lmax = 60
    ell = np.arange(lmax + 1.0)
    ckk = 1.0 / (ell + 10) ** 2
    # network: the foreground is too weakly (and oppositely) correlated and too bright; reference: r = 0.6
    net = (ckk, -0.1 * ckk * 3, 9 * ckk)
    ref = (ckk, 0.6 * ckk * 2, 4 * ckk)
    alpha, beta = calibrate.kappa_mixing(net, ref, sigma_l=1e-3)
    xx = alpha**2 * net[0] + 2 * alpha * beta * net[1] + beta**2 * net[2]
    kx = alpha * net[0] + beta * net[1]
    np.testing.assert_allclose(xx[2:], ref[2][2:], rtol=1e-6)
    np.testing.assert_allclose(kx[2:], ref[1][2:], rtol=1e-6)


def test_kappa_mixing_fitted_on_maps_restores_r_on_a_new_realization():
    from mmdl.geometry.harmonics import car_alm
    from mmdl.pipeline.corrections import apply_kappa_mixing

    shape, wcs = fullsky_geometry(60.0)
    geom = MapGeometry.car(shape, wcs)
    lmax = 80
    ckk = np.r_[0.0, 0.0, np.full(lmax - 1, 1e-2)]  # white: every mode weighs the same, r is sharp

    def sky(seed, r, amp):  # (kappa, X) with correlation r and C^XX = amp^2 C^kk
        rng_alm = [curvedsky.rand_alm(ckk, lmax=lmax, seed=seed + k) for k in (0, 1000)]
        x = amp * (r * rng_alm[0] + np.sqrt(1 - r * r) * rng_alm[1])
        return [np.asarray(curvedsky.alm2map(a, enmap.zeros(shape, wcs))).astype(np.float32)
                for a in (rng_alm[0], x)]

    nets_ = [sky(s, -0.2, 3.0) for s in range(4)]
    refs = [sky(50 + s, 0.6, 2.0) for s in range(4)]
    spectra = [calibrate.pair_spectra([car_alm(k, geom.shape, geom.wcs, lmax) for k, _ in pairs],
                                      [car_alm(x, geom.shape, geom.wcs, lmax) for _, x in pairs])
               for pairs in (nets_, refs)]
    alpha, beta = calibrate.kappa_mixing(*spectra)
    k, x = sky(500, -0.2, 3.0)  # a new network realization
    kalm = car_alm(k, geom.shape, geom.wcs, lmax)
    fixed = apply_kappa_mixing(x, kalm, geom.shape, geom.wcs, alpha, beta, lmax)
    xalm = car_alm(fixed, geom.shape, geom.wcs, lmax)
    sl = slice(10, 70)
    cxx, ckx = curvedsky.alm2cl(xalm)[sl].sum(), curvedsky.alm2cl(kalm, xalm)[sl].sum()
    ckk_ = curvedsky.alm2cl(kalm)[sl].sum()
    assert ckx / np.sqrt(cxx * ckk_) == pytest.approx(0.6, abs=0.04)  # 3 sigma for 4800 modes
    assert cxx / ckk_ == pytest.approx(4.0, rel=0.06)


def test_pixel_table_maps_a_signed_distribution_onto_the_reference():
    from mmdl.pipeline.corrections import apply_pixel_table

    rng = np.random.default_rng(2)
    ref = -rng.exponential(2.0, 300_000) + 0.3 * rng.standard_normal(300_000)  # a tSZ-like decrement tail
    net = 0.2 * rng.standard_normal(300_000) - 0.05
    tin, tout = calibrate.pixel_table(net, ref)
    assert np.all(np.diff(tin) > 0) and np.all(np.diff(tout) >= 0)
    fresh = apply_pixel_table(0.2 * rng.standard_normal(300_000) - 0.05, tin, tout)
    for q in (0.001, 0.01, 0.1, 0.5, 0.9, 0.99):
        assert np.quantile(fresh, q) == pytest.approx(np.quantile(ref, q), abs=0.05 * np.std(ref))
    # beyond the table: scaled by the end ratio when the ends keep their sign, else held
    assert apply_pixel_table(np.array([2 * tin[0]]), tin, tout)[0] == pytest.approx(2 * tout[0], rel=1e-5)
    held = apply_pixel_table(np.array([-5.0, 5.0]), np.array([-1.0, 1.0]), np.array([1.0, 2.0]))
    np.testing.assert_allclose(held, [1.0, 10.0])


def _flat_fields(n, shape, seed, filt=None):
    """n isotropic Gaussian fields (ny, nx) with a power-law spectrum, optionally filtered by
    ``filt(ky, kx)`` (cycles per pixel) in Fourier space."""
    rng = np.random.default_rng(seed)
    ky = np.fft.fftfreq(shape[0])[:, None]
    kx = np.fft.rfftfreq(shape[1])[None, :]
    amp = np.hypot(ky, kx).clip(1e-3) ** -1.2
    if filt is not None:
        amp = amp * filt(ky, kx)
    return [np.fft.irfft2(np.fft.rfft2(rng.standard_normal(shape)) * amp, s=shape) for _ in range(n)]


def test_2d_transfer_function_fits_the_anisotropy_only_and_never_adds_grid_axis_power():
    shape = (128, 256)
    refs = _flat_fields(4, shape, 1)
    # an isotropic loss of small-scale power: the 1-D transfer function's job, not the 2-D one's
    iso = _flat_fields(4, shape, 2, lambda ky, kx: np.exp(-(np.hypot(ky, kx) / 0.15) ** 2))
    report = {}
    py, px = calibrate.fit_transfer_2d(iso, refs, report=report)
    ok_x, ok_y = np.abs(np.fft.fftfreq(256)) < 0.2, np.abs(np.fft.fftfreq(128)) < 0.2
    assert np.abs(np.log(px[ok_x])).max() < 0.2 and np.abs(np.log(py[ok_y])).max() < 0.2
    axis = report["tf2d"]["axis_power_ratio"]
    assert axis["corrected"] <= calibrate.AXIS_TOLERANCE * max(axis["network"], axis["reference"])
    # an anisotropic loss along x (the tiling's kind) is raised, within the gain bound (only in part:
    # where the loss fills whole |k| annuli it is the 1-D transfer function's to restore)
    aniso = _flat_fields(4, shape, 3, lambda ky, kx: 1.0 / (1.0 + 3.0 * (np.abs(kx) > 0.2)))
    py, px = calibrate.fit_transfer_2d(aniso, refs)
    hi, lo = np.abs(np.fft.fftfreq(256)) > 0.25, np.abs(np.fft.fftfreq(256)) < 0.15
    assert np.median(px[hi]) > 1.2 * np.median(px[lo])  # the lost direction is raised, within the bound
    assert px.max() <= calibrate.TF2D_BOUND and px.min() >= 1 / calibrate.TF2D_BOUND
    # a power-law field with stripes along one axis: the axis metric sees them, not the isotropic one
    striped = [m + 3.0 * np.random.default_rng(9).standard_normal(shape[1])[None, :] for m in refs]
    p = calibrate.two_d_power
    assert calibrate.fullsky_axis_ratio(p(refs), shape) == pytest.approx(1.0, abs=0.1)
    assert calibrate.fullsky_axis_ratio(p(striped), shape) > 2.0


def test_kappa_mixing_gains_are_bounded():
    lmax = 200
    ell = np.arange(lmax + 1.0)
    kk = 1e-7 / (1 + ell) ** 2
    net = (kk, 0.01 * np.sqrt(kk * 1e-2), np.full(lmax + 1, 1e-2))  # the network: weakly correlated, faint
    ref = (kk, 0.9 * np.sqrt(kk * 1.0), np.full(lmax + 1, 1.0))  # the reference: strong, bright
    alpha, beta = calibrate.kappa_mixing(net, ref, sigma_l=1e-3)
    assert beta[2:].max() > 4  # unbounded: the mixing would amplify the network 4x
    alpha, beta = calibrate.kappa_mixing(net, ref, sigma_l=1e-3, beta_bound=2.0)
    assert beta.max() <= 2.0 and beta.min() >= 0.0
    # X' = alpha kappa + beta X keeps the reference's cross spectrum; its auto falls short
    cross = alpha * net[0] + beta * net[1]
    auto = alpha**2 * net[0] + 2 * alpha * beta * net[1] + beta**2 * net[2]
    np.testing.assert_allclose(cross[2:], ref[1][2:], rtol=1e-6)
    assert np.all(auto[2:] < ref[2][2:])


def _source_geometry():
    """(shape, wcs, lmax, area(a, b)) of the clustered-source skies: full sky at 20', lmax 120; area
    gives the pixel solid angle [sr] of rows [a, b) as a column."""
    shape, wcs = fullsky_geometry(20.0)
    area_map = row_pixel_area(shape, wcs)[:, None]
    return shape, wcs, 120, lambda a, b: area_map[a:b]


_SOURCE_GEOMETRY = _source_geometry()


def _clustered_sources(seed, kappa_bias, excess, stripe=0.0):
    """A kappa map k (unit rms) and a source map [uK_CMB at 148 GHz] on ``_SOURCE_GEOMETRY``: sources
    lit per pixel with probability 0.3 x (pixel area / largest) x exp(kappa_bias k + excess g +
    stripe cos(2 pi column / 6)), g an independent unit-rms field (an isotropic sky on CAR but for the
    stripes, constant in dec); fluxes 0.2 (1 + Pareto(4)) mJy."""
    shape, wcs, lmax, area = _SOURCE_GEOMETRY
    ell = np.arange(lmax + 1.0)
    cl = np.r_[0.0, 0.0, 1.0 / (ell[2:] + 10.0) ** 2]

    def field(s):
        m = np.asarray(curvedsky.alm2map(curvedsky.rand_alm(cl, lmax=lmax, seed=s), enmap.zeros(shape, wcs)))
        return m / m.std()

    rng = np.random.default_rng(seed)
    k = field(seed)
    area_map = area(0, shape[0])
    stripes = np.cos(2 * np.pi * np.arange(shape[1]) / 6)[None, :]
    density = 0.3 * area_map / area_map.max() * np.exp(kappa_bias * k + excess * field(seed + 5000)
                                                       + stripe * stripes)
    lit = rng.uniform(size=shape) < np.minimum(density, 1.0)
    mjy = np.where(lit, 0.2 * (1 + rng.pareto(4.0, shape)), 0.0)
    return k.astype(np.float32), mjy_to_uk(mjy, 148, area_map).astype(np.float32)


def test_source_modulation_restores_the_contrast_spectrum_and_r_of_clustered_sources():
    """Reference: sources whose density follows exp(b kappa); network: the same kind of sources with
    an excess large-scale density field and no kappa correlation. The fitted modulation, applied
    to the network skies, gives their contrast the reference's auto spectrum and correlation
    with kappa (on average over the skies it was fitted to: a fit cannot know one sky's own large-scale
    fluctuation), and leaves the zero pixels and signs alone."""
    from mmdl.geometry.harmonics import car_alm
    from mmdl.pipeline.corrections import apply_source_modulation, source_contrast_alm

    shape, wcs, lmax, area = _SOURCE_GEOMETRY
    sky = _clustered_sources

    def stats(k, s):
        kalm, dalm = car_alm(k, shape, wcs, lmax), source_contrast_alm(s, shape, wcs, lmax, area, 1e9)
        sl = slice(10, 100)
        ckk, cdd, ckd = (curvedsky.alm2cl(a, b)[sl].sum()
                         for a, b in ((kalm, kalm), (dalm, dalm), (kalm, dalm)))
        return cdd, ckd / np.sqrt(ckk * cdd)

    nets_ = [sky(s, 0.0, 0.5) for s in range(3)]
    refs = [sky(100 + s, 0.25, 0.0) for s in range(3)]
    k_net = [car_alm(k, shape, wcs, lmax) for k, _ in nets_]
    k_ref = [car_alm(k, shape, wcs, lmax) for k, _ in refs]
    report = {}
    # 8 passes: the network lights 10 % more pixels than the reference, and the tables turn the
    # faintest off (the reference has no flux below its faintest source), which the first-order fit
    # of each pass does not foresee (r 0.61 after 4 passes, 0.65 after 8; 0.73 wanted)
    mod = calibrate.fit_source_modulation([s for _, s in nets_], [s for _, s in refs], k_net, k_ref, shape,
                                          wcs, lmax, area, 1e9, sigma_l=2.0, ell_max=2 * lmax, passes=8,
                                          guard=True, report=report)
    fixed = [apply_source_modulation(s, car_alm(k, shape, wcs, lmax), shape, wcs, mod, lmax, area, 1e9)
             for k, s in nets_]

    def mean_stats(pairs):
        return np.mean([stats(k, s) for k, s in pairs], axis=0)

    ref_cdd, ref_r = mean_stats(refs)
    net_cdd, net_r = mean_stats(nets_)
    cdd, r = mean_stats([(k, f) for (k, _), f in zip(nets_, fixed, strict=True)])
    assert net_cdd > 2.5 * ref_cdd and abs(net_r - ref_r) > 0.5  # the network misses both
    assert cdd == pytest.approx(ref_cdd, rel=0.2)
    assert r == pytest.approx(ref_r, abs=0.08)
    k, s = sky(7, 0.0, 0.5)  # a new network realization: zeros and signs kept
    fixed = apply_source_modulation(s, car_alm(k, shape, wcs, lmax), shape, wcs, mod, lmax, area, 1e9)
    assert fixed.min() >= 0 and np.all(s[fixed > 0] > 0)  # no new sources (a table may drop faint ones)
    assert mod is not None and report["modulation"]["kept"]  # on an isotropic sky the guard keeps it
    assert mod.alpha.shape == mod.beta.shape == (8, lmax + 1)
    assert report["modulation"]["beta_bound"] == [0.0, calibrate.MIX_BETA_BOUND]
    assert 0 <= np.min(mod.beta) and np.max(mod.beta) <= calibrate.MIX_BETA_BOUND


def test_a_guarded_modulation_that_adds_grid_axis_power_is_shrunk_until_it_passes():
    """Network sources in stripes (a density factor constant in dec, period 6 px) and less clustered
    than the reference: the full modulation amplifies their contrast, stripes included, beyond the
    guard's grid-axis limit (the patch statistic R). The guard keeps a shrunk modulation, which
    applied by the pipeline leaves at most the limit and still moves the contrast toward the
    reference's."""
    from mmdl.geometry.harmonics import car_alm
    from mmdl.pipeline.corrections import apply_source_modulation, source_contrast_alm

    shape, wcs, lmax, area = _SOURCE_GEOMETRY

    def sky(seed, kappa_bias, excess, stripe):
        k, sources = _clustered_sources(seed, kappa_bias, excess, stripe)
        return car_alm(k, shape, wcs, lmax), sources

    nets_ = [sky(s, 0.0, 0.1, 0.6) for s in range(3)]
    refs = [sky(100 + s, 0.4, 0.4, 0.0) for s in range(3)]

    def fit(guard):
        report = {}
        mod = calibrate.fit_source_modulation([s for _, s in nets_], [s for _, s in refs],
                                              [k for k, _ in nets_], [k for k, _ in refs], shape, wcs, lmax,
                                              area, 1e9, sigma_l=2.0, ell_max=2 * lmax, passes=4, guard=guard,
                                              report=report)
        return mod, report["modulation"], report["power_over_reference"]

    def applied(mod):
        return [apply_source_modulation(s, k, shape, wcs, mod, lmax, area, 1e9) for k, s in nets_]

    def axis(maps):
        return calibrate.patch_axis_ratio(maps, wcs)

    def contrast_power(maps):
        return np.mean([curvedsky.alm2cl(source_contrast_alm(m, shape, wcs, lmax, area, 1e9))[10:100].sum()
                        for m in maps])

    full, _, _ = fit(guard=False)
    shrunk, report, power = fit(guard=True)
    limit = report["axis_limit"]
    assert limit == pytest.approx(calibrate.AXIS_TOLERANCE * max(axis([s for _, s in refs]),
                                                                  axis([s for _, s in nets_])))
    assert axis(applied(full)) > limit  # the full modulation fails the guard
    assert shrunk is not None and 0 < report["scale"] < 1
    assert axis(applied(shrunk)) <= limit
    # the report's power is that of the shrunk modulation's maps, as the pipeline makes them
    ell = np.arange(lmax + 1)

    def band_power(maps):
        cl = np.mean([curvedsky.alm2cl(car_alm(m, shape, wcs, lmax)) for m in maps], axis=0)
        edges = itertools.pairwise(power["ell_edges"])
        return np.array([np.sum((2 * ell[a:b] + 1) * cl[a:b]) for a, b in edges])

    np.testing.assert_allclose(power["ratio"], band_power(applied(shrunk)) / band_power([s for _, s in refs]),
                               rtol=1e-3)
    np.testing.assert_allclose(shrunk.alpha, report["scale"] * full.alpha, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(shrunk.beta - 1, report["scale"] * (full.beta - 1), rtol=1e-5, atol=1e-7)
    net, ref = contrast_power([s for _, s in nets_]), contrast_power([s for _, s in refs])
    assert net < contrast_power(applied(shrunk)) < contrast_power(applied(full)) <= 1.2 * ref
