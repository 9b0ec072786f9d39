"""Train the shipped demo model on the mock sky (2-core CPU, about an hour), then calibrate it.

    python scripts/train_demo.py --work /tmp/demo-train [--out mmdl/data/models/demo] [--phase all]

Phases (each resumable; rerun the same command after a kill):

1. ``data``: primary patches from full-sky mock skies at 4' (seeds 100-102, 4 rotations each, the
   |dec| < 10 deg band, 64-px patches) and a second, independent set of fresh mock draws (seeds
   200-201) that replaces the DCWGAN-GP of step 1 (``step1 = "fresh"``: the mock sky can be drawn
   again at will, the S10 sky cannot);
2. ``train``: steps 2 (PIXGAN) and 3 (VAEGAN, tSZ curriculum) of the paper's recipe at demo size;
3. ``calibrate``: transfer functions and source-count corrections from pipeline runs of the trained
   networks against fresh mock skies (``mmdl.train.calibrate``); writes the model directory.

The model is trained on the mmdl mock sky, not on the S10 simulation: it is labelled so everywhere.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from mmdl.nets.blocks import UPSAMPLING

DEMO = {
    "res": 4.0, "lmax": 1250, "tile": 64,
    "primary_skies": [(s, psi, theta) for s in (100, 101, 102)
                      for psi, theta in ((0, 0), (45, 40), (30, 80), (75, 60))],
    "fresh_skies": [(s, psi, theta) for s in (200, 201) for psi, theta in ((0, 0), (45, 40), (30, 80))],
    "counts": {"train": 12000, "validation": 1200, "test": 1200},
    "fresh_counts": {"train": 12000},
}
RECIPE = """
primary = "{primary}"
step1 = "fresh"
fresh_patches = "{fresh}"
ip1_count = 12000
ip2_count = 12000
gaussian_res_arcmin = 4.0
gaussian_lmax = 1250
metrics_batch = 256
seed = 0
curriculum_split = {split}
samples = {{"1" = 0, "2" = {s2}, "3" = {s3}}}
variance_penalty = {{"1" = 0.0, "2" = 100.0, "3" = 100.0}}

[wgan]
checkpoint_every = 3200
metrics_every = 6400
spectrum_penalty = {spectrum}
physical_spectrum_penalty = {physical}
physical_r_weight = {physical_r}{channel_weights}
pdf_penalty = {pdf}
pdf_within_tile = {within}

[nets]
tile = 64
critic_base = 8
critic_depth = 4
unet_base = 8
unet_depth = 6
unet_max_width = 64
vaegan_base = 8
vaegan_depth = 4
upsample = "{upsample}"
"""
TRAINED_ON = ("the mmdl mock sky (mmdl.mock at 4 arcmin: seeds 100-102 x 4 rotations for the primary "
              "patches, seeds 200-201 x 3 rotations for step 1's fresh draws), NOT the Sehgal et al. 2010 "
              "simulation")


def channel_weights_line(weights) -> str:
    """The recipe's line for --physical-channel-weights ('' without them: older runs' recipes resume)."""
    return "" if weights is None else f"\nphysical_channel_weights = {list(weights)}"


def channel_note(weights) -> str:
    """The model description's words for --physical-channel-weights."""
    if weights is None:
        return ""
    names = ("kappa", "ksz", "tsz", "cib", "radio")
    return ", channel weights " + " ".join(f"{c} {w:g}" for c, w in zip(names, weights))


def make_data(work: Path) -> tuple[Path, Path]:
    from mmdl.geometry import fullsky_geometry
    from mmdl.mock import mock_sky
    from mmdl.train import s10
    from mmdl.train.patches import band_geometry, prepare_patches

    shape, wcs = fullsky_geometry(DEMO["res"])
    bshape, bwcs = band_geometry(DEMO["res"], 10.0)
    cache = {}

    def band(seed, psi, theta):
        if cache.get("seed") != seed:
            cache.clear()
            cache.update(seed=seed, sky=mock_sky(seed, shape, wcs, DEMO["lmax"]), alms={})
        return s10.rotated_sky(cache["sky"], psi, theta, bshape, bwcs, DEMO["lmax"], alms=cache["alms"])

    out = []
    for name, skies, counts in (("primary", DEMO["primary_skies"], DEMO["counts"]),
                                ("fresh", DEMO["fresh_skies"], DEMO["fresh_counts"])):
        path = work / f"{name}.zarr"
        if not path.exists():
            prepare_patches(path, band, skies, counts, tile=DEMO["tile"], res_arcmin=DEMO["res"], seed=1,
                            source=f"mmdl mock sky, {name} set")
        out.append(path)
    return out[0], out[1]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", type=Path, required=True)
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "mmdl/data/models/demo")
    p.add_argument("--phase", choices=("data", "train", "calibrate", "all"), default="all")
    p.add_argument("--samples", type=int, nargs=2, default=(600000, 320000), metavar=("STEP2", "STEP3"))
    p.add_argument("--spectrum-penalty", type=float, default=10.0,
                   help="weight of the generator's spectrum loss (mmdl.train.wgan.spectrum_loss; "
                        "not in the paper; 0 = the paper's loss; default 10, as the shipped model)")
    p.add_argument("--physical-spectrum-penalty", type=float, default=0.0,
                   help="weight of the same spectrum loss on the batches in physical units "
                        "(mmdl.train.wgan.PhysicalUnits: fluxes and uK, where the bright pixels carry the "
                        "power); not in the paper; default 0, as the shipped model (session 12 tried 10: "
                        "docs/validation.md)")
    p.add_argument("--physical-r-weight", type=float, default=1.0,
                   help="weight of the physical-unit term's cross-correlation part against its power "
                        "part (spectrum_loss(r_weight=...); default 1)")
    p.add_argument("--physical-channel-weights", type=float, nargs=5,
                   metavar=("KAPPA", "KSZ", "TSZ", "CIB", "RADIO"),
                   help="weights of the channels in the physical-unit term (spectrum_loss(channel_weights="
                        "...); the r part over ksz..radio); default all 1")
    p.add_argument("--pdf-penalty", type=float, default=0.0,
                   help="weight of the generator's one-point term (mmdl.train.wgan.pdf_loss, the pixel "
                        "values' 1-D Wasserstein distance; not in the paper; default 0)")
    p.add_argument("--pdf-within-tile", action="store_true",
                   help="the one-point term compares tiles with their means removed "
                        "(pdf_loss(within_tile=True))")
    p.add_argument("--curriculum-split", type=float, default=0.5,
                   help="share of the step-3 samples on the bottom 80 %% of patches by tSZ variance "
                        "(default 0.5; a resumed step 3 whose first phase is done keeps it at that count)")
    p.add_argument("--upsample", choices=UPSAMPLING, default="transpose",
                   help="the generators' Up blocks (mmdl.nets.blocks.UPSAMPLING): 'transpose' (the "
                        "paper's stride-2 transposed convolution; default, the shipped model) or 'resize' "
                        "(nearest x2 then a 3x3 convolution: no checkerboard, but in session 9's run "
                        "weaker correlations with kappa; docs/validation.md)")
    p.add_argument("--threads", type=int,
                   help="torch threads (default: torch's choice; 1 on a shared machine)")
    args = p.parse_args(argv)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    args.work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    times = {}
    primary, fresh = make_data(args.work)
    times["data"] = time.perf_counter() - t0
    if args.phase == "data":
        print(json.dumps(times))
        return 0
    from mmdl.train.recipe import Recipe, RecipeConfig

    cfg_path = args.work / "recipe.toml"
    cfg_path.write_text(RECIPE.format(primary=primary, fresh=fresh, s2=args.samples[0], s3=args.samples[1],
                                        spectrum=args.spectrum_penalty,
                                        physical=args.physical_spectrum_penalty,
                                        physical_r=args.physical_r_weight, pdf=args.pdf_penalty,
                                        channel_weights=channel_weights_line(args.physical_channel_weights),
                                        within=str(args.pdf_within_tile).lower(),
                                        split=args.curriculum_split, upsample=args.upsample))
    recipe = Recipe(args.work / "recipe", RecipeConfig.from_toml(cfg_path))
    if args.phase in ("train", "all"):
        t = time.perf_counter()
        recipe.run("all")
        times["train"] = time.perf_counter() - t
        recipe.save_model(args.work / "uncalibrated", name="demo", description="demo model, uncalibrated",
                          trained_on=TRAINED_ON)
    if args.phase in ("calibrate", "all"):
        from mmdl.train.calibrate import calibrate_model

        t = time.perf_counter()
        calibration, report = calibrate_model(args.work / "uncalibrated", args.work / "calibration",
                                              res_arcmin=DEMO["res"], lmax=DEMO["lmax"],
                                              seeds=(300, 301, 302))
        times["calibrate"] = time.perf_counter() - t
        recipe.save_model(args.out, name="demo",
                          description="demo model: small PIXGAN + VAEGAN for 64-px tiles at 4 arcmin "
                                      f"(preset 'demo'); {args.samples[0]:,} + {args.samples[1]:,} "
                                      f"samples (steps 2, 3), spectrum_penalty {args.spectrum_penalty:g}, "
                                      f"physical_spectrum_penalty {args.physical_spectrum_penalty:g} "
                                      f"(r weight {args.physical_r_weight:g}"
                                      f"{channel_note(args.physical_channel_weights)}), "
                                      f"pdf_penalty {args.pdf_penalty:g}"
                                      f"{' (within tiles)' if args.pdf_within_tile else ''}, "
                                      f"{args.upsample} upsampling",
                          trained_on=TRAINED_ON, calibration=calibration)
        (args.out / "calibration_report.json").write_text(json.dumps(report, indent=1))
        (args.out / "training_recipe.json").write_text((args.work / "recipe" / "config.json").read_text())
        for f in ("step2/metrics.jsonl", "step3/metrics.jsonl", "step3/all/metrics.jsonl"):
            src = args.work / "recipe" / f
            if src.is_file():
                (args.out / ("training_" + f.replace("/", "_"))).write_text(src.read_text())
    times["total"] = time.perf_counter() - t0
    print(json.dumps(times, indent=1))
    (args.work / "times.json").write_text(json.dumps(times, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
