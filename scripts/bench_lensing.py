"""Benchmark one lensing call (``mmdl.pipeline.cmb.lens_rows_pixell`` / ``lens_rows_ducc0``) per
band size: wall and CPU time and peak RSS, each call in a fresh process.

A full 0.5' sky does not fit a shared session, so the script lenses bands of equatorial rows of the
full-sky CAR geometry at ``--res`` (default 0.5', lmax 10000: the paper preset) and fits, per
backend, time and memory = fixed + per-row over the band sizes measured; the full sky's time is
projected from the fit at the band size ``lens_band_rows`` gives. The alm (T, E, B from the mmdl
spectra, phi from the mmdl kappa spectrum) are drawn in the child before the clock starts; the
baseline RSS (interpreter and alm) is reported beside the call's own peak (VmHWM, reset before
the call through /proc/self/clear_refs).

``stage:ROWS`` runs the pipeline's whole lensing instead (``mmdl.pipeline.cmb.lensed_cmb``, ducc0):
the full sky in calls of ROWS rows into an uncompressed zarr work array on disk (``--tmp``), as the
cmb stage does it, each call's output released before the next, the deflection's Legendre
coefficients in a work array beside it; its peak RSS is the stage's, less the corrected kappa's alm
(which the child draws from the mmdl kappa spectrum instead). ``stage-rings:ROWS`` is the same with
the deflection synthesised on each call's rows (the route before session 14).

``deflection:ROWS`` and ``deflection-rings:ROWS`` time only the deflection grad phi on ROWS rows
about the equator (21600: the 0.5' sky), by the two routes of ``lensed_cmb``, in sub-bands of
``DEFLECT_ROWS`` mirrored rows.

Usage: ``python scripts/bench_lensing.py [--res 0.5] [--lmax 10000] [--runs pixell:150,pixell:300,
ducc0:300,ducc0:1200,ducc0:1200:1e-7,stage:7257,stage-rings:7257] [--tmp DIR] [--profile]``
(backend:rows[:epsilon]; ``--profile`` prints each call's cProfile by own time, to separate ducc0's
calls from the rest).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import numpy as np

CHILD = """
import json, sys, tempfile, time
from pathlib import Path
import numpy as np
from pixell import curvedsky, enmap
from mmdl.pipeline import cmb
from mmdl.pipeline.workdir import WorkDir
from mmdl.sky.spectra import kappa_spectrum
cfg = json.loads(sys.argv[1])
lmax = cfg["lmax"]
shape, wcs = enmap.fullsky_geometry(res=np.deg2rad(cfg["res"] / 60), variant="fejer1")
kalm = curvedsky.rand_alm(kappa_spectrum("mmdl", lmax), seed=1).astype(np.complex128)
if cfg["backend"].startswith("stage"):  # the whole lensing into a work array on disk
    tmp = tempfile.TemporaryDirectory(dir=cfg["tmp"])
    work = WorkDir(Path(tmp.name), {}, ("cmb",))
    out = work.array("cmb", (3,) + tuple(shape))
    route = "rings" if cfg["backend"] == "stage-rings" else "legendre"
    leg = None
    if route == "legendre":
        leg = work.array("deflection_leg", (2, shape[0], lmax + 1), dtype="complex64")
else:
    ell = np.arange(lmax + 1.0)
    to_phi = np.zeros(lmax + 1)
    to_phi[1:] = 2 / (ell[1:] * (ell[1:] + 1))
    phi = curvedsky.almxfl(kalm, to_phi)
    teb = cmb.unlensed_teb(1, lmax)
    if cmb.LENS_PRECISION.get(cfg["backend"], "single") == "single":  # the alm as lensed_cmb holds them
        phi, teb = phi.astype(np.complex64), teb.astype(np.complex64)
    del kalm, to_phi
y0 = shape[0] // 2 - cfg["rows"] // 2  # about the equator: rows and their mirrors, as the pipeline's bands
open("/proc/self/clear_refs", "w").write("5")  # resets the peak RSS (VmHWM) to the current RSS
status = lambda key: int(next(l for l in open("/proc/self/status") if l.startswith(key)).split()[1]) * 1024
base = status("VmRSS")
if cfg["profile"]:  # where the call's time goes, to stderr (cProfile sees ducc0's calls as built-ins)
    import cProfile, pstats
    profile = cProfile.Profile()
    profile.enable()
def deflection(rows, legendre):  # grad phi on the rows, sub-band by sub-band, as lens_rows_ducc0 does
    from mmdl.geometry.harmonics import car_rings, mirror_order
    order = mirror_order(rows, shape[0])
    span = (int(rows[0]), int(rows[-1]) + 1)
    leg = (cmb.deflection_legendre(phi, lmax, shape, wcs, span), span[0]) if legendre else None
    for i in range(0, len(order), cmb.DEFLECT_ROWS):
        sub = order[i:i + cmb.DEFLECT_ROWS]
        cmb.ring_deflection(phi, lmax, car_rings(shape, wcs, sub)[0], sub, leg)
w, c = time.perf_counter(), time.process_time()
if cfg["backend"].startswith("deflection"):
    deflection(np.arange(y0, y0 + cfg["rows"]), cfg["backend"] == "deflection")
elif cfg["backend"].startswith("stage"):
    cmb.lensed_cmb(1, kalm, shape, wcs, lmax, out=out, band_rows=cfg["rows"], backend="ducc0", deflection=leg,
                   route=route)
elif cfg["backend"] == "pixell":
    cmb.lens_rows_pixell(phi, teb, lmax, shape, wcs, y0, y0 + cfg["rows"])
else:
    cmb.lens_rows_ducc0(phi, teb, lmax, shape, wcs, np.arange(y0, y0 + cfg["rows"]), epsilon=cfg["epsilon"])
wall, cpu = time.perf_counter() - w, time.process_time() - c
peak = status("VmHWM")
if cfg["profile"]:
    profile.disable()
    pstats.Stats(profile, stream=sys.stderr).sort_stats("tottime").print_stats(12)
print(json.dumps({"wall": wall, "cpu": cpu, "base": base, "peak": peak, "ny": int(shape[0]),
                  "nx": int(shape[1])}))
"""


def run(cfg: dict) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, json.dumps(cfg)], capture_output=True, text=True,
                         check=False)
    if out.returncode:
        raise RuntimeError(f"{cfg}: exit {out.returncode}\n{out.stderr[-3000:]}")
    if cfg["profile"]:
        print(out.stderr, file=sys.stderr)
    return cfg | json.loads(out.stdout.strip().splitlines()[-1])


def fit(rows, values):
    """(fixed, per row) of a straight line through (rows, values)."""
    slope, fixed = np.polyfit(rows, values, 1) if len(set(rows)) > 1 else (values[0] / rows[0], 0.0)
    return fixed, slope


def main() -> None:
    from mmdl.pipeline.cmb import LENS_EPSILON, lens_band_rows

    ap = argparse.ArgumentParser()
    ap.add_argument("--res", type=float, default=0.5)
    ap.add_argument("--lmax", type=int, default=10000)
    ap.add_argument("--runs", default="pixell:150,pixell:300,ducc0:300,ducc0:1200,ducc0:1200:1e-7")
    ap.add_argument("--tmp", default=None, help="directory for the stage runs' work array (default: $TMPDIR)")
    ap.add_argument("--profile", action="store_true", help="print each call's cProfile (own time) to stderr")
    args = ap.parse_args()
    results = []
    print("| backend | rows | epsilon | wall [s] | CPU [s] | base RSS [GB] | peak RSS [GB] "
          "| B/pixel over base |")
    print("|---|---|---|---|---|---|---|---|")
    for spec in args.runs.split(","):
        backend, rows, *eps = spec.split(":")
        ducc0_run = backend.startswith(("stage", "deflection"))
        epsilon = float(eps[0]) if eps else LENS_EPSILON["ducc0" if ducc0_run else backend]
        r = run({"backend": backend, "rows": int(rows), "epsilon": epsilon, "res": args.res,
                 "lmax": args.lmax, "tmp": args.tmp, "profile": args.profile})
        results.append(r)
        per_pixel = (r["peak"] - r["base"]) / (r["rows"] * r["nx"])
        print(f"| {backend} | {r['rows']} | {epsilon:g} | {r['wall']:.1f} | {r['cpu']:.1f} "
              f"| {r['base'] / 1e9:.2f} | {r['peak'] / 1e9:.2f} | {per_pixel:.0f} |", flush=True)
    ny, nx = results[0]["ny"], results[0]["nx"]
    print(f"\nfit per backend (default epsilon), projected full sky ({ny} rows):")
    for backend in dict.fromkeys(r["backend"] for r in results if r["backend"] in LENS_EPSILON):
        rs = [r for r in results if r["backend"] == backend and r["epsilon"] == LENS_EPSILON[backend]]
        rows = [r["rows"] for r in rs]
        cpu0, cpu1 = fit(rows, [r["cpu"] for r in rs])
        wall0, wall1 = fit(rows, [r["wall"] for r in rs])
        mem0, mem1 = fit(rows, [r["peak"] for r in rs])
        band = min(lens_band_rows(nx, backend), ny)
        calls = -(-ny // band)
        print(f"- {backend}: fixed {cpu0:.0f} CPU-s + {cpu1 * 1000:.1f} CPU-ms/row ({wall0:.0f} s + "
              f"{wall1 * 1000:.1f} ms/row wall); memory {mem0 / 1e9:.2f} GB + {mem1 / nx:.0f} B/pixel; "
              f"{band} rows/call -> {calls} calls, peak {(mem0 + mem1 * band) / 1e9:.1f} GB, full sky "
              f"{calls * cpu0 + ny * cpu1:.0f} CPU-s, {calls * wall0 + ny * wall1:.0f} s wall")


if __name__ == "__main__":
    main()
