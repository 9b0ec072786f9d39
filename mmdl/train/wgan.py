"""The WGAN-GP trainer of the three networks (paper sections 3.1-3.4 and its training appendix).

- critic loss: -E[D(real)] + E[D(fake)] + lambda E[(|grad D(x_hat)|_2 - 1)^2], x_hat = eps real +
  (1 - eps) fake, eps ~ U(0, 1) per sample, lambda = 10;
- generator loss: -E[D(fake)] + gamma mean_{sample, channel} |Var_xy(real) - Var_xy(fake)| (the
  paper's variance penalty; gamma = 100 for PIXGAN and VAEGAN, 0 for the DCWGAN-GP);
- optionally (not in the paper; ``spectrum_penalty``, default 0) + w ``spectrum_loss``: the batch's
  binned power spectra and cross-correlations with kappa, fake against real;
- optionally (not in the paper; ``physical_spectrum_penalty``, default 0) + w ``spectrum_loss`` of
  the batches in physical units (``PhysicalUnits``): the log transform of the source and tSZ channels
  hides their power in bright pixels, which the network-unit loss barely weighs;
- optionally (not in the paper; ``pdf_penalty``, default 0) + w ``pdf_loss``: the per-channel 1-D
  Wasserstein distance of the batch's pixel values, fake against real (sparsity and tails);
- one critic step per batch, a generator step every ``n_critic`` = 5 batches (reusing that batch);
  Adam lr 1e-4, betas (0.5, 0.9), batch 32, random flips.

What the critic sees, per ``kind``: 'dcgan' (unconditional) real patches vs G(z); 'pixgan'
(conditional) [kappa, 4 foregrounds] with the real kappa shared; 'vaegan' (unconditional) targets vs
G(inputs), batches of 10 channels [input 5, target 5].

Everything random is drawn from generators whose state is checkpointed with the batch counter,
so a resumed run is the run straight through (to the last bit on the same machine and threads).
"""

from __future__ import annotations

import itertools
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

KINDS = ("dcgan", "pixgan", "vaegan")


@dataclass
class WGANConfig:
    lr: float = 1e-4
    betas: tuple = (0.5, 0.9)
    batch_size: int = 32
    n_critic: int = 5
    gp_lambda: float = 10.0
    variance_penalty: float = 0.0  # gamma
    spectrum_penalty: float = 0.0  # w of spectrum_loss; 0 = the paper's generator loss
    physical_spectrum_penalty: float = 0.0  # w of spectrum_loss in physical units (needs ``units``)
    physical_r_weight: float = 1.0  # spectrum_loss(r_weight=...) of the physical-unit term
    physical_channel_weights: tuple | None = None  # spectrum_loss(channel_weights=...) of that term
    pdf_penalty: float = 0.0  # w of pdf_loss; 0 = the paper's generator loss
    pdf_within_tile: bool = False  # pdf_loss(within_tile=...): tile means removed before comparing
    flips: bool = True
    seed: int = 0
    checkpoint_every: int = 100_000  # samples
    metrics_every: int = 100_000  # samples
    halve_lr_on_degradation: float | None = None  # e.g. 1.5: metric > 1.5 x best -> back to best, lr / 2
    device: str | None = None


def gradient_penalty(critic: nn.Module, real: torch.Tensor, fake: torch.Tensor, eps: torch.Tensor
                     ) -> torch.Tensor:
    """E[(|grad_x D(x_hat)|_2 - 1)^2] with x_hat = eps real + (1 - eps) fake; eps (N, 1, 1, 1)."""
    x_hat = (eps * real + (1 - eps) * fake).requires_grad_(True)
    (grad,) = torch.autograd.grad(critic(x_hat).sum(), x_hat, create_graph=True)
    return ((grad.flatten(1).norm(dim=1) - 1) ** 2).mean()


def variance_loss(real: torch.Tensor, fake: torch.Tensor) -> torch.Tensor:
    """Mean over samples and channels of |Var_xy(real) - Var_xy(fake)|."""
    return (real.var(dim=(2, 3)) - fake.var(dim=(2, 3))).abs().mean()


def spectrum_bins(tile: int, nbins: int = 8, axis_width: int | None = 1) -> torch.Tensor:
    """(B, tile, tile) float masks of logarithmic |k| bins from 1 to tile/2 (FFT grid units).

    With ``axis_width`` each annulus is split into its modes on the grid axes (|kx| or |ky| <=
    axis_width) and the rest, so that the loss sees stripes and tile-grid patterns, which an
    isotropic sky does not have (``mmdl.stats.grid_axis_power``); empty masks are dropped.
    """
    k = torch.fft.fftfreq(tile) * tile
    kr = torch.hypot(k[:, None], k[None, :])
    edges = torch.logspace(0, np.log10(tile / 2), nbins + 1)
    edges[-1] += 1e-6
    rings = [(kr >= lo) & (kr < hi) for lo, hi in itertools.pairwise(edges)]
    if axis_width is not None:
        on = (k[:, None].abs() <= axis_width) | (k[None, :].abs() <= axis_width)
        rings = [m for r in rings for m in (r & on, r & ~on)]
    return torch.stack([m.float() for m in rings if m.any()])


def channel_weight_tensor(weights, channels: int) -> torch.Tensor:
    """``weights`` as a (channels,) float tensor, checked: that many numbers >= 0, not all 0."""
    w = torch.as_tensor(weights, dtype=torch.float32)
    if w.shape != (channels,) or bool((w < 0).any()) or not bool((w > 0).any()):
        raise ValueError(f"channel_weights must be {channels} numbers >= 0, not all 0; got {list(weights)}")
    return w


def spectrum_loss(real: torch.Tensor, fake: torch.Tensor, bins: torch.Tensor, r_weight: float = 1.0,
                  channel_weights=None) -> torch.Tensor:
    """Distance of the batch-mean spectra of (N, C, T, T) fake and real batches, channel 0 = kappa.

    Mean over channels and ``bins`` (``spectrum_bins``) of |ln P_fake - ln P_real|, plus ``r_weight``
    times, over channels 1.., the mean |r_fake - r_real| of the cross-correlation coefficient with
    channel 0 per bin. ``channel_weights`` (C numbers >= 0, default all 1) makes both means weighted
    ones over the channels (the r part over channels 1..); a channel of weight 0 does not count.
    Dimensionless; 0 for batches with equal spectra.
    """
    def binned(x):
        f = torch.fft.fft2(x - x.mean(dim=(-2, -1), keepdim=True))
        auto = torch.einsum("nctk,btk->cb", f.abs() ** 2, bins)
        cross = torch.einsum("nctk,btk->cb", (f[:, 1:] * f[:, :1].conj()).real, bins)
        return auto, cross

    def mean(d, w):  # (c, b) -> weighted mean over channels of the bins' mean
        return d.mean() if w is None else (d.mean(dim=1) * w).sum() / w.sum()

    w = None if channel_weights is None else channel_weight_tensor(channel_weights, real.shape[1]).to(real)
    tiny = 1e-12
    ar, cr = binned(real)
    af, cf = binned(fake)
    dlnp = mean((torch.log(af + tiny) - torch.log(ar + tiny)).abs(), w)
    if real.shape[1] == 1 or not r_weight or (w is not None and not bool((w[1:] > 0).any())):
        return dlnp
    rr = cr / torch.sqrt(ar[1:] * ar[:1] + tiny)
    rf = cf / torch.sqrt(af[1:] * af[:1] + tiny)
    return dlnp + r_weight * mean((rf - rr).abs(), None if w is None else w[1:])


@dataclass(frozen=True)
class PhysicalUnits:
    """Network units -> physical map units of (N, C, T, T) batches, differentiable: the inverse of
    :func:`mmdl.sky.normalization.normalize` per channel, v = z sigma + mu, then sign(v) s expm1(|v|)
    where the channel has a log scale s. ``sign`` +1 (-1) keeps a channel >= 0 (<= 0), as the
    pipeline does (sources >= 0, the 148 GHz tSZ <= 0); 0 leaves it free. Tuples, one entry per channel.
    """

    mean: tuple
    std: tuple
    log_scale: tuple  # 0 = no log transform
    sign: tuple

    @classmethod
    def from_table(cls, table, channels, signs) -> PhysicalUnits:
        """From a normalisation table {name: NormParams} and {name: +1 / -1} (others free)."""
        p = [table[c] for c in channels]
        return cls(tuple(q.mean for q in p), tuple(q.std for q in p), tuple(q.log_scale or 0.0 for q in p),
                   tuple(signs.get(c, 0) for c in channels))

    def __call__(self, z: torch.Tensor) -> torch.Tensor:
        def col(values):
            return torch.tensor(values, dtype=z.dtype, device=z.device)[None, :, None, None]

        v = z * col(self.std) + col(self.mean)
        s = col(self.log_scale)
        logged = torch.sign(v) * s * torch.expm1(v.abs().clamp(max=30.0))
        v = torch.where(s > 0, logged, v)
        sign = col(self.sign)
        return torch.where(sign > 0, v.clamp(min=0), torch.where(sign < 0, v.clamp(max=0), v))


def pdf_loss(real: torch.Tensor, fake: torch.Tensor, floor: bool = True, within_tile: bool = False
             ) -> torch.Tensor:
    """Mean over channels of the 1-D Wasserstein distance W1 of the pixel values of (N, C, T, T)
    fake and real batches (normalised units): mean |sort(fake) - sort(real)| per channel.

    The one-point distribution of the whole batch, so a diffuse field where the real maps are sparse
    (a point mass at the zero-flux value and a bright tail) costs what it should. With ``floor``,
    fake values below the real batch's minimum of their channel count as that minimum: a source
    map's real minimum is its zero flux, and the pipeline clips negative fluxes to zero. With
    ``within_tile``, each tile's mean is removed (after the floor) before the comparison: the
    between-tile scatter, the largest scales, is left to the critic and the spectrum loss, and a
    generator cannot match the batch's distribution by moving whole tiles.
    Differentiable through ``torch.sort``; 0 for batches with equal pixel distributions, |c| for a
    shift by c (c > 0 with ``floor``; 0 with ``within_tile``).
    """
    if real.shape != fake.shape:
        raise ValueError(f"pdf_loss needs batches of one shape; got {tuple(real.shape)} and "
                         f"{tuple(fake.shape)}")
    if floor:
        fake = torch.maximum(fake, real.detach().amin(dim=(0, 2, 3), keepdim=True))
    if within_tile:
        real = real - real.mean(dim=(2, 3), keepdim=True)
        fake = fake - fake.mean(dim=(2, 3), keepdim=True)
    r = real.transpose(0, 1).flatten(1).sort(dim=1).values
    f = fake.transpose(0, 1).flatten(1).sort(dim=1).values
    return (f - r).abs().mean()


def flip_batch(x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Flip each sample vertically / horizontally with probability 1/2 (all channels together)."""
    v, h = torch.rand(2, x.shape[0], generator=gen) < 0.5
    x = x.clone()
    x[v] = x[v].flip(-2)
    x[h] = x[h].flip(-1)
    return x


class BatchOrder:
    """Batch k of a shuffled pass over n items: epoch e = k B // n uses randperm(n) seeded (seed, e)."""

    def __init__(self, n: int, batch_size: int, seed: int):
        if n < batch_size:
            raise ValueError(f"{n} training samples, fewer than one batch of {batch_size}")
        self.n, self.batch_size, self.seed = n, batch_size, seed
        self.per_epoch = n // batch_size
        self._perm = (None, None)

    def indices(self, k: int) -> np.ndarray:
        epoch, i = divmod(k, self.per_epoch)
        if self._perm[0] != epoch:
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, epoch]))
            self._perm = (epoch, rng.permutation(self.n))
        return np.sort(self._perm[1][i * self.batch_size:(i + 1) * self.batch_size])


class Trainer:
    """Trains ``generator`` against ``critic`` on ``data`` (an array-like (N, C, T, T) in normalised
    units, read by index: numpy, zarr, or anything with ``__getitem__`` on sorted index arrays)."""

    def __init__(self, kind: str, generator: nn.Module, critic: nn.Module, data,
                 config: WGANConfig | None = None, workdir=None, metrics=None,
                 units: PhysicalUnits | None = None):
        if kind not in KINDS:
            raise ValueError(f"unknown network kind {kind!r}; valid: {', '.join(KINDS)}")
        self.kind, self.cfg = kind, config or WGANConfig()
        if self.cfg.physical_spectrum_penalty and units is None:
            raise ValueError("physical_spectrum_penalty needs the normalisation: pass units=PhysicalUnits")
        if self.cfg.physical_channel_weights is not None and units is not None:
            channel_weight_tensor(self.cfg.physical_channel_weights, len(units.mean))  # fail before training
        self.units = units
        self.device = torch.device(self.cfg.device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.G, self.D = generator.to(self.device), critic.to(self.device)
        self.data = data
        self.order = BatchOrder(len(data), self.cfg.batch_size, self.cfg.seed)
        self.opt_g = torch.optim.Adam(self.G.parameters(), lr=self.cfg.lr, betas=tuple(self.cfg.betas))
        self.opt_d = torch.optim.Adam(self.D.parameters(), lr=self.cfg.lr, betas=tuple(self.cfg.betas))
        self.gen = torch.Generator().manual_seed(self.cfg.seed)  # latents, eps, flips
        self.batch = 0  # batches done
        self.lr = self.cfg.lr
        self.best = (np.inf, None)  # (metric, checkpoint path)
        self.workdir = Path(workdir) if workdir else None
        self.metrics = metrics  # callable(trainer) -> dict with a "distance" entry, or None
        self.bins = None  # spectrum_bins of the tile size, made at the first generator step that needs them
        if self.workdir:
            self.workdir.mkdir(parents=True, exist_ok=True)

    @property
    def samples(self) -> int:
        return self.batch * self.cfg.batch_size

    # -- one batch
    def _real_fake(self, x: torch.Tensor):
        if self.kind == "dcgan":
            z = self.G.sample_latent(x.shape[0], self.gen).to(self.device)
            return x, self.G(z)
        if self.kind == "pixgan":
            k = x[:, :1]
            return x, torch.cat([k, self.G(k)], dim=1)
        return x[:, 5:], self.G(x[:, :5])

    def load_batch(self, k: int) -> torch.Tensor:
        x = torch.from_numpy(np.asarray(self.data[self.order.indices(k)], np.float32))
        if self.cfg.flips:
            x = flip_batch(x, self.gen)
        return x.to(self.device)

    def critic_loss(self, real, fake):
        eps = torch.rand(real.shape[0], 1, 1, 1, generator=self.gen).to(self.device)
        wasserstein = self.D(fake).mean() - self.D(real).mean()
        gp = gradient_penalty(self.D, real, fake, eps)
        return wasserstein + self.cfg.gp_lambda * gp, wasserstein, gp

    def step(self) -> dict:
        """Train on the next batch: a critic step, and a generator step every n_critic batches."""
        x = self.load_batch(self.batch)
        self.G.train()
        self.D.train()
        real, fake = self._real_fake(x)
        loss_d, w, gp = self.critic_loss(real, fake.detach())
        self.opt_d.zero_grad(set_to_none=True)
        loss_d.backward()
        self.opt_d.step()
        out = {"critic": loss_d.item(), "wasserstein": -w.item(), "gp": gp.item()}
        if self.batch % self.cfg.n_critic == 0:
            adv = -self.D(fake).mean()
            if self.cfg.variance_penalty:
                var = variance_loss(real, fake)
            else:
                var = torch.zeros((), device=self.device)
            loss_g = adv + self.cfg.variance_penalty * var
            if (self.cfg.spectrum_penalty or self.cfg.physical_spectrum_penalty) and self.bins is None:
                self.bins = spectrum_bins(real.shape[-1]).to(self.device)
            if self.cfg.spectrum_penalty:
                spec = spectrum_loss(real, fake, self.bins)
                loss_g = loss_g + self.cfg.spectrum_penalty * spec
                out["spectrum"] = spec.item()
            if self.cfg.physical_spectrum_penalty:
                phys = spectrum_loss(self.units(real), self.units(fake), self.bins,
                                     r_weight=self.cfg.physical_r_weight,
                                     channel_weights=self.cfg.physical_channel_weights)
                loss_g = loss_g + self.cfg.physical_spectrum_penalty * phys
                out["spectrum_physical"] = phys.item()
            if self.cfg.pdf_penalty:
                pdf = pdf_loss(real, fake, within_tile=self.cfg.pdf_within_tile)
                loss_g = loss_g + self.cfg.pdf_penalty * pdf
                out["pdf_w1"] = pdf.item()
            self.opt_g.zero_grad(set_to_none=True)
            loss_g.backward()
            self.opt_g.step()
            out.update(generator=loss_g.item(), variance=var.item())
        self.batch += 1
        return out

    # -- checkpoints
    def state(self) -> dict:
        return {"kind": self.kind, "generator": self.G.state_dict(), "critic": self.D.state_dict(),
                "opt_g": self.opt_g.state_dict(), "opt_d": self.opt_d.state_dict(),
                "rng": self.gen.get_state(), "batch": self.batch, "lr": self.lr,
                "best": [float(self.best[0]), self.best[1]],
                "config": json.dumps(asdict(self.cfg), default=list)}

    def save(self, path) -> Path:
        path = Path(path)
        tmp = path.with_suffix(".tmp")
        torch.save(self.state(), tmp)
        tmp.replace(path)
        return path

    def load(self, path) -> None:
        s = torch.load(path, map_location=self.device, weights_only=True)
        if s["kind"] != self.kind:
            raise ValueError(f"{path} is a {s['kind']} checkpoint, not {self.kind}")
        self.G.load_state_dict(s["generator"])
        self.D.load_state_dict(s["critic"])
        self.opt_g.load_state_dict(s["opt_g"])
        self.opt_d.load_state_dict(s["opt_d"])
        self.gen.set_state(s["rng"])
        self.batch, self.lr = int(s["batch"]), float(s["lr"])
        self.best = (float(s["best"][0]), s["best"][1])
        self._set_lr(self.lr)

    def _set_lr(self, lr: float) -> None:
        self.lr = lr
        for opt in (self.opt_g, self.opt_d):
            for group in opt.param_groups:
                group["lr"] = lr

    def latest(self) -> Path | None:
        if not self.workdir:
            return None
        path = self.workdir / "checkpoint.pt"
        return path if path.is_file() else None

    # -- the loop
    def fit(self, n_samples: int, progress: bool = True, log=None) -> list[dict]:
        """Train until ``n_samples`` samples have been seen (resuming from ``workdir/checkpoint.pt``),
        checkpointing and computing metrics every ``checkpoint_every`` / ``metrics_every`` samples.
        Metrics and events go to ``workdir/metrics.jsonl`` (and are returned)."""
        if self.latest():
            self.load(self.latest())
        total = -(-int(n_samples) // self.cfg.batch_size)
        records, running, t0 = [], {}, time.perf_counter()
        bar = None
        if progress:
            bar = tqdm(total=total, initial=self.batch, desc=f"train {self.kind}", unit="batch")
        B = self.cfg.batch_size
        while self.batch < total:
            for k, v in self.step().items():
                running.setdefault(k, []).append(v)
            if bar:
                bar.update(1)
            if self.samples % self.cfg.metrics_every < B or self.batch == total:
                rec = {"kind": self.kind, "samples": self.samples, "batches": self.batch, "lr": self.lr,
                       "seconds": round(time.perf_counter() - t0, 2),
                       **{k: float(np.mean(v)) for k, v in running.items()}}
                running = {}
                if self.metrics:
                    self.G.eval()
                    with torch.no_grad():
                        rec.update(self.metrics(self))
                    rec.update(self._maybe_restart(rec))
                records.append(rec)
                self._log(rec, log)
            if self.workdir and (self.samples % self.cfg.checkpoint_every < B or self.batch == total):
                self.save(self.workdir / "checkpoint.pt")
        if bar:
            bar.close()
        return records

    def _maybe_restart(self, rec: dict) -> dict:
        """Keep the best checkpoint by ``distance``; with ``halve_lr_on_degradation`` go back to it at
        half the learning rate when the distance grows beyond that factor of the best."""
        d = rec.get("distance")
        if d is None or not self.workdir:
            return {}
        if d < self.best[0]:
            self.best = (d, str(self.workdir / "best.pt"))
            self.save(self.workdir / "best.pt")
            return {"best": True}
        f = self.cfg.halve_lr_on_degradation
        if f and d > f * self.best[0] and self.best[1]:
            batch = self.batch
            self.load(self.best[1])
            self._set_lr(self.lr / 2)
            return {"event": f"restart from best (batch {self.batch}, distance {self.best[0]:.3g}) "
                             f"at batch {batch} with lr {self.lr:g}"}
        return {}

    def _log(self, rec: dict, log) -> None:
        if self.workdir:
            with open(self.workdir / "metrics.jsonl", "a") as fh:
                fh.write(json.dumps(rec) + "\n")
        if log:
            log(rec)
