"""Benchmark the maps computed on read (issue 18 item 4) on a synthetic full-sky realization.

1. the products stage, base fields only (8 maps) vs materialised (the 29 too), the same run
   alternated, medians of ``--repeats``: the stage's own writes (``write_base`` and
   ``write_frequency_maps`` shard by shard into a ``GroupWriter``, commit, catalogue record) from
   in-memory 148 GHz maps, without the upstream stages;
2. the bytes on disk of one realization's group, base-only vs materialised;
3. a cutout (``--box`` degrees) of a map computed on read vs the same map stored, through
   ``mmdl.open_product`` + ``mmdl.cutout``, freshly opened each time, alternated, medians of 7:
   tsz at 90 GHz, radio and cib at 90 GHz and cib at 350 GHz (spectral indices drawn per index
   block the box covers: the first two and all five rows of normals), total at 90 GHz (five maps
   read, cib and radio drawn); beside them a base-only group with the record of groups written
   before index blocks (draws keyed by store chunk: the whole chunk drawn).

The inputs: smooth Gaussian fields (kappa, ksz, tsz, cmb T/Q/U: white noise smoothed over ~10
pixels, scaled to their usual amplitudes) and source maps (CIB: a flux in every pixel, as the
networks make it; radio: ``--radio-density`` of the pixels), the demo preset's derivation (mmdl
tables, full mode, the flux cut at 148 GHz only).

Usage: ``python scripts/bench_derived.py [--res 4] [--repeats 3] [--workdir DIR]``; at 4' ~1 GB of
memory and ~1 GB of disk. Prints Markdown for docs/performance.md.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter

import mmdl
from mmdl import products
from mmdl.catalog import commit
from mmdl.geometry import fullsky_geometry
from mmdl.pipeline.products import FULL, fixed_parts, write_base, write_frequency_maps
from mmdl.readers.derived import BASE_OF, DERIVATION_ATTR, derivation_record, index_block
from mmdl.store import GroupWriter, MapGeometry, group_path

SEED = 0


def synthetic_inputs(shape, radio_density: float) -> dict:
    """The 148 GHz maps and the CMB of one synthetic realization (component -> float32 array)."""
    rng = np.random.default_rng(1)

    def smooth(amplitude):
        m = gaussian_filter(rng.standard_normal(shape, np.float32), 10, mode="wrap")
        return (m * np.float32(amplitude / m.std())).astype(np.float32)

    cib = rng.lognormal(0.0, 1.0, shape).astype(np.float32)
    radio = ((rng.random(shape) < radio_density) * rng.lognormal(2.0, 1.0, shape)).astype(np.float32)
    return {"kappa": smooth(0.05), "ksz": smooth(3.0), "tsz": -np.abs(smooth(10.0)),
            "cmb": np.stack([smooth(100.0), smooth(3.0), smooth(3.0)]), "cib": cib, "radio": radio}


def stage(root: Path, inputs: dict, geom: MapGeometry, materialize: bool, chunk_keys: bool = False) -> float:
    """Seconds of one products stage into ``root`` (base-only or materialised; ``chunk_keys``: the
    derivation record of groups written before index blocks, draws keyed by store chunk)."""
    fixed = [c for c in products.COMPONENTS if c not in FULL]
    names = [*fixed, *products.BASE, *(FULL if materialize else [])]
    derivation = derivation_record(SEED, "mmdl", "full", None, index_block(geom))
    if chunk_keys:
        del derivation["index_block"]
    t0 = time.perf_counter()
    writer = GroupWriter(root, "mmdl", SEED, geom, attrs={DERIVATION_ATTR: derivation}, components=names,
                         overwrite=True)
    for sl in geom.shard_slices():
        rows = {name: m[..., sl[0], :] for name, m in inputs.items()}
        write_base(writer, rows, sl[0])
        if materialize:
            base = {comp: rows[comp] for comp in BASE_OF}
            write_frequency_maps(writer, base, fixed_parts(rows), geom, sl[0], derivation)
    writer.commit()
    commit(root, "mmdl", SEED, "car", components=list(products.COMPONENTS))
    return time.perf_counter() - t0


def disk_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def cutout_seconds(root: Path, comp: str, nu: int, box) -> float:
    t0 = time.perf_counter()
    np.asarray(mmdl.cutout(mmdl.open_product(SEED, comp, nu, root=root), box=box).values)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=float, default=4.0, help="CAR resolution [arcmin] (default 4)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--radio-density", type=float, default=0.02)
    ap.add_argument("--box", type=float, nargs=4, default=(10.0, 20.0, -5.0, 5.0),
                    metavar=("RA0", "RA1", "DEC0", "DEC1"), help="cutout box [deg] (default 10 x 10 deg)")
    ap.add_argument("--workdir", help="where the stores go (default: a temporary directory)")
    args = ap.parse_args()
    shape, wcs = fullsky_geometry(args.res)
    geom = MapGeometry.car(shape, wcs)
    inputs = synthetic_inputs(shape, args.radio_density)
    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench-derived-"))
    roots = {"base": work / "base", "mat": work / "mat"}
    times = {"base": [], "mat": []}
    for _ in range(args.repeats):
        for kind, root in roots.items():
            times[kind].append(stage(root, inputs, geom, kind == "mat"))
    roots["chunk"] = work / "chunk"
    stage(roots["chunk"], inputs, geom, False, chunk_keys=True)
    t_base, t_mat = statistics.median(times["base"]), statistics.median(times["mat"])
    size = {kind: disk_bytes(group_path(roots[kind], "mmdl", SEED, "car")) for kind in times}
    print(f"{args.res:g}' full sky, {shape[0]} x {shape[1]} pixels, {geom.chunks()} chunks; "
          f"medians of {args.repeats}\n")
    print("| | base fields only (8 maps stored) | materialised (29 + base) | ratio |")
    print("|---|---|---|---|")
    print(f"| products stage [s] | {t_base:.2f} | {t_mat:.2f} | {t_mat / t_base:.2f}x |")
    print(f"| bytes on disk per realization | {size['base'] / 1e6:.0f} MB | {size['mat'] / 1e6:.0f} MB | "
          f"{size['mat'] / size['base']:.2f}x |")
    print(f"\ncutout {args.box} [deg], medians of 7 (fresh open each time)\n")
    print("| map | computed on read [ms] | stored [ms] | ratio | on read, draws keyed by chunk [ms] "
          "| ratio |")
    print("|---|---|---|---|---|---|")
    for comp, nu in (("tsz", 90), ("radio", 90), ("cib", 90), ("cib", 350), ("total", 90)):
        got = {kind: [] for kind in roots}
        for _ in range(7):
            for kind, root in roots.items():
                got[kind].append(cutout_seconds(root, comp, nu, args.box))
        t = {kind: statistics.median(v) for kind, v in got.items()}
        print(f"| {comp}_{nu:03d} | {t['base'] * 1e3:.1f} | {t['mat'] * 1e3:.1f} "
              f"| {t['base'] / t['mat']:.2f}x | {t['chunk'] * 1e3:.1f} | {t['chunk'] / t['mat']:.2f}x |")
    if not args.workdir:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
