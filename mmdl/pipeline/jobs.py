"""Bulk generation: many seeds on a dask cluster, resumable, idempotent, safe beside other jobs.

:func:`run_job` is the driver. For each seed of the job, in order:

1. committed already (the CAR group is in the store) -> skipped (with ``force``: only when it was
   committed after this job started, e.g. by a concurrent job);
2. take the seed's lease (``mmdl.pipeline.lease``); held by a live job -> deferred and polled until
   that job commits it (skipped) or dies (its stale lease is broken and the seed taken over);
3. remove what killed writers left for this seed (staging groups, half-written work files) and
   resume at the first incomplete stage of its work directory;
4. submit its stages as dask tasks (``mmdl.pipeline.run.stage_task``): kappa, one task per tile-row
   band (in parallel), stitch, corrections, cmb, products (written, verified, committed). Tasks
   read and write files (a filesystem shared by the workers) and return small records; dask
   retries a failed task ``retries`` times; a seed whose task still fails is resumed once more
   (``seed_attempts``; the last attempt starts afresh, discarding its work files), then reported as
   failed while the other seeds go on.

Seeds run in parallel up to the number of worker threads and the memory budget (workers' memory
limits / one seed's heaviest task); earlier seeds have priority. The driver holds the leases and
refreshes their heartbeats, writes the work directories' state, shows the progress, and writes a
JSON-lines job log (``<root>/logs/``): a ``start`` record, one ``seed`` record per seed (status,
seconds, per-stage seconds and peak RSS, tiles, attempts, error) and an ``end`` record.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time
import uuid
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path

from mmdl.pipeline.lease import (
    DEFAULT_TIMEOUT,
    Heartbeat,
    Lease,
    fs_now,
    lease_path,
    read_holder,
    stale_reason,
)
from mmdl.pipeline.run import STAGES, Realization, stage_task
from mmdl.store import DEFAULT_RELEASE, STAGING, clean_seed_staging, group_path, root_dir

STATUSES = ("committed", "skipped", "failed", "held")  # held: left to another live job (wait_held=False)


@dataclass
class SeedResult:
    seed: int
    status: str  # committed | skipped | failed | held
    seconds: float = 0.0
    stages: dict = field(default_factory=dict)  # stage -> {seconds, task_seconds, peak_rss_gb, tasks, resumed}
    peak_rss_gb: float = 0.0
    tiles: int = 0
    attempts: int = 0
    error: str | None = None
    path: str | None = None
    note: str | None = None


@dataclass
class JobSummary:
    job: str
    results: dict = field(default_factory=dict)  # seed -> SeedResult
    seconds: float = 0.0
    tiles: int = 0
    log: str | None = None
    cluster: str | None = None
    dashboard: str | None = None

    def count(self, status: str) -> int:
        return sum(r.status == status for r in self.results.values())

    @property
    def failed(self) -> list[int]:
        return sorted(s for s, r in self.results.items() if r.status == "failed")

    def seeds_per_hour(self) -> float:
        return 3600 * self.count("committed") / self.seconds if self.seconds else 0.0

    def tiles_per_second(self) -> float:
        return self.tiles / self.seconds if self.seconds else 0.0

    def table(self) -> str:
        held = f", {self.count('held')} left to other jobs" if self.count("held") else ""
        lines = [(f"job {self.job}: {self.count('committed')} committed, {self.count('skipped')} skipped "
                 f"(already committed), {self.count('failed')} failed{held}, in {self.seconds:.1f} s")]
        if self.count("committed"):
            lines.append(f"  {self.seeds_per_hour():.1f} seeds/hour, {self.tiles_per_second():.1f} tiles/s end to end")
        done = [r for r in self.results.values() if r.status == "committed"]
        if done:
            mean = sum(r.seconds for r in done) / len(done)
            peak = max(r.peak_rss_gb for r in done)
            lines.append(f"  per seed: {mean:.1f} s from start to commit (mean), peak task RSS {peak:.2f} GB")
        for seed in self.failed:
            r = self.results[seed]
            lines.append(f"  seed {seed} FAILED after {r.attempts} attempt(s): {r.error}")
        if self.log:
            lines.append(f"  job log: {self.log}")
        return "\n".join(lines)


class JobLog:
    """JSON lines, one record per event, flushed as written (readable while the job runs)."""

    def __init__(self, path: Path | None):
        self.path = Path(path) if path else None
        if self.path:
            self.path.parent.mkdir(parents=True, exist_ok=True)

    def write(self, event: str, **record) -> None:
        if not self.path:
            return
        record = {"event": event, "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **record}
        with open(self.path, "a") as fh:  # one line per append: whole lines even if the job is killed
            fh.write(json.dumps(record, default=str) + "\n")


def read_log(path) -> list[dict]:
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def default_log_path(root) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return root_dir(root) / "logs" / f"generate-{stamp}-{socket.gethostname()}-{os.getpid()}.jsonl"


def _duration(seconds: float) -> str:
    """'1d 02:03:04', '02:03:04'."""
    d, rest = divmod(int(seconds), 86400)
    return (f"{d}d " if d else "") + time.strftime("%H:%M:%S", time.gmtime(rest))


class Progress:
    """A live line (tqdm when interactive): seeds done/running/failed, held by other jobs, tiles/s, ETA;
    plus one printed line per finished seed."""

    def __init__(self, total: int, enabled: bool = True, stream=None):
        self.total, self.enabled = total, enabled
        self.stream = stream or sys.stderr
        self.bar = None
        if enabled and getattr(self.stream, "isatty", lambda: False)():
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="seed", file=self.stream, dynamic_ncols=True,
                            bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} seeds [{elapsed}{postfix}]")

    def line(self, text: str) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def update(self, done: int, running: int, failed: int, held: int, tiles_per_s: float, eta_s: float | None):
        if self.bar is None:
            return
        self.bar.n = done
        eta = "?" if eta_s is None else _duration(eta_s)
        self.bar.set_postfix_str(f"running {running}, failed {failed}, held elsewhere {held}, "
                                 f"{tiles_per_s:.1f} tiles/s, ETA {eta}", refresh=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


class _SeedRun:
    """The driver's view of one seed in flight."""

    def __init__(self, real: Realization, lease: Lease, order: int):
        self.real, self.lease, self.order = real, lease, order
        self.seed = real.seed
        self.spec = real.spec()
        self.pending = real.pending()
        self.resumed = [s for s in STAGES if s not in self.pending]
        self.futures: set = set()
        self.records: list[dict] = []
        self.stage_t0 = 0.0
        self.t0 = time.perf_counter()
        self.attempts = 1
        self.result = SeedResult(self.seed, "running")
        for s in self.resumed:
            self.result.stages[s] = {"resumed": True}


def run_job(seeds, preset="demo", root=None, model=None, client=None, *, kappa=None, patch=None,
            skip_vaegan: bool = False, release: str = DEFAULT_RELEASE, threads: int | None = None,
            force: bool = False, retries: int = 2, seed_attempts: int = 2, seed_memory: float | None = None,
            memory_budget: float | None = None, max_in_flight: int | None = None,
            lease_timeout: float = DEFAULT_TIMEOUT, heartbeat: float | None = None, log=True,
            progress: bool = True, wait_held: bool = True, poll: float = 2.0, cluster: str | None = None,
            job_id: str | None = None) -> JobSummary:
    """Generate ``seeds`` on the dask ``client`` (see the module doc); returns a :class:`JobSummary`.

    ``log``: True (``<root>/logs/generate-...jsonl``), a path, or False. ``seed_memory``: bytes of one
    seed's heaviest task (default: ``Realization.memory_estimate``); ``memory_budget``: bytes for all
    seeds in flight (default: 80 % of the workers' memory limits). ``lease_timeout``: seconds after
    which a lease whose heartbeat stopped is stale. ``wait_held``: wait for seeds other jobs are
    working on (they are committed there, or taken over when that job dies)."""
    from mmdl.catalog import _record_path, commit
    from mmdl.pipeline.cluster import dashboard_link, worker_threads

    if client is None:
        raise ValueError("run_job needs a dask client (mmdl.pipeline.cluster.open_client)")
    seeds = list(dict.fromkeys(int(s) for s in seeds))
    if not seeds:
        raise ValueError("no seeds to generate")
    root = root_dir(root)
    if model is not None and Path(str(model)).exists():
        model = str(Path(model).resolve())
    if isinstance(preset, str | Path) and Path(str(preset)).is_file():
        preset = str(Path(preset).resolve())
    template = Realization(seeds[0], preset, root, model, kappa, patch, skip_vaegan, release, threads)
    template.spec()  # refuses what cannot be shipped before any work
    seed_memory = float(seed_memory or template.memory_estimate())
    job = job_id or f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    staging = root / "store" / STAGING
    staging.mkdir(parents=True, exist_ok=True)
    job_start_fs = fs_now(staging)
    t_start = time.perf_counter()

    log_path = default_log_path(root) if log is True else (Path(log) if log else None)
    jlog = JobLog(log_path)
    summary = JobSummary(job, log=str(log_path) if log_path else None, cluster=cluster,
                         dashboard=dashboard_link(client))
    show = Progress(len(seeds), progress)
    jlog.write("start", job=job, host=socket.gethostname(), pid=os.getpid(), seeds=seeds, root=str(root),
               release=release, preset=template.preset.record(), model=template.model.record(), force=force,
               cluster=cluster, dashboard=summary.dashboard, seed_memory_gb=seed_memory / 1e9,
               tiles_per_seed=len(template.bands) * (len(template.cols) if template.cols is not None
                                                    else template.tiling.cols))
    if summary.dashboard:
        show.line(f"dask dashboard: {summary.dashboard}")
    if log_path:
        show.line(f"job log: {log_path}")

    queue = deque(seeds)
    order = {s: i for i, s in enumerate(seeds)}
    active: dict[int, _SeedRun] = {}
    held: dict[int, dict] = {}
    owner: dict = {}  # future -> seed
    plan = {"workers": None, "threads": {}, "capacity": 1}

    def refresh_plan():
        info = client.scheduler_info(n_workers=-1)["workers"]
        key = frozenset(info)
        if key == plan["workers"]:
            return
        plan["workers"] = key
        plan["threads"] = worker_threads(client) if info else {}
        nthreads = sum(int(w["nthreads"]) for w in info.values())
        budget = memory_budget
        if budget is None:
            limits = [int(w.get("memory_limit") or 0) for w in info.values()]
            budget = 0.8 * sum(limits) if limits and all(limits) else None
        cap = max(1, nthreads)
        if budget:
            cap = min(cap, max(1, int(budget // seed_memory)))
        if max_in_flight:
            cap = min(cap, int(max_in_flight))
        plan["capacity"] = max(1, cap)

    def committed_now(seed: int) -> bool:
        final = group_path(root, release, seed, "car")
        if not (final / "zarr.json").is_file():
            return False
        return not force or final.stat().st_mtime >= job_start_fs - 1

    def finish(seed: int, result: SeedResult) -> None:
        summary.results[seed] = result
        rec = asdict(result)
        jlog.write("seed", job=job, **rec)
        if result.status == "committed":
            summary.tiles += result.tiles
            show.line(f"seed {seed}: committed in {result.seconds:.1f} s (peak task RSS {result.peak_rss_gb:.2f} GB"
                      f"{'; resumed, done before: ' + result.note if result.note else ''})")
        elif result.status == "failed":
            show.line(f"seed {seed}: FAILED ({result.error})")
        elif result.note:
            show.line(f"seed {seed}: skipped ({result.note})")

    def live_holder(seed: int) -> dict | None:
        holder = read_holder(lease_path(root, release, seed))
        if holder is None or stale_reason(holder, fs_now(staging), lease_timeout):
            return None
        return holder

    def skip(seed: int, note: str | None = None) -> None:
        if live_holder(seed) is None:  # nobody is finishing this seed: tidy what a killed job left
            if not _record_path(root, release, seed, "car").is_file():
                # renamed into place by a writer killed before it wrote the catalogue record
                commit(root, release, seed, "car",
                       provenance={"preset": template.preset.name, "model": template.model.name})
                note = (note + "; " if note else "") + "catalogue record restored"
            real = template.for_seed(seed)
            if real.work.exists():  # left by a job killed between its commit and its cleanup
                lease = Lease.acquire(root, release, seed, job, lease_timeout)
                if lease is not None:
                    real.finish()
                    lease.release()
        finish(seed, SeedResult(seed, "skipped", note=note))

    def start(seed: int) -> bool:
        """Start a seed (True), skip it (True) or defer it as held by another job (False)."""
        if committed_now(seed):
            skip(seed)
            return True
        lease = Lease.acquire(root, release, seed, job, lease_timeout, log=show.line)
        if lease is None:
            held[seed] = read_holder(lease_path(root, release, seed)) or {}
            return False
        if committed_now(seed):  # committed by another job just before we took the lease
            lease.release()
            skip(seed, "committed by another job")
            return True
        real = template.for_seed(seed)
        clean_seed_staging(root, release, seed, "car")
        real.clean_partial()
        real._state()  # creates the work directory, or discards one of another configuration
        run = _SeedRun(real, lease, order[seed])
        beats.add(seed, lease)
        active[seed] = run
        submit_next(run)
        return True

    def submit_next(run: _SeedRun) -> None:
        while run.pending:
            stage = run.pending[0]
            refresh_plan()
            kw = {"threads": plan["threads"], "force": force, "lease": (str(run.lease.path), run.lease.token)}
            common = {"pure": False, "retries": retries, "priority": -run.order}
            run.stage_t0 = time.perf_counter()
            run.records = []
            if stage == "bands":
                todo = run.real.todo_bands()
                futs = [client.submit(stage_task, run.spec, "band", b, key=f"mmdl-band-{run.seed}-{b}-{uuid.uuid4().hex[:8]}",
                                      **kw, **common) for b in todo]
            else:
                futs = [client.submit(stage_task, run.spec, stage, key=f"mmdl-{stage}-{run.seed}-{uuid.uuid4().hex[:8]}",
                                      **kw, **common)]
            if futs:
                run.futures = set(futs)
                for f in futs:
                    owner[f] = run.seed
                return
            complete_stage(run)  # bands all saved before: nothing to submit
        done_seed(run)

    def complete_stage(run: _SeedRun) -> None:
        stage = run.pending.pop(0)
        if stage == "bands" and run.real.todo_bands():
            raise RuntimeError(f"seed {run.seed}: bands missing after the bands stage: {run.real.todo_bands()[:5]}")
        run.lease.check()
        run.real.mark_done(stage)
        recs = run.records
        run.result.stages[stage] = {"seconds": time.perf_counter() - run.stage_t0,
                                    "task_seconds": sum(r["seconds"] for r in recs),
                                    "peak_rss_gb": max((r["peak_rss_gb"] for r in recs), default=0.0),
                                    "tasks": len(recs), "resumed": False}
        run.result.tiles += sum(r.get("tiles", 0) for r in recs)
        if stage == "products" and recs:
            run.result.path = recs[-1].get("path")

    def done_seed(run: _SeedRun) -> None:
        run.real.finish()
        beats.remove(run.seed)
        run.lease.release()
        active.pop(run.seed, None)
        r = run.result
        r.status, r.seconds, r.attempts = "committed", time.perf_counter() - run.t0, run.attempts
        r.peak_rss_gb = max((s.get("peak_rss_gb", 0.0) for s in r.stages.values()), default=0.0)
        r.note = ", ".join(run.resumed) or None
        finish(run.seed, r)

    def fail(run: _SeedRun, error: str, final: bool = False) -> None:
        for f in run.futures:
            owner.pop(f, None)
        client.cancel(list(run.futures))
        run.futures = set()
        if not final and run.attempts < seed_attempts:
            run.attempts += 1
            if run.attempts == seed_attempts:  # the last attempt starts afresh: the work files may be at fault
                show.line(f"seed {run.seed}: attempt {run.attempts - 1} failed ({error}); starting it afresh")
                run.real.finish()
                run.real._state()
                run.resumed = []
                run.result.stages = {}
                run.result.tiles = 0
            else:
                show.line(f"seed {run.seed}: attempt {run.attempts - 1} failed ({error}); resuming")
                run.real.clean_partial()
            run.pending = run.real.pending()
            try:
                submit_next(run)
            except Exception as err:  # noqa: BLE001 - reported below
                fail(run, f"{type(err).__name__}: {err}", final=True)
            return
        beats.remove(run.seed)
        run.lease.release()
        active.pop(run.seed, None)
        r = run.result
        r.status, r.error, r.attempts, r.seconds = "failed", error, run.attempts, time.perf_counter() - run.t0
        finish(run.seed, r)

    def on_done(fut) -> None:
        seed = owner.pop(fut, None)
        run = active.get(seed)
        if run is None or fut not in run.futures:
            return
        run.futures.discard(fut)
        if fut.status != "finished":
            err = fut.exception() if fut.status == "error" else f"task {fut.status}"
            fail(run, f"{type(err).__name__}: {err}" if isinstance(err, BaseException) else str(err))
            return
        run.records.append(fut.result())
        if not run.futures:
            try:
                complete_stage(run)
                submit_next(run)
            except Exception as err:  # noqa: BLE001 - a seed's failure must not stop the others
                fail(run, f"{type(err).__name__}: {err}", final=True)

    last_poll = 0.0
    heartbeat_s = heartbeat or max(0.5, min(10.0, lease_timeout / 6))
    with Heartbeat(heartbeat_s) as beats:
        try:
            while queue or active or held:
                refresh_plan()
                while queue and len(active) < plan["capacity"]:
                    start(queue.popleft())
                if held and len(active) < plan["capacity"] and time.perf_counter() - last_poll >= poll:
                    last_poll = time.perf_counter()
                    for seed in sorted(held, key=order.get):
                        if len(active) >= plan["capacity"]:
                            break
                        if committed_now(seed):
                            if live_holder(seed) is None:  # the other job has finished with it
                                held.pop(seed)
                                skip(seed, "committed by another job")
                        elif start(seed):  # its holder died: taken over
                            held.pop(seed)
                    if not wait_held and not queue and not active:
                        for seed in sorted(held, key=order.get):
                            h = held.pop(seed)
                            finish(seed, SeedResult(seed, "held", note=f"held by job {h.get('job')!r}"))
                for seed in list(beats.lost):
                    beats.lost.discard(seed)
                    if seed in active:
                        fail(active[seed], "lease lost: taken over by another job", final=True)
                done = [f for f in list(owner) if f.status != "pending"]  # local states: no scheduler call
                for f in done:
                    on_done(f)
                if not done:
                    time.sleep(0.1)
                elapsed = time.perf_counter() - t_start
                n_done = sum(r.status != "failed" for r in summary.results.values())
                n_new = sum(r.status == "committed" for r in summary.results.values())
                remaining = len(seeds) - len(summary.results)
                eta = elapsed / n_new * remaining if n_new else None
                show.update(n_done, len(active), summary.count("failed"), len(held), summary.tiles / elapsed, eta)
        except BaseException:
            for run in list(active.values()):  # interrupted: leave the work dirs for a resume
                client.cancel(list(run.futures))
                beats.remove(run.seed)
                run.lease.release()
            raise
        finally:
            summary.seconds = time.perf_counter() - t_start
            show.close()
            jlog.write("end", job=job, seconds=summary.seconds, committed=summary.count("committed"),
                       skipped=summary.count("skipped"), failed=summary.failed, tiles=summary.tiles,
                       seeds_per_hour=summary.seeds_per_hour(), tiles_per_second=summary.tiles_per_second())
    return summary
