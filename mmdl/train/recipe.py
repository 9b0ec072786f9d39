"""The three-step training recipe of the paper, each step resumable, products in Zarr.

1. DCWGAN-GP on the primary patches -> Intermediate Product 1 (IP1): independent [kappa, 4 fg]
   patches (800,000 at paper scale). ``step1 = "fresh"`` replaces this by fresh primary patches of a
   training sky that can be drawn again at will (the mock sky): an explicit option, recorded.
2. PIXGAN (kappa -> 4 foregrounds, conditional critic) on IP1 -> Intermediate Product 2 (IP2):
   PIXGAN applied to non-overlapping patches of the equatorial band of full-sky *Gaussian* kappa
   maps (200,000 at paper scale).
3. VAEGAN on [IP2, primary] pairs (drawn independently, as in the reference code) with the tSZ
   curriculum: first the primary patches in the bottom 80 % of total tSZ variance, then all.

A recipe directory holds ``config.json``, one sub-directory per step (checkpoints, metrics.jsonl,
the step's networks when done) and the intermediate products ``ip1.zarr`` and ``ip2.zarr``
(physical units, like the patch datasets). Networks are written with :mod:`mmdl.nets.checkpoint`.
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import torch
import zarr

from mmdl.nets.blocks import UPSAMPLING
from mmdl.nets.checkpoint import load, save
from mmdl.nets.kinds import build
from mmdl.pipeline.kappa import gaussian_kappa
from mmdl.pipeline.model import save_model_dir
from mmdl.products import NETWORK_CHANNELS, SOURCE_MAPS
from mmdl.sky import normalize, unnormalize
from mmdl.train.metrics import compare
from mmdl.train.patches import band_geometry, dataset_normalization, write_normalization
from mmdl.train.wgan import PhysicalUnits, Trainer, WGANConfig

# the sign each channel keeps in physical units at the networks' 148 GHz (for PhysicalUnits):
# point sources are fluxes (>= 0), the tSZ a decrement (Compton-y >= 0)
PHYSICAL_SIGNS = {"tsz": -1, **dict.fromkeys(SOURCE_MAPS, 1)}


@dataclass
class NetSizes:
    tile: int = 128
    latent: int = 256
    dcgan_base: int = 64
    dcgan_depth: int = 5
    critic_base: int = 64
    critic_depth: int = 5
    unet_base: int = 64
    unet_depth: int = 7
    unet_max_width: int = 512
    vaegan_base: int = 64
    vaegan_depth: int = 5
    upsample: str = "transpose"  # the generators' Up blocks (mmdl.nets.blocks.UPSAMPLING)


@dataclass
class RecipeConfig:
    """Paper scale by default; ``from_toml`` reads a file with the same keys (sections ``nets``,
    ``wgan``)."""

    primary: str = "patches.zarr"
    step1: str = "dcgan"  # or "fresh": IP1 = the patches of ``fresh_patches`` (mock sky only)
    fresh_patches: str | None = None
    samples: dict = field(default_factory=lambda: {"1": 3_000_000, "2": 1_000_000, "3": 1_000_000})
    ip1_count: int = 800_000
    ip2_count: int = 200_000
    gaussian_res_arcmin: float = 0.5
    gaussian_lmax: int = 10000
    curriculum_fraction: float = 0.8
    curriculum_split: float = 0.5  # share of step-3 samples spent on the bottom fraction
    variance_penalty: dict = field(default_factory=lambda: {"1": 0.0, "2": 100.0, "3": 100.0})
    metrics_batch: int = 256
    seed: int = 0
    nets: NetSizes = field(default_factory=NetSizes)
    wgan: dict = field(default_factory=dict)  # overrides of WGANConfig fields

    @classmethod
    def from_toml(cls, path) -> RecipeConfig:
        raw = tomllib.loads(Path(path).read_text())
        known = set(cls.__dataclass_fields__)
        unknown = set(raw) - known
        if unknown:
            raise ValueError(f"{path}: unknown recipe keys {sorted(unknown)}; valid: {sorted(known)}")
        nets = NetSizes(**raw.pop("nets", {}))
        cfg = cls(**raw, nets=nets)
        if cfg.nets.upsample not in UPSAMPLING:
            raise ValueError(f"{path}: nets.upsample must be one of {', '.join(UPSAMPLING)}; "
                             f"got {cfg.nets.upsample!r}")
        if cfg.step1 not in ("dcgan", "fresh"):
            raise ValueError(f"{path}: step1 must be 'dcgan' or 'fresh'; got {cfg.step1!r}")
        if cfg.step1 == "fresh" and not cfg.fresh_patches:
            raise ValueError(f"{path}: step1 = 'fresh' needs fresh_patches (a patch dataset of new draws)")
        return cfg

    def record(self) -> dict:
        return asdict(self)


def _with_defaults(record: dict) -> dict:
    """A saved recipe record with the keys added since it was written at their defaults (a run
    started before ``nets.upsample`` existed used transposed convolutions)."""
    record.get("nets", {}).setdefault("upsample", "transpose")
    return record


def network_builders(sizes: NetSizes) -> dict:
    """{kind: a function building a new network of that kind at ``sizes``}."""
    t = sizes.tile
    configs = {
        "dcgan": {"latent": sizes.latent, "base": sizes.dcgan_base, "depth": sizes.dcgan_depth, "tile": t,
                  "upsample": sizes.upsample},
        "pixgan": {"base": sizes.unet_base, "depth": sizes.unet_depth, "max_width": sizes.unet_max_width,
                   "tile": t, "upsample": sizes.upsample},
        "vaegan": {"base": sizes.vaegan_base, "depth": sizes.vaegan_depth, "tile": t,
                   "upsample": sizes.upsample},
        "critic": {"in_channels": len(NETWORK_CHANNELS), "base": sizes.critic_base,
                   "depth": sizes.critic_depth, "tile": t},
    }
    return {kind: partial(build, kind, **config) for kind, config in configs.items()}


def normalized(x: np.ndarray, table) -> np.ndarray:
    """Physical patches (N, 5, T, T) -> network units, per channel."""
    z = np.stack([normalize(x[:, c], n, table) for c, n in enumerate(NETWORK_CHANNELS)], axis=1)
    return z.astype(np.float32)


def physical(z: np.ndarray, table) -> np.ndarray:
    x = np.stack([unnormalize(z[:, c], n, table) for c, n in enumerate(NETWORK_CHANNELS)], axis=1)
    return x.astype(np.float32)


def tsz_curriculum(patches: np.ndarray, fraction: float) -> np.ndarray:
    """Indices of the patches in the bottom ``fraction`` of total tSZ variance (channel 2)."""
    var = np.asarray(patches[:, 2], np.float64).var(axis=(1, 2))
    keep = round(fraction * len(var))
    return np.sort(np.argsort(var, kind="stable")[:keep])


class Joined:
    """Pairs [inputs[i], targets[p(i)]] (10 channels) with a fixed random permutation p: input and
    target drawn independently, as the reference's shuffled DataSetJoiner."""

    def __init__(self, inputs: np.ndarray, targets: np.ndarray, seed: int):
        self.inputs, self.targets = inputs, targets
        rng = np.random.default_rng(np.random.SeedSequence([seed, 3]))
        self.perm = rng.integers(0, len(targets), len(inputs))

    def __len__(self) -> int:
        return len(self.inputs)

    def __getitem__(self, idx):
        return np.concatenate([self.inputs[idx], self.targets[self.perm[idx]]], axis=1)


def gaussian_kappa_patches(n: int, tile: int, res_arcmin: float, lmax: int, seed: int,
                           dec_max_deg: float = 10.0) -> np.ndarray:
    """n non-overlapping (N, T, T) kappa patches from the |dec| < dec_max band of full-sky Gaussian
    kappa maps (C_L^kk, band-limited at lmax), as many maps as needed (seeds ``seed``, ``seed + 1``...)."""
    shape, wcs = band_geometry(res_arcmin, dec_max_deg)
    ny, nx = shape[0] // tile, shape[1] // tile
    out, m = [], 0
    while sum(len(o) for o in out) < n:
        band = gaussian_kappa(int(seed) + m, shape, wcs, lmax)  # synthesised on the band rows only
        m += 1
        tiles = band[: ny * tile, : nx * tile].reshape(ny, tile, nx, tile).transpose(0, 2, 1, 3)
        tiles = tiles.reshape(-1, tile, tile)
        out.append(tiles)
    return np.concatenate(out)[:n]


def _store(path: Path, x: np.ndarray, attrs: dict) -> None:
    tmp = path.with_name(path.name + ".partial")
    g = zarr.open_group(str(tmp), mode="w")
    a = g.create_array("train", shape=x.shape, chunks=(min(len(x), 64),) + x.shape[1:], dtype="float32")
    a[:] = x
    g.attrs.update(attrs)
    tmp.rename(path)


def _load(path) -> np.ndarray:
    return np.asarray(zarr.open_array(f"{path}/train", mode="r")[:])


class Recipe:
    """The three steps in a directory; ``run(step)`` with step in 1, 2, 3 or 'all'."""

    def __init__(self, directory, config: RecipeConfig, progress: bool = True):
        self.dir, self.cfg, self.progress = Path(directory), config, progress
        self.dir.mkdir(parents=True, exist_ok=True)
        saved = self.dir / "config.json"
        rec = json.loads(json.dumps(config.record()))
        if saved.is_file() and _with_defaults(json.loads(saved.read_text())) != rec:
            raise ValueError(f"{self.dir} was started with another configuration ({saved}); "
                             f"use a new directory")
        saved.write_text(json.dumps(rec, indent=1))
        self.norm = dataset_normalization(config.primary)
        self.make = network_builders(config.nets)

    # -- helpers
    def _primary(self, split="train") -> np.ndarray:
        return np.asarray(zarr.open_array(f"{self.cfg.primary}/{split}", mode="r")[:])

    def _trainer(self, step: str, kind: str, generator, data, metrics):
        wc = WGANConfig(variance_penalty=float(self.cfg.variance_penalty[step]),
                        seed=self.cfg.seed + int(step), **self.cfg.wgan)
        units = PhysicalUnits.from_table(self.norm, NETWORK_CHANNELS, PHYSICAL_SIGNS)
        return Trainer(kind, generator, self.make["critic"](), data, wc, workdir=self.dir / f"step{step}",
                       metrics=metrics, units=units)

    def _done(self, step: str) -> Path:
        return self.dir / f"step{step}" / "generator.pt"

    def _finish(self, step: str, trainer) -> None:
        save(self._done(step), trainer.G.cpu().eval(), metadata={"step": step, "samples": trainer.samples})

    def _val(self, n=None) -> np.ndarray:
        v = normalized(self._primary("validation"), self.norm)
        return v[: n or self.cfg.metrics_batch]

    # -- steps
    def step1(self) -> Path:
        ip1 = self.dir / "ip1.zarr"
        if ip1.exists():
            return ip1
        if self.cfg.step1 == "fresh":
            src = zarr.open_array(f"{self.cfg.fresh_patches}/train", mode="r")
            x = np.asarray(src[: self.cfg.ip1_count])
            _store(ip1, x, {"made_by": "fresh draws of the training sky (step1 = 'fresh')",
                            "source": str(self.cfg.fresh_patches)})
            return ip1
        data = normalized(self._primary(), self.norm)
        val = self._val()
        G = self.make["dcgan"]()

        def metrics(tr):
            z = G.sample_latent(len(val), torch.Generator().manual_seed(1))
            return compare(val, tr.G(z.to(tr.device)).cpu().numpy())

        tr = self._trainer("1", "dcgan", G, data, metrics)
        if not self._done("1").is_file():
            tr.fit(self.cfg.samples["1"], progress=self.progress)
            self._finish("1", tr)
        G = _load_net(self._done("1"))
        gen = torch.Generator().manual_seed(self.cfg.seed + 11)
        out = []
        with torch.no_grad():
            for a in range(0, self.cfg.ip1_count, 256):
                z = G.sample_latent(min(256, self.cfg.ip1_count - a), gen)
                out.append(physical(G(z).numpy(), self.norm))
        _store(ip1, np.concatenate(out), {"made_by": "DCWGAN-GP samples (step 1)",
                                          "network": str(self._done("1"))})
        return ip1

    def step2(self) -> Path:
        ip2 = self.dir / "ip2.zarr"
        if ip2.exists():
            return ip2
        data = normalized(_load(self.step1()), self.norm)
        val = self._val()
        G = self.make["pixgan"]()
        kval = torch.from_numpy(val[:, :1])

        def metrics(tr):
            return compare(val, torch.cat([kval, tr.G(kval.to(tr.device)).cpu()], 1).numpy())

        tr = self._trainer("2", "pixgan", G, data, metrics)
        if not self._done("2").is_file():
            tr.fit(self.cfg.samples["2"], progress=self.progress)
            self._finish("2", tr)
        G = _load_net(self._done("2"))
        k = gaussian_kappa_patches(self.cfg.ip2_count, self.cfg.nets.tile, self.cfg.gaussian_res_arcmin,
                                   self.cfg.gaussian_lmax, seed=10_000 + self.cfg.seed)
        kz = normalize(k, "kappa", self.norm)[:, None]
        out = []
        with torch.no_grad():
            for a in range(0, len(kz), 256):
                x = torch.from_numpy(kz[a:a + 256])
                out.append(physical(torch.cat([x, G(x)], 1).numpy(), self.norm))
        _store(ip2, np.concatenate(out), {"made_by": "PIXGAN on Gaussian kappa patches (step 2)",
                                          "network": str(self._done("2"))})
        return ip2

    def step3(self) -> Path:
        if self._done("3").is_file():
            return self._done("3")
        inputs = normalized(_load(self.step2()), self.norm)
        primary = self._primary()
        targets = normalized(primary, self.norm)
        bottom = tsz_curriculum(primary, self.cfg.curriculum_fraction)
        val = self._val()
        vin = torch.from_numpy(inputs[: len(val)])

        def metrics(tr):
            return compare(val, tr.G(vin.to(tr.device)).cpu().numpy())

        G = self.make["vaegan"]()
        total = int(self.cfg.samples["3"])
        first = int(self.cfg.curriculum_split * total)
        # phase A: the bottom fraction in tSZ variance; phase B (a fresh trainer state dir): all
        tr = self._trainer("3", "vaegan", G, Joined(inputs, targets[bottom], self.cfg.seed), metrics)
        tr.fit(first, progress=self.progress)
        state = tr.state()
        trb = self._trainer("3", "vaegan", tr.G, Joined(inputs, targets, self.cfg.seed + 1), metrics)
        trb.workdir = self.dir / "step3" / "all"
        trb.workdir.mkdir(parents=True, exist_ok=True)
        if trb.latest() is None:  # start phase B from the end of phase A
            trb.D.load_state_dict(state["critic"])
            trb.opt_g.load_state_dict(state["opt_g"])
            trb.opt_d.load_state_dict(state["opt_d"])
            trb.batch = 0
        trb.fit(total - first, progress=self.progress)
        self._finish("3", trb)
        return self._done("3")

    def run(self, step="all") -> None:
        steps = {"1": self.step1, "2": self.step2, "3": self.step3}
        if str(step) == "all":
            for s in "123":
                steps[s]()
        elif str(step) in steps:
            steps[str(step)]()
        else:
            raise ValueError(f"step must be 1, 2, 3 or all; got {step!r}")

    def save_model(self, path, name: str, description: str, trained_on: str, calibration=None) -> Path:
        """A model directory (``mmdl.pipeline.model``) from steps 2 and 3, with the normalisation."""
        path = save_model_dir(path, _load_net(self._done("2")), _load_net(self._done("3")), name=name,
                              description=description, trained_on=trained_on, calibration=calibration)
        write_normalization(path / "normalization.json", self.norm,
                            f"network normalisation of model {name!r}: statistics of the validation "
                            f"patches of {trained_on}")
        meta = json.loads((path / "model.json").read_text())
        meta["normalization"] = "normalization.json"
        (path / "model.json").write_text(json.dumps(meta, indent=1))
        return path


def _load_net(path):
    return load(path).eval()
