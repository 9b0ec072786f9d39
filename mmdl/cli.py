"""The ``mmdl`` command line. Each command imports only the layers it needs."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path


def _progress_wanted(args) -> bool:
    """Progress bars (on stderr): ``--progress`` / ``--no-progress``, else when stderr is a terminal."""
    wanted = getattr(args, "progress", None)
    return sys.stderr.isatty() if wanted is None else wanted


def _bar(args, total: int, desc: str, unit: str):
    """A tqdm bar on stderr for ``total`` steps, shown as :func:`_progress_wanted` says."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, leave=False,
                disable=not _progress_wanted(args), dynamic_ncols=True)


def _say(message: str) -> None:
    """A line on stdout that does not tear a live progress bar."""
    from tqdm import tqdm

    tqdm.write(message, file=sys.stdout)


def _bytes_of(paths) -> int:
    """Bytes of the files at or below ``paths`` (files and directories; symlinks not followed)."""
    total = 0
    for path in map(Path, paths):
        if path.is_file():
            total += path.stat().st_size
        elif path.is_dir():
            for top, _, files in os.walk(path):
                total += sum((Path(top) / f).lstat().st_size for f in files)
    return total


def _size(nbytes: float) -> str:
    """Bytes in words: 1.2 MB, 3.4 GB (decimal units)."""
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if nbytes < 1000 or unit == "TB":
            return f"{nbytes:.0f} {unit}" if unit == "B" else f"{nbytes:.1f} {unit}"
        nbytes /= 1000
    raise AssertionError("unreachable")


def _summary(command: str, counts: str, paths, seconds: float) -> str:
    """The one-line summary a long command ends with: what it did, how many bytes it wrote, how long."""
    return f"mmdl {command}: {counts}, {_size(_bytes_of(paths))} written in {seconds:.1f} s"


def _check_stored(root, release: str | None, seeds) -> None:
    """``ValueError`` saying what the catalogue holds unless every seed of ``release`` is in it
    (checked before a command writes anything)."""
    from mmdl.catalog import open_catalog
    from mmdl.store import DEFAULT_RELEASE

    view = open_catalog(root)
    release = release or DEFAULT_RELEASE
    df = view.df
    have = set(df[df.release == release].seed) if len(df) else set()
    for seed in seeds:
        if seed not in have:
            raise ValueError(view.why_missing(release, seed, "any product"))


def _optional_maps(preset) -> list:
    """The optional product maps a preset (name or file) stores beside the 29."""
    from mmdl.pipeline.presets import load_preset
    from mmdl.products import OPTIONAL_PRODUCTS

    asked = load_preset(preset).optional_products
    return [p for p in OPTIONAL_PRODUCTS if p.component in asked]


def _error_text(err: BaseException) -> str:
    """An exception in words: its message, or its type's name when it has none."""
    return str(err) or f"{type(err).__name__} (no message)"


def _cmd_products(args) -> int:
    from mmdl.products import DERIVED_PRODUCTS, OPTIONAL_PRODUCTS, PRODUCTS

    def rows(products):
        for p in products:
            freq = "-" if p.frequency is None else str(p.frequency)
            print(f"{p.key:<16} {p.component:<12} {freq:>10} {p.stokes or '-':>6}  "
                  f"{p.units:<8} {p.reference_filename(0)}")

    print(f"{'key':<16} {'component':<12} {'freq [GHz]':>10} {'stokes':>6}  units    reference file (seed 0)")
    rows(PRODUCTS)
    print(f"{len(PRODUCTS)} products")
    print("\noptional, stored when a preset's optional_products names them:")
    rows(OPTIONAL_PRODUCTS)
    print("\nderived on read:")
    rows(DERIVED_PRODUCTS)
    return 0


def _cmd_roundtrip(args) -> int:
    """Cut a band-limited Gaussian sky and a point-source sky into tiles, stitch them back."""
    import numpy as np
    from pixell import curvedsky, enmap

    from mmdl import geometry, products
    from mmdl.sky import theory_spectra

    shape, wcs = geometry.fullsky_geometry(args.res)
    tiling = geometry.tiling_for(shape, wcs, tile=args.tile, overlap=args.overlap)
    lmax = int(180 * 60 / args.res / 4)
    print(f"full sky {shape[0]} x {shape[1]} at {args.res}', tile grid {tiling.rows} x {tiling.cols} "
          f"({tiling.n_tiles} tiles of {args.tile} px, overlap {args.overlap})")
    cl = theory_spectra(lmax)["kk"]
    kappa = np.asarray(curvedsky.alm2map(curvedsky.rand_alm(cl, lmax=lmax, seed=args.seed),
                                         enmap.zeros(shape, wcs)))
    rng = np.random.default_rng(args.seed)
    sources = np.zeros(shape)
    n = tiling.n_tiles * 2
    sources[rng.integers(0, shape[0], n), rng.integers(0, shape[1], n)] = rng.pareto(1.5, n) + 1
    dec = np.abs(np.degrees(geometry.row_dec(shape, wcs)))
    area = geometry.row_pixel_area(shape, wcs)[:, None]
    kappa_spec, radio_spec = products.component("kappa"), products.component("radio")
    cases = (("kappa (C_L^kk, l < lmax/4)", kappa, "kappa", kappa_spec.extract, kappa_spec.stitch),
             ("kappa (C_L^kk, l < lmax/4)", kappa, "kappa", kappa_spec.extract, "cubic"),
             ("point sources", sources, "radio", radio_spec.extract, radio_spec.stitch))
    for name, m, comp, extract, stitch in cases:
        t0 = time.perf_counter()
        bands = ((b, geometry.extract_band(m, tiling, b, method=extract)[:, None])
                 for b in range(tiling.rows))
        out = geometry.stitch_map(bands, tiling, stitch)[0]
        dt = time.perf_counter() - t0
        print(f"\n{name}: extract '{extract}' + stitch '{stitch}', "
              f"{dt:.1f} s ({tiling.n_tiles / dt:.0f} tiles/s)")
        for lo, hi in ((0, 30), (30, 60), (60, 80)):
            sel = (dec >= lo) & (dec < hi)
            if comp == "kappa":
                rel = np.sqrt(np.mean((out[sel] - m[sel]) ** 2) / np.mean(m[sel] ** 2))
                print(f"  |dec| in [{lo}, {hi}) deg: relative RMS residual {rel:.2e}")
            else:
                flux = (out * area)[sel].sum() / (m * area)[sel].sum() - 1
                print(f"  |dec| in [{lo}, {hi}) deg: relative flux change {flux:+.2e}")
    return 0


def _seeds(text: str) -> list[int]:
    """'0-4,7' -> [0, 1, 2, 3, 4, 7]."""
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        try:
            lo, hi = int(a), int(b or a)
        except ValueError:
            raise ValueError(f"seeds must look like 0-499 or 1,5,7; got {text!r}") from None
        if hi < lo or lo < 0:
            raise ValueError(f"bad seed range {part!r}")
        out.extend(range(lo, hi + 1))
    return out


def _cmd_ls(args) -> int:
    from mmdl.catalog import open_catalog

    cat = open_catalog(args.root)
    facets = {k: v for k, v in (("release", args.release), ("component", args.component),
                                ("frequency", args.frequency), ("pixelization", args.pixelization),
                                ("model", args.model)) if v is not None}
    if args.seeds is not None:
        facets["seed"] = _seeds(args.seeds)
    if not len(cat):
        print(f"no products under {cat.root}")
        return 0
    df = cat.search(**facets)
    if args.products:
        print(df[["release", "seed", "component", "frequency", "stokes", "pixelization", "units", "model"]]
              .to_string(index=False))
    else:
        groups = df.groupby(["release", "pixelization", "model"])["seed"].unique()
        from mmdl.catalog import seed_ranges

        for (release, pix, model), seeds in groups.items():
            print(f"{release:<12} {pix:<8} {len(seeds):>5} seeds: {seed_ranges(seeds)}  (model {model})")
    print(f"{len(df)} product maps")
    return 0


def _cmd_export(args) -> int:
    from mmdl.interchange import export_seed

    t0, seeds, written = time.perf_counter(), _seeds(args.seeds), []
    _check_stored(args.root, args.release, seeds)
    with _bar(args, len(seeds), "export", "seed") as bar:
        for seed in seeds:
            with _bar(args, 0, f"seed {seed}", "file") as files_bar:
                def step(path, total, files_bar=files_bar):
                    files_bar.total = total
                    files_bar.update(1)

                files = export_seed(args.root, seed, args.out, pixelization=args.pixelization,
                                    release=args.release, overwrite=args.force, progress=step)
                files_bar.refresh()  # its last count drawn, however fast the files came
            written += files
            _say(f"seed {seed}: {len(files)} files in {files[0].parent}")
            bar.update(1)
    print(_summary("export", f"{len(seeds)} seed(s), {len(written)} FITS files in {args.out}", written,
                   time.perf_counter() - t0))
    return 0


def _cmd_ingest(args) -> int:
    from mmdl.interchange import ingest_tree

    for rec in ingest_tree(args.directory, root=args.root, release=args.release, copy=args.copy,
                           force=args.force):
        how = "copied into Zarr" if rec["copied"] else "registered by reference"
        print(f"{rec['release']} seed {rec['seed']} {rec['pixelization']}: {rec['products']} products {how}")
    return 0


def _cmd_convert(args) -> int:
    from mmdl.convert import ConversionOptions, persist

    options = ConversionOptions(args.nside, args.lmax, args.ordering, args.coord).checked(args.to)
    start, seeds, groups, maps = time.perf_counter(), _seeds(args.seeds), [], 0
    _check_stored(args.root, args.release, seeds)
    with _bar(args, len(seeds), f"convert to {args.to}", "seed") as bar:
        for seed in seeds:
            t0 = time.perf_counter()
            with _bar(args, 0, f"seed {seed}", "map") as maps_bar:
                def step(key, total, maps_bar=maps_bar):
                    maps_bar.total = total
                    maps_bar.set_postfix_str(key, refresh=False)
                    maps_bar.update(1)

                path = persist(args.root, args.release, seed, args.to, force=args.force, options=options,
                               progress=step)
            groups.append(path)
            maps += maps_bar.n
            _say(f"seed {seed}: {path} ({time.perf_counter() - t0:.1f} s)")
            bar.update(1)
    print(_summary("convert", f"{len(seeds)} seed(s) to {args.to}, {maps} maps", groups,
                   time.perf_counter() - start))
    return 0


def _cmd_verify(args) -> int:
    """Check every committed group (and FITS file registered by reference); exit 1 listing the bad."""
    from pathlib import Path

    from mmdl.catalog import records, stored_arrays
    from mmdl.readers.stored import stale_products
    from mmdl.store import check_group, root_dir

    root = root_dir(args.root)
    wanted = set(_seeds(args.seeds)) if args.seeds else None
    bad, checked = [], 0
    for rec in records(root):
        if args.release and rec["release"] != args.release:
            continue
        if wanted is not None and rec["seed"] not in wanted:
            continue
        checked += 1
        label = f"{rec['release']} seed {rec['seed']} {rec['pixelization']}"
        if rec.get("store"):
            problems = check_group(root / rec["store"], stored_arrays(rec))
            problems += stale_products(root, rec["release"], rec["seed"], rec["pixelization"])
        else:
            problems = [f"{f}: missing" for f in rec.get("files", {}).values() if not Path(f).is_file()]
        for problem in problems:
            bad.append(f"{label}: {problem}")
    for line in bad:
        print(f"BAD {line}")
    print(f"{checked} groups checked, {len(bad)} problems")
    return 1 if bad else 0


def _cmd_clean(args) -> int:
    from mmdl.store import clean

    removed, kept = clean(args.root, everything=args.all)
    for p in removed:
        print(f"removed {p}")
    for why in kept:
        print(f"kept {why}")
    print(f"{len(removed)} removed, {len(kept)} kept")
    return 0


def _cmd_materialize(args) -> int:
    """Store the maps base-only groups compute on read (for plain zarr clients); idempotent."""
    from mmdl.pipeline.products import materialize

    start, seeds, groups = time.perf_counter(), _seeds(args.seeds), []
    _check_stored(args.root, args.release, seeds)
    with _bar(args, len(seeds), "materialize", "seed") as bar:
        for seed in seeds:
            groups.append(materialize(args.root, args.release, seed, force=args.force))
            bar.update(1)
    print(_summary("materialize", f"{len(seeds)} seed(s), the 29 maps stored", groups,
                   time.perf_counter() - start))
    return 0


def _cmd_generate(args) -> int:
    rc = _generate(args)
    if rc == 0 and args.materialize and not args.dry_run:  # bulk jobs after their commits; one seed: no-op
        from mmdl.pipeline.products import materialize

        for seed in _seeds(args.seeds if args.seeds is not None else str(args.seed)):
            _say(f"seed {seed}: materialised in {materialize(args.root, args.release, seed)}")
    return rc


def _generate(args) -> int:
    bulk = (args.seeds is not None or args.workers is not None or args.scheduler or args.slurm
            or args.dry_run or args.slurm_config)
    if not bulk:  # one seed, in this process, no cluster, under the seed's lease as bulk jobs take it
        from mmdl.pipeline.lease import LeaseLost, SeedHeld
        from mmdl.pipeline.run import generate

        t0 = time.perf_counter()
        try:
            summary = generate(args.seed, preset=args.preset, root=args.root, model=args.model,
                               kappa=args.kappa, patch=args.patch, skip_vaegan=args.skip_vaegan,
                               release=args.release, force=args.force, threads=args.threads,
                               wait=args.wait, lease_timeout=args.lease_timeout,
                               materialize=args.materialize, progress=not args.no_progress)
        except (SeedHeld, LeaseLost) as err:
            print(f"mmdl: {_error_text(err)}", file=sys.stderr)
            return 75  # EX_TEMPFAIL: another run has the seed; try again later
        print(summary.table())
        seconds = time.perf_counter() - t0
        if summary.skipped:
            print(_summary("generate", f"seed {args.seed} already committed", [], seconds))
        else:
            from mmdl.products import PRODUCTS

            maps = len(PRODUCTS) + len(_optional_maps(args.preset))
            print(_summary("generate", f"seed {args.seed}, {maps} product maps in {summary.path}",
                           [summary.path], seconds))
        return 0
    return _generate_job(args)


def _generate_job(args) -> int:
    """``mmdl generate`` over many seeds on a dask cluster (local, existing scheduler, or SLURM)."""
    from mmdl.bulk import cluster
    from mmdl.bulk.jobs import run_job
    from mmdl.pipeline.run import Realization, memory_estimate

    seeds = _seeds(args.seeds if args.seeds is not None else str(args.seed))
    seed_memory = args.seed_memory * 1e9 if args.seed_memory else memory_estimate(args.preset)
    slurm = None
    if args.slurm or args.slurm_config:
        slurm = cluster.SlurmOptions.from_sources(
            args.slurm_config, account=args.account, partition=args.partition, walltime=args.walltime,
            cores=args.cores, memory=args.memory, gpus=args.gpus, processes=args.processes, jobs=args.jobs)
    try:
        if slurm is not None and args.dry_run:
            print(cluster.slurm_job_script(slurm, seed_memory))
            return 0
        # build and check the configuration (the model's files too) before any cluster starts
        Realization(seeds[0], args.preset, args.root, args.model, args.kappa, args.patch, args.skip_vaegan,
                    args.release, threads=args.threads).check()
        plan = None
        if not args.scheduler and slurm is None:
            plan = cluster.local_plan(args.workers, args.threads_per_worker, seed_memory=seed_memory)
        if args.dry_run:
            print(plan.describe() if plan else f"scheduler {args.scheduler}")
            print(f"{len(seeds)} seeds, one seed's heaviest task ~{seed_memory / 1e9:.1f} GB")
            return 0
        dashboard = None if args.dashboard in ("none", "") else args.dashboard

        def stop(signum, frame):  # SIGTERM (SLURM's walltime warning): stop cleanly, leases released
            raise KeyboardInterrupt(f"signal {signum}")

        import signal

        previous = signal.signal(signal.SIGTERM, stop)
        try:
            summary = _run_generate_job(args, cluster, run_job, seeds, slurm, plan, dashboard, seed_memory)
        finally:
            signal.signal(signal.SIGTERM, previous)
    except cluster.ClusterError as err:
        print(f"mmdl: error: {_error_text(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:
        print(f"mmdl: interrupted ({err or 'Ctrl-C'}); rerun the same command to continue", file=sys.stderr)
        return 130
    print(summary.table())
    return 1 if summary.failed else 0


def _run_generate_job(args, cluster, run_job, seeds, slurm, plan, dashboard, seed_memory):
    with cluster.open_client(args.scheduler, slurm, plan, dashboard_address=dashboard,
                             timeout=args.connect_timeout, seed_memory=seed_memory) as (client, desc):
        print(desc, file=sys.stderr)
        return run_job(seeds, args.preset, args.root, args.model, client, kappa=args.kappa, patch=args.patch,
                       skip_vaegan=args.skip_vaegan, release=args.release, threads=args.threads,
                       force=args.force, retries=args.retries, seed_memory=seed_memory,
                       max_in_flight=args.max_seeds, lease_timeout=args.lease_timeout, log=args.log or True,
                       progress=not args.no_progress, cluster=desc)


def _cmd_mock(args) -> int:
    """Draw mock skies; store them (release 'mock') and/or write them in the S10 layout."""
    from mmdl.geometry import fullsky_geometry
    from mmdl.mock import MockConfig, mock_sky, store_mock, write_s10

    lmax = args.lmax or round(5000 / args.res)
    shape, wcs = fullsky_geometry(args.res)
    cfg = MockConfig()
    if args.source_scale != 1:
        from dataclasses import replace

        if not 0 < args.source_scale <= 1:
            raise ValueError(f"--source-scale must be in (0, 1]; got {args.source_scale}")
        cfg = replace(cfg, cib=replace(cfg.cib, density_deg2=cfg.cib.density_deg2 * args.source_scale),
                      radio=replace(cfg.radio, density_deg2=cfg.radio.density_deg2 * args.source_scale))
    seeds = _seeds(args.seeds)
    if args.no_store and not args.s10:
        raise ValueError("--no-store without --s10 DIR would write nothing; give --s10 DIR or drop "
                         "--no-store")
    start, written = time.perf_counter(), []
    with _bar(args, len(seeds), "mock", "seed") as bar:
        for seed in seeds:
            t0 = time.perf_counter()
            sky = mock_sky(seed, shape, wcs, lmax, cfg)
            done = []
            if not args.no_store:
                done.append(store_mock(sky, args.root, release=args.release, force=args.force))
            if args.s10:
                done.append(write_s10(sky, args.s10 if len(seeds) == 1 else f"{args.s10}/{seed:05d}"))
            written += done
            n = {c: len(v) for c, v in sky.catalogs.items()}
            _say(f"mock seed {seed}: {shape[0]} x {shape[1]} at {args.res}', lmax {lmax}, "
                 f"{len(sky.haloes['mass'])} haloes, {n['cib']} CIB and {n['radio']} radio sources, "
                 f"{time.perf_counter() - t0:.1f} s -> {', '.join(map(str, done))}")
            bar.update(1)
    print(_summary("mock", f"{len(seeds)} seed(s) at {args.res}'", written, time.perf_counter() - start))
    return 0


def _counts(text: str) -> dict:
    try:
        train, val, test = (int(v) for v in text.split(","))
    except ValueError:
        raise ValueError("--counts takes TRAIN,VALIDATION,TEST (e.g. 200000,30000,30000); "
                         f"got {text!r}") from None
    return {"train": train, "validation": val, "test": test}


def _cmd_prepare(args) -> int:
    """S10 directory or mock seeds -> a primary patch dataset."""
    from mmdl.s10_layout import S10Inputs
    from mmdl.train import s10
    from mmdl.train.patches import band_geometry, prepare_patches

    counts = _counts(args.counts)
    shape, wcs = band_geometry(args.res, args.dec_max)
    lmax = args.lmax or round(5000 / args.res)
    if bool(args.s10) == bool(args.mock_seeds):
        raise ValueError("give one source: --s10 DIR (the Sehgal et al. files) or --mock-seeds LIST")
    rotations = s10.rotations()[: args.rotations]
    if args.s10:
        inputs = S10Inputs.open(args.s10, nside=args.nside, replicate_octants=not args.full_sky_catalogs)
        alms = {}
        skies, source = rotations, f"S10 files in {args.s10}"

        def sky_for(psi, theta):
            return s10.rotated_sky(inputs, psi, theta, shape, wcs, lmax, alms=alms)
    else:
        from mmdl.geometry import fullsky_geometry
        from mmdl.mock import mock_sky

        full = fullsky_geometry(args.res)
        cache = {}
        skies = [(seed, psi, theta) for seed in _seeds(args.mock_seeds) for psi, theta in rotations]
        source = f"mmdl mock sky, seeds {args.mock_seeds}"

        def sky_for(seed, psi, theta):
            if cache.get("seed") != seed:
                cache.clear()
                cache.update(seed=seed, sky=mock_sky(seed, *full, lmax), alms={})
            return s10.rotated_sky(cache["sky"], psi, theta, shape, wcs, lmax, alms=cache["alms"])

    t0 = time.perf_counter()
    out = prepare_patches(args.out, sky_for, skies, counts, tile=args.tile, res_arcmin=args.res,
                          dec_max_deg=args.dec_max, seed=args.seed, source=source,
                          progress=_progress_wanted(args))
    print(f"patch dataset {out}: {counts} of {args.tile} px from {len(skies)} skies")
    print(_summary("prepare", f"{sum(counts.values())} patches of {args.tile} px from {len(skies)} skies",
                   [out], time.perf_counter() - t0))
    return 0


def _cmd_train(args) -> int:
    from mmdl.train.recipe import Recipe, RecipeConfig

    recipe = Recipe(args.dir, RecipeConfig.from_toml(args.config))
    recipe.run(args.step)
    if args.model:
        if args.step not in ("3", "all"):
            raise ValueError("--model needs steps 2 and 3 trained (--step 3 or all)")
        path = recipe.save_model(args.model, name=args.name,
                                 description=f"trained by mmdl train ({args.config})",
                                 trained_on=args.trained_on)
        print(f"model directory {path} (uncalibrated: run mmdl calibrate)")
    return 0


def _cmd_calibrate(args) -> int:
    import json

    from mmdl.pipeline.calibration import Calibration
    from mmdl.pipeline.model import load_model
    from mmdl.pipeline.presets import load_preset
    from mmdl.train.calibrate import calibrate_model, s10_reference

    preset = load_preset(args.preset)
    model = load_model(args.model, calibration=False)  # an old calibration is what is being replaced
    refs = None
    if args.s10:
        refs = [s10_reference(args.s10, preset.res_arcmin, preset.lmax, preset.flux_cut_mjy)]
    cal, report = calibrate_model(model.path, args.work, res_arcmin=preset.res_arcmin, lmax=preset.lmax,
                                  seeds=tuple(_seeds(args.seeds)), preset=args.preset,
                                  mixing=not args.no_mixing, pixel_tables=() if args.no_mixing else ("tsz",),
                                  modulation=not (args.no_mixing or args.no_modulation),
                                  modulation_passes=args.modulation_passes,
                                  source_cells=not args.per_pixel_sources,
                                  references=refs, progress=True, mix_beta_bound=args.mix_beta_bound)
    Calibration.coerce(cal).write(model.path / "calibration.npz")
    meta = json.loads((model.path / "model.json").read_text())
    meta["calibration"] = "calibration.npz"
    (model.path / "model.json").write_text(json.dumps(meta, indent=1))
    print(json.dumps(report, indent=1))
    return 0


def _cmd_model_import_cosmikyu(args) -> int:
    """Build a model directory from the reference code's files; say what to run next."""
    from pathlib import Path

    from mmdl.pipeline.reference_model import REFERENCE_FILES, find_reference_files, import_cosmikyu
    from mmdl.pipeline.run import memory_estimate

    roles = [role for role in REFERENCE_FILES if not (args.no_transfer_2d and role == "transfer_2d")]
    if args.no_transfer_2d and args.transfer_2d:
        raise ValueError("--no-transfer-2d and --transfer-2d contradict each other; give one")
    given = {role: getattr(args, role) for role in REFERENCE_FILES}
    if args.from_dir:
        found = find_reference_files(args.from_dir, [role for role in roles if not given[role]])
        given = {role: given[role] or found.get(role) for role in REFERENCE_FILES}
    t0 = time.perf_counter()
    model, nets = import_cosmikyu(args.out, **given, name=args.name, force=args.force,
                                  keep_transfer_2d=not args.no_transfer_2d)
    print(f"model {model.name!r} in {model.path} ({time.perf_counter() - t0:.1f} s), format cosmikyu:")
    for net in nets:
        print(f"  {net.role:<7} {net.file:<16} {net.parameters_used:,} parameters used "
              f"({net.parameters_in_file:,} in the file), every key and shape checked")
    comps = ", ".join(model.calibration.transfer_1d)
    which = "1-D (the 2-D left out)" if args.no_transfer_2d else "2-D and 1-D"
    print(f"  calibration.npz    the reference's {which} transfer functions ({comps})")
    print("  normalization.json the reference's network normalisation")
    print("  model.json         the sha256 of each reference file it came from")
    out = Path(model.path)
    full_sky = memory_estimate("paper") / 1e9
    print(f"next (a 2 x 2 deg patch; at the paper's 0.5' it needs about 11 GB of memory, a full sky "
          f"{full_sky:.1f} GB):")
    if out.name == "paper":
        print(f"  export MMDL_MODELS={out.parent}   # then --preset paper finds this model")
        print("  mmdl generate --preset paper --seed 0 --patch 10 12 -1 1")
    else:
        print(f"  mmdl generate --preset paper --model {out} --seed 0 --patch 10 12 -1 1")
    return 0


def _cmd_report(args) -> int:
    from mmdl.products import FREQUENCIES_GHZ
    from mmdl.report import Options, build_report

    if args.frequency not in FREQUENCIES_GHZ:
        raise ValueError(f"--frequency must be one of {list(FREQUENCIES_GHZ)} GHz; got {args.frequency}")
    out = args.out or f"report-{args.release or 'mmdl'}-{args.seed}"
    opts = Options(lmax=args.lmax, bispectrum_lmax=args.bispectrum_lmax, frequency=args.frequency)
    seeds = _seeds(args.seeds) if args.seeds else None
    build_report(args.seed, reference=args.reference, root=args.root, release=args.release, out=out,
                 seeds=seeds, options=opts, log=lambda msg: print(msg, file=sys.stderr))
    print(f"{out}/index.html")
    return 0


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1; got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mmdl",
                                 description="Deep-learning simulations of the millimetre-wave sky.")
    ap.add_argument("--version", action="version", version=f"mmdl {__import__('mmdl').__version__}")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("products", help="list the 29 products of a realization")
    p.set_defaults(func=_cmd_products)

    p = sub.add_parser("roundtrip", help="tile a Gaussian and a point-source sky and stitch them back")
    p.add_argument("--res", type=float, default=4.0,
                   help="resolution [arcmin] (default 4; the paper uses 0.5)")
    p.add_argument("--tile", type=int, default=128, help="tile size [pixels]")
    p.add_argument("--overlap", type=int, default=20, help="tile overlap and taper width [pixels]")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_cmd_roundtrip)

    def rooted(p):
        p.add_argument("--root", default=None, help="directory holding store/ and catalog/ (default: .)")
        return p

    def progressive(p):
        g = p.add_mutually_exclusive_group()
        g.add_argument("--progress", action="store_const", const=True, default=None,
                       help="progress bars on stderr (default: when stderr is a terminal)")
        g.add_argument("--no-progress", dest="progress", action="store_const", const=False,
                       help="no progress bars")
        return p

    p = rooted(sub.add_parser("generate", help="generate realizations into the store and catalogue"))
    p.add_argument("--preset", default="demo", help="demo, paper, or a preset .toml file")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seeds", help="several seeds, e.g. 0-9 (overrides --seed)")
    p.add_argument("--model", help="model directory (default: the preset's model)")
    p.add_argument("--kappa",
                   help="input kappa map instead of a Gaussian draw: FITS, CAR on the preset's grid (its WCS "
                        "is checked) or full-sky equatorial HEALPix")
    p.add_argument("--skip-vaegan", action="store_true",
                   help="PIXGAN only (for already non-Gaussian input kappa)")
    p.add_argument("--patch", nargs=4, type=float, metavar=("RA0", "RA1", "DEC0", "DEC1"),
                   help="only this RA/Dec box [degrees]")
    p.add_argument("--threads", type=int,
                   help="torch/ducc0 threads per worker (default: its share of the cores)")
    p.add_argument("--release", default="mmdl",
                   help="release to write (default mmdl); one release per model keeps several models' "
                        "realizations side by side (docs/data-model.md)")
    p.add_argument("--force", action="store_true", help="regenerate committed seeds")
    p.add_argument("--materialize", action="store_true",
                   help="also store the 21 maps computed on read (as `mmdl materialize`), for plain zarr "
                        "clients (default: only the 8 base fields)")
    p.add_argument("--wait", action="store_true",
                   help="one seed: wait while another run generates it (default: exit 75 naming that run)")
    p.add_argument("--lease-timeout", type=float, default=120.0,
                   help="seconds without heartbeat after which another run's seed lease is stale "
                        "(default 120)")
    g = p.add_argument_group("bulk jobs (--seeds, or any option below: a dask cluster; docs/hpc.md)")
    g.add_argument("--workers", type=int,
                   help="LocalCluster worker processes (default: sized to cores and memory)")
    g.add_argument("--threads-per-worker", type=int, help="dask threads per LocalCluster worker (default 1)")
    g.add_argument("--scheduler", metavar="ADDRESS",
                   help="join a dask scheduler: tcp://host:port or a scheduler file")
    g.add_argument("--connect-timeout", type=float, default=5.0,
                   help="seconds to wait for --scheduler (default 5)")
    g.add_argument("--dashboard", default=":8787",
                   help="LocalCluster dashboard address, or 'none' (default :8787)")
    g.add_argument("--retries", type=int, default=2, help="retries of a failed task (default 2)")
    g.add_argument("--max-seeds", type=int,
                   help="seeds in flight at most (default: worker threads and memory)")
    g.add_argument("--seed-memory", type=float,
                   help="GB of one seed's heaviest task (default: estimated from the preset)")
    g.add_argument("--log",
                   help="job log, JSON lines (default: <root>/logs/generate-<time>-<host>-<pid>.jsonl)")
    g.add_argument("--no-progress", action="store_true", help="no live progress display")
    g.add_argument("--dry-run", action="store_true",
                   help="print the SLURM job script (with --slurm) or the plan")
    g = p.add_argument_group("SLURM (dask-jobqueue: pip install 'mmdl[hpc]')")
    g.add_argument("--slurm", action="store_true", help="run on SLURM jobs built with dask-jobqueue")
    g.add_argument("--slurm-config", metavar="TOML",
                   help="SLURM options from a file ([slurm] table; flags override)")
    g.add_argument("--account")
    g.add_argument("--partition")
    g.add_argument("--walltime", help="per job, HH:MM:SS (workers retire before it)")
    g.add_argument("--cores", type=int, help="cores per job")
    g.add_argument("--memory", help="memory per job, e.g. 64GB")
    g.add_argument("--gpus", type=int, help="GPUs per job")
    g.add_argument("--processes", type=int, help="dask worker processes per job")
    g.add_argument("--jobs", type=int, help="SLURM jobs kept running")
    p.set_defaults(func=_cmd_generate)

    p = rooted(sub.add_parser("ls", help="list committed realizations (or --products)"))
    p.add_argument("--release")
    p.add_argument("--seeds", help="e.g. 0-9,12")
    p.add_argument("--component")
    p.add_argument("--frequency", type=int)
    p.add_argument("--pixelization", choices=("car", "healpix"))
    p.add_argument("--model", help="only the realizations of this model (the catalogue's model facet)")
    p.add_argument("--products", action="store_true", help="one line per product map")
    p.set_defaults(func=_cmd_ls)

    p = progressive(rooted(sub.add_parser("export",
                                          help="write realizations as FITS in the reference layout")))
    p.add_argument("--seeds", required=True)
    p.add_argument("--out", required=True, help="output directory (gets {seed:05d}/ folders)")
    p.add_argument("--pixelization", default="car", choices=("car", "healpix"))
    p.add_argument("--release", default=None)
    p.add_argument("--force", action="store_true", help="overwrite existing files")
    p.set_defaults(func=_cmd_export)

    p = rooted(sub.add_parser("ingest", help="register a reference-layout FITS tree"))
    p.add_argument("directory")
    p.add_argument("--release", default="ingested")
    p.add_argument("--copy", action="store_true",
                   help="copy into Zarr instead of reading the FITS files in place")
    p.add_argument("--force", action="store_true", help="replace already committed products")
    p.set_defaults(func=_cmd_ingest)

    p = progressive(rooted(sub.add_parser("convert",
                                          help="persist a HEALPix (or CAR) copy of stored realizations")))
    p.add_argument("--seeds", required=True)
    p.add_argument("--to", required=True, choices=("car", "healpix"))
    p.add_argument("--release", default="mmdl")
    p.add_argument("--force", action="store_true")
    p.add_argument("--nside", type=int, help="HEALPix target nside (default: matched to the CAR resolution)")
    p.add_argument("--lmax", type=int,
                   help="harmonic band limit (default: the lower of the source's and the target's own)")
    p.add_argument("--ordering", default="RING", choices=("RING", "NEST"), help="HEALPix target ordering")
    p.add_argument("--coord", default="equatorial", choices=("equatorial", "galactic"),
                   help="frame of the target map")
    p.set_defaults(func=_cmd_convert)

    p = progressive(rooted(sub.add_parser(
        "materialize", help="store the maps computed on read (tsz, cib, radio at every frequency, the "
                            "totals) as ordinary arrays, for plain zarr clients")))
    p.add_argument("--seeds", "--seed", dest="seeds", required=True, help="e.g. 0 or 0-9")
    p.add_argument("--release", default="mmdl")
    p.add_argument("--force", action="store_true", help="rewrite groups already materialised")
    p.set_defaults(func=_cmd_materialize)

    p = rooted(sub.add_parser("verify", help="check every stored shard against its checksums; exit 1 "
                                             "listing the bad products"))
    p.add_argument("--seeds", help="only these seeds, e.g. 0-9")
    p.add_argument("--release", help="only this release")
    p.set_defaults(func=_cmd_verify)

    p = rooted(sub.add_parser("clean", help="remove staging left by killed writers"))
    p.add_argument("--all", action="store_true",
                   help="also staging from writers on other hosts (only when no writer runs anywhere)")
    p.set_defaults(func=_cmd_clean)

    p = progressive(rooted(sub.add_parser(
        "mock", help="draw mock S10-like skies into the store (release 'mock') or S10 files")))
    p.add_argument("--seeds", default="0", help="seeds: 0-9 or 1,5,7 (default 0)")
    p.add_argument("--res", type=float, default=4.0, help="CAR resolution [arcmin] (default 4)")
    p.add_argument("--lmax", type=int, help="band limit of the smooth maps (default 5000 / res)")
    p.add_argument("--release", default="mock")
    p.add_argument("--s10", help="also write the S10 layout (HEALPix Jy/sr, catalogues) into this directory")
    p.add_argument("--no-store", action="store_true", help="do not write into the store")
    p.add_argument("--source-scale", type=float, default=1.0,
                   help="scale the CIB and radio source densities (< 1: fewer sources, for quick looks)")
    p.add_argument("--force", action="store_true")
    p.set_defaults(func=_cmd_mock)

    p = progressive(sub.add_parser("prepare",
                                   help="S10 files or mock skies -> a primary patch dataset (Zarr)"))
    p.add_argument("--s10", help="directory with the S10 files (LAMBDA layout)")
    p.add_argument("--mock-seeds", help="mock sky seeds instead of S10: 0-3")
    p.add_argument("--out", required=True, help="the dataset, a .zarr path")
    p.add_argument("--res", type=float, default=0.5, help="CAR resolution [arcmin] (paper 0.5)")
    p.add_argument("--lmax", type=int, help="harmonic band limit (default 5000 / res: 10000 at 0.5')")
    p.add_argument("--tile", type=int, default=128)
    p.add_argument("--dec-max", type=float, default=10.0, help="|dec| limit of the patch band [deg]")
    p.add_argument("--counts", default="200000,30000,30000", help="TRAIN,VALIDATION,TEST patches")
    p.add_argument("--rotations", type=int, default=25, help="use the first N of the 25 rotations")
    p.add_argument("--nside", type=int, help="expected nside of the S10 maps (checked)")
    p.add_argument("--full-sky-catalogs", action="store_true",
                   help="the catalogues cover the full sky (default: one octant, replicated as S10's)")
    p.add_argument("--seed", type=int, default=0, help="seed of the patch positions")
    p.set_defaults(func=_cmd_prepare)

    p = sub.add_parser("train", help="train the networks: the paper's three steps (docs/training.md)")
    p.add_argument("--config", required=True, help="recipe TOML (keys of mmdl.train.recipe.RecipeConfig)")
    p.add_argument("--step", default="all", choices=("1", "2", "3", "all"))
    p.add_argument("--dir", default="training", help="recipe directory (checkpoints, logs, products)")
    p.add_argument("--model", help="write a model directory here after step 3")
    p.add_argument("--name", default="model")
    p.add_argument("--trained-on", default="unspecified", help="what the training sky was (recorded)")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("calibrate",
                       help="transfer functions and source tables of a model (into its directory)")
    p.add_argument("--model", required=True, help="model directory or name")
    p.add_argument("--preset", default="demo", help="the preset whose geometry the model runs at")
    p.add_argument("--seeds", default="300-302", help="calibration realizations (default 300-302)")
    p.add_argument("--work", default="calibration-work", help="root for the calibration runs")
    p.add_argument("--s10", metavar="DIR",
                   help="calibrate against the S10 sky in this directory (default: fresh mock skies)")
    p.add_argument("--no-mixing", action="store_true",
                   help="only the paper's corrections (1-D transfer functions for ksz and tsz; "
                        "no kappa mixing, no tSZ pixel table, no source modulation)")
    p.add_argument("--no-modulation", action="store_true",
                   help="no source modulation of cib, radio and the tSZ decrement (the rest as without it)")
    p.add_argument("--modulation-passes", type=_positive_int, default=3,
                   help="passes of the source modulation, each fitted to the maps the previous ones made "
                        "(default 3)")
    p.add_argument("--per-pixel-sources", action="store_true",
                   help="fit the source tables and the tSZ modulation's tables to fluxes per CAR "
                        "pixel, as before session 9 (default: source fluxes gathered per tile pixel, "
                        "mmdl.sky.sources.gather_cells, and tSZ tables per steradian: one table for "
                        "every declination)")
    p.add_argument("--mix-beta-bound", type=float, default=2.0,
                   help="bound on the kappa mixing's and the source modulation's gain on the network's "
                        "map or contrast, 0 <= beta <= BOUND (default 2)")
    p.set_defaults(func=_cmd_calibrate)

    p = sub.add_parser("model", help="model directories: import the reference networks")
    msub = p.add_subparsers(dest="model_command", required=True)
    p = msub.add_parser(
        "import-cosmikyu", help="build a model directory from the reference code's checkpoints and files",
        description="Build a model directory (format cosmikyu) from the files the reference code "
                    "dwhan89/cosmikyu publishes in resources/ (the .pt files by `git lfs pull`): "
                    "generator_6.pt (PIXGAN), generator_13.pt (VAEGAN), "
                    "033021_mlsims_transf_1dspec_final.npz and 033021_mlsims_transf_2dspec_final.npz "
                    "(transfer functions), 281220_logz_normalization_info_validation.npz (normalisation). "
                    "Each is checked strictly (every state-dict key and shape, the transfer functions "
                    "against the paper grid) before anything is written; model.json records their "
                    "sha256. Give --from DIR (the files there or in DIR/pixgan and DIR/vaegan, as in "
                    "resources/), or each file; a file given overrides --from's. See docs/networks.md.")
    p.add_argument("--from", dest="from_dir", metavar="DIR",
                   help="directory with the reference files (e.g. a cosmikyu clone's resources/)")
    p.add_argument("--pixgan", metavar="FILE", help="generator_6.pt: the PIXGAN state dict")
    p.add_argument("--vaegan", metavar="FILE", help="generator_13.pt: the VAEGAN state dict")
    p.add_argument("--transfer-1d", dest="transfer_1d", metavar="FILE",
                   help="033021_mlsims_transf_1dspec_final.npz")
    p.add_argument("--transfer-2d", dest="transfer_2d", metavar="FILE",
                   help="033021_mlsims_transf_2dspec_final.npz (pickled dicts: unpickled, so name a copy "
                        "you trust)")
    p.add_argument("--normalization", metavar="FILE",
                   help="281220_logz_normalization_info_validation.npz (pickled dicts, likewise)")
    p.add_argument("--no-transfer-2d", action="store_true",
                   help="leave the 2-D transfer function out (it is for the 0.5' grid only: use this for a "
                        "preset at another resolution; model.json records it)")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="the model directory to write; name it paper inside $MMDL_MODELS for --preset paper")
    p.add_argument("--name", default="paper", help="the model's name in model.json (default paper)")
    p.add_argument("--force", action="store_true", help="replace a model already in --out")
    p.set_defaults(func=_cmd_model_import_cosmikyu)

    p = rooted(sub.add_parser("report",
                              help="validation figures and HTML page of a realization against a reference"))
    p.add_argument("--seed", type=int, default=0, help="the realization to validate")
    p.add_argument("--release", default=None, help="its release (default mmdl)")
    p.add_argument("--reference", help="RELEASE:SEED to compare with, e.g. mock:0 (default: none)")
    p.add_argument("--seeds", help="seeds for the realization-scatter figure, e.g. 0-19")
    p.add_argument("--out", default=None, help="output directory (default report-<release>-<seed>)")
    p.add_argument("--frequency", type=int, default=148,
                   help="frequency of tsz/cib/radio [GHz] (default 148)")
    p.add_argument("--lmax", type=int, help="spectra band limit (default: 1250 at 4', 10000 at 0.5')")
    p.add_argument("--bispectrum-lmax", type=int, default=1000,
                   help="band limit of the bispectra (default 1000)")
    p.set_defaults(func=_cmd_report)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileExistsError, FileNotFoundError) as err:
        print(f"mmdl: error: {_error_text(err)}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
