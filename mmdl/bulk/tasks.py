"""The dask task of a bulk job: one stage (or one tile-row band) of one seed, run on a worker.

A task ships only the realization's spec (``Realization.spec``: preset values and paths), reads and
writes files under the root (a filesystem shared by the workers) and returns a small record; before
committing the products it checks that the job still holds the seed's lease.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from distributed import get_worker

from mmdl.pipeline.lease import LeaseLost, read_holder
from mmdl.pipeline.process import peak_rss_gb, reset_peak_rss, set_threads, tune_allocator, worker_share
from mmdl.pipeline.run import STAGES, from_spec


def stage_task(spec: str, stage: str, band: int | None = None, threads=None, force: bool = False,
               lease=None) -> dict:
    """One stage (or, for ``stage="band"``, one band) of one seed, as a dask task.

    ``threads``: {worker address: library threads} (see ``mmdl.bulk.cluster.worker_threads``; a
    worker missing from it gets its host's cores over its threads) or one count; ``lease``: (path,
    token) of the seed's lease, checked before the products are committed. Writes into the work
    directory and the store; returns a small record (seconds, peak RSS of the task [GiB], tiles,
    worker)."""
    try:
        worker = get_worker()
    except ValueError:  # not in a dask worker
        worker = None
    n = worker_share(threads)
    real = from_spec(spec)
    tune_allocator()
    set_threads(real.threads or n)
    reset_peak_rss()
    t0 = time.perf_counter()
    rec = {"seed": real.seed, "stage": stage, "band": band, "tiles": 0}
    if stage == "band":
        out = real.run_band(band, real.threads or n)
        rec["tiles"] = 0 if out.get("skipped") else out.get("tiles", 0)
    elif stage == "products":
        check = None if lease is None else lease_check(real.seed, Path(lease[0]), lease[1])
        rec["path"] = str(real.run_stage("products", force=force, before_commit=check))
    elif stage in STAGES and stage != "bands":
        real.run_stage(stage)
    else:
        valid = ", ".join(s for s in STAGES if s != "bands")
        raise ValueError(f"unknown stage {stage!r}; valid: band, {valid}")
    rec.update(seconds=time.perf_counter() - t0, peak_rss_gb=peak_rss_gb(),
               worker=worker.address if worker is not None else None, pid=os.getpid())
    return rec


def lease_check(seed: int, path: Path, token: str):
    """A ``before_commit`` callable: raises :class:`LeaseLost` unless the lease file at ``path``
    still holds ``token`` (the job that submitted the task still owns the seed)."""

    def check():
        holder = read_holder(path)
        if not holder or holder.get("token") != token:
            raise LeaseLost(f"seed {seed}: the lease was taken over by another job; not committing")

    return check
