"""Bulk generation: many seeds on a dask cluster, resumable, idempotent, safe beside other jobs.

:func:`run_job` is the driver. For each seed of the job, in order:

1. committed already (the CAR group is in the store) -> skipped (with ``force``: only when it was
   committed after this job started, e.g. by a concurrent job);
2. take the seed's lease (``mmdl.pipeline.lease``); held by a live job -> deferred and polled until
   that job commits it (skipped) or dies (its stale lease is broken and the seed taken over);
3. remove what killed writers left for this seed (staging groups, half-written work files) and
   resume at the first incomplete stage of its work directory;
4. submit its stages as dask tasks (``mmdl.bulk.tasks.stage_task``): kappa, one task per tile-row
   band (in parallel), stitch, corrections, cmb, products (written, verified, committed). Tasks
   read and write files (a filesystem shared by the workers) and return small records; dask
   retries a failed task ``retries`` times; a seed whose task still fails is resumed once more
   (``seed_attempts``; the last attempt starts afresh, discarding its work files), then reported as
   failed while the other seeds go on.

Seeds run in parallel up to the number of worker threads and the memory budget (workers' memory
limits / one seed's heaviest task); earlier seeds have priority. The driver holds the leases and
refreshes their heartbeats, writes the work directories' state, shows the progress, and writes a
JSON-lines job log (``mmdl.bulk.log``, ``<root>/logs/``): a ``start`` record, one ``seed`` record
per seed (status, seconds, per-stage seconds and peak RSS, tiles, attempts, error) and an ``end``
record.
"""

from __future__ import annotations

import os
import socket
import sys
import time
import uuid
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path

from tqdm import tqdm

from mmdl.bulk.cluster import dashboard_link, worker_threads
from mmdl.bulk.log import JobLog, default_log_path, error_text
from mmdl.bulk.tasks import stage_task
from mmdl.pipeline.lease import (
    DEFAULT_TIMEOUT,
    Heartbeat,
    Lease,
    fs_now,
    lease_path,
    read_holder,
    stale_reason,
)
from mmdl.pipeline.run import STAGES, Realization, free_after
from mmdl.store import DEFAULT_RELEASE, STAGING, root_dir

STATUSES = ("committed", "skipped", "failed", "held")  # held: left to another live job (wait_held=False)


@dataclass
class SeedResult:
    seed: int
    status: str  # committed | skipped | failed | held
    seconds: float = 0.0
    # stage -> {seconds, task_seconds, peak_rss_gb, tasks, resumed}
    stages: dict = field(default_factory=dict)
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
            lines.append(f"  {self.seeds_per_hour():.1f} seeds/hour, "
                         f"{self.tiles_per_second():.1f} tiles/s end to end")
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
            self.bar = tqdm(total=total, unit="seed", file=self.stream, dynamic_ncols=True,
                            bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} seeds [{elapsed}{postfix}]")

    def line(self, text: str) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def update(self, done: int, running: int, failed: int, held: int, tiles_per_s: float,
               eta_s: float | None):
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
        self.pending = real.workdir.pending()
        self.resumed = [s for s in STAGES if s not in self.pending]
        self.futures: set = set()
        self.records: list[dict] = []
        self.stage_t0 = 0.0
        self.t0 = time.perf_counter()
        self.attempts = 1
        self.result = SeedResult(self.seed, "running")
        for s in self.resumed:
            self.result.stages[s] = {"resumed": True}


class Job:
    """One bulk job's driver (see the module doc): its state (the seeds queued, in flight and held by
    other jobs, the futures it waits on, the plan of worker threads and seeds in flight) and one
    method per step; :meth:`run` is the main loop."""

    def __init__(self, seeds: list[int], template: Realization, client, *, force: bool, retries: int,
                 seed_attempts: int, seed_memory: float | None, memory_budget: float | None,
                 max_in_flight: int | None, lease_timeout: float, heartbeat: float | None, log,
                 progress: bool, wait_held: bool, poll: float, cluster: str | None, job_id: str | None):
        self.seeds, self.template, self.client = seeds, template, client
        self.root, self.release = template.root, template.release
        self.force, self.retries, self.seed_attempts = force, retries, seed_attempts
        self.memory_budget, self.max_in_flight = memory_budget, max_in_flight
        self.lease_timeout, self.wait_held, self.poll = lease_timeout, wait_held, poll
        self.cluster = cluster
        self.seed_memory = float(seed_memory or template.memory_estimate())  # [bytes]
        self.job = job_id or f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        self.staging = self.root / "store" / STAGING
        self.staging.mkdir(parents=True, exist_ok=True)
        self.job_start_fs = fs_now(self.staging)
        self.t_start = time.perf_counter()

        self.log_path = default_log_path(self.root) if log is True else (Path(log) if log else None)
        self.jlog = JobLog(self.log_path)
        self.summary = JobSummary(self.job, log=str(self.log_path) if self.log_path else None,
                                  cluster=cluster, dashboard=dashboard_link(client))
        self.show = Progress(len(seeds), progress)

        self.queue = deque(seeds)
        self.order = {s: i for i, s in enumerate(seeds)}
        self.active: dict[int, _SeedRun] = {}
        self.held: dict[int, dict] = {}  # seed -> the lease record of the job holding it
        self.owner: dict = {}  # future -> seed
        self.workers = None  # the workers the plan was made for
        self.library_threads: dict = {}  # worker address -> library threads
        self.capacity = 1  # seeds in flight
        self.beats = Heartbeat(heartbeat or max(0.5, min(10.0, lease_timeout / 6)))  # refreshes the leases
        self.last_poll = 0.0

    # -- the main loop
    def run(self) -> JobSummary:
        """Run the job to its end (all seeds committed, skipped, failed or left to other jobs)."""
        template, summary = self.template, self.summary
        self.jlog.write("start", job=self.job, host=socket.gethostname(), pid=os.getpid(), seeds=self.seeds,
                        root=str(self.root), release=self.release, preset=template.preset.record(),
                        model=template.model.record(), force=self.force, cluster=self.cluster,
                        dashboard=summary.dashboard, seed_memory_gb=self.seed_memory / 1e9,
                        tiles_per_seed=template.n_tiles)
        if summary.dashboard:
            self.show.line(f"dask dashboard: {summary.dashboard}")
        if self.log_path:
            self.show.line(f"job log: {self.log_path}")
        with self.beats:
            try:
                while self.queue or self.active or self.held:
                    self.refresh_plan()
                    while self.queue and len(self.active) < self.capacity:
                        self.start(self.queue.popleft())
                    self.poll_held()
                    self.drop_lost()
                    if not self.collect():
                        time.sleep(0.1)
                    self.update_progress()
            except BaseException:
                self.interrupted()
                raise
            finally:
                self.end()
        return summary

    def poll_held(self) -> None:
        """Every ``poll`` seconds while there is room: skip the held seeds their jobs committed, take
        over those whose jobs died; without ``wait_held``, leave the rest to their jobs at the end."""
        room = len(self.active) < self.capacity
        if not (self.held and room and time.perf_counter() - self.last_poll >= self.poll):
            return
        self.last_poll = time.perf_counter()
        for seed in sorted(self.held, key=self.order.get):
            if len(self.active) >= self.capacity:
                break
            if self.committed_now(seed):
                if self.live_holder(seed) is None:  # the other job has finished with it
                    self.held.pop(seed)
                    self.skip(seed, "committed by another job")
            elif self.start(seed):  # its holder died: taken over
                self.held.pop(seed)
        if not self.wait_held and not self.queue and not self.active:
            for seed in sorted(self.held, key=self.order.get):
                h = self.held.pop(seed)
                self.finish(seed, SeedResult(seed, "held", note=f"held by job {h.get('job')!r}"))

    def drop_lost(self) -> None:
        """Fail the seeds whose leases the heartbeat found taken over."""
        for seed in list(self.beats.lost):
            self.beats.lost.discard(seed)
            if seed in self.active:
                self.fail(self.active[seed], "lease lost: taken over by another job", final=True)

    def collect(self) -> bool:
        """Handle the futures that have finished; False when none had."""
        done = [f for f in list(self.owner) if f.status != "pending"]  # local states: no scheduler call
        for f in done:
            self.on_done(f)
        return bool(done)

    def update_progress(self) -> None:
        """The live line: seeds done, running, failed and held elsewhere, tiles per second, ETA."""
        summary = self.summary
        elapsed = time.perf_counter() - self.t_start
        n_done = sum(r.status != "failed" for r in summary.results.values())
        n_new = sum(r.status == "committed" for r in summary.results.values())
        remaining = len(self.seeds) - len(summary.results)
        eta = elapsed / n_new * remaining if n_new else None
        self.show.update(n_done, len(self.active), summary.count("failed"), len(self.held),
                         summary.tiles / elapsed, eta)

    def interrupted(self) -> None:
        """Cancel the tasks and release the leases of the seeds in flight, leaving their work
        directories for a resume."""
        for run in list(self.active.values()):
            self.client.cancel(list(run.futures))
            self.beats.remove(run.seed)
            run.lease.release()

    def end(self) -> None:
        """The job's seconds and the log's ``end`` record."""
        summary = self.summary
        summary.seconds = time.perf_counter() - self.t_start
        self.show.close()
        self.jlog.write("end", job=self.job, seconds=summary.seconds, committed=summary.count("committed"),
                        skipped=summary.count("skipped"), failed=summary.failed, tiles=summary.tiles,
                        seeds_per_hour=summary.seeds_per_hour(), tiles_per_second=summary.tiles_per_second())

    # -- the plan and the store
    def refresh_plan(self) -> None:
        """Library threads per worker and seeds in flight, remade when the workers change."""
        info = self.client.scheduler_info(n_workers=-1)["workers"]
        key = frozenset(info)
        if key == self.workers:
            return
        self.workers = key
        self.library_threads = worker_threads(self.client) if info else {}
        nthreads = sum(int(w["nthreads"]) for w in info.values())
        budget = self.memory_budget
        if budget is None:
            limits = [int(w.get("memory_limit") or 0) for w in info.values()]
            budget = 0.8 * sum(limits) if limits and all(limits) else None
        cap = max(1, nthreads)
        if budget:
            cap = min(cap, max(1, int(budget // self.seed_memory)))
        if self.max_in_flight:
            cap = min(cap, int(self.max_in_flight))
        self.capacity = max(1, cap)

    def committed_now(self, seed: int) -> bool:
        """The seed's CAR group is in the store (with ``force``: committed since this job started)."""
        return self.template.for_seed(seed).committed(since=self.job_start_fs if self.force else None)

    def live_holder(self, seed: int) -> dict | None:
        """The lease record of the live job holding the seed, or None."""
        holder = read_holder(lease_path(self.root, self.release, seed))
        if holder is None or stale_reason(holder, fs_now(self.staging), self.lease_timeout):
            return None
        return holder

    # -- seeds
    def finish(self, seed: int, result: SeedResult) -> None:
        """Record a seed's result: the summary, the job log and its printed line."""
        self.summary.results[seed] = result
        rec = asdict(result)
        self.jlog.write("seed", job=self.job, **rec)
        if result.status == "committed":
            self.summary.tiles += result.tiles
            self.show.line(f"seed {seed}: committed in {result.seconds:.1f} s (peak task RSS "
                           f"{result.peak_rss_gb:.2f} GB"
                           f"{'; resumed, done before: ' + result.note if result.note else ''})")
        elif result.status == "failed":
            self.show.line(f"seed {seed}: FAILED ({result.error})")
        elif result.note:
            self.show.line(f"seed {seed}: skipped ({result.note})")

    def skip(self, seed: int, note: str | None = None) -> None:
        """Skip a committed seed, first tidying what a killed run left of it when nobody holds it."""
        lease = Lease.acquire(self.root, self.release, seed, self.job, self.lease_timeout)
        if lease is not None:  # nobody is finishing this seed
            try:
                tidied = self.template.for_seed(seed).tidy_committed()
            finally:
                lease.release()
            note = "; ".join(([note] if note else []) + tidied) or None
        self.finish(seed, SeedResult(seed, "skipped", note=note))

    def start(self, seed: int) -> bool:
        """Start a seed (True), skip it (True) or defer it as held by another job (False)."""
        root, release = self.root, self.release
        if self.committed_now(seed):
            self.skip(seed)
            return True
        lease = Lease.acquire(root, release, seed, self.job, self.lease_timeout, log=self.show.line)
        if lease is None:
            self.held[seed] = read_holder(lease_path(root, release, seed)) or {}
            return False
        if self.committed_now(seed):  # committed by another job just before we took the lease
            lease.release()
            self.skip(seed, "committed by another job")
            return True
        real = self.template.for_seed(seed)
        real.clean_killed()
        real.workdir.state()  # creates the work directory, or discards one of another configuration
        run = _SeedRun(real, lease, self.order[seed])
        self.beats.add(seed, lease)
        self.active[seed] = run
        self.submit_next(run)
        return True

    def submit_next(self, run: _SeedRun) -> None:
        """Submit the seed's next pending stage (its bands still missing, for ``bands``); with none
        left, the seed is done."""
        while run.pending:
            stage = run.pending[0]
            self.refresh_plan()
            kw = {"threads": self.library_threads, "force": self.force,
                  "lease": (str(run.lease.path), run.lease.token)}
            common = {"pure": False, "retries": self.retries, "priority": -run.order}
            run.stage_t0 = time.perf_counter()
            run.records = []
            if stage == "bands":
                futs = [self.client.submit(stage_task, run.spec, "band", b,
                                           key=f"mmdl-band-{run.seed}-{b}-{uuid.uuid4().hex[:8]}",
                                           **kw, **common)
                        for b in run.real.todo_bands()]
            else:
                futs = [self.client.submit(stage_task, run.spec, stage,
                                           key=f"mmdl-{stage}-{run.seed}-{uuid.uuid4().hex[:8]}",
                                           **kw, **common)]
            if futs:
                run.futures = set(futs)
                for f in futs:
                    self.owner[f] = run.seed
                return
            self.complete_stage(run)  # bands all saved before: nothing to submit
        self.done_seed(run)

    def complete_stage(self, run: _SeedRun) -> None:
        """All tasks of the seed's current stage have finished: check, mark it done, record it."""
        stage = run.pending.pop(0)
        if stage == "bands" and run.real.todo_bands():
            raise RuntimeError(f"seed {run.seed}: bands missing after the bands stage: "
                               f"{run.real.todo_bands()[:5]}")
        run.lease.check()
        run.real.workdir.mark_done(stage)
        free_after(stage, run.real.workdir)  # what no later stage reads
        recs = run.records
        run.result.stages[stage] = {"seconds": time.perf_counter() - run.stage_t0,
                                    "task_seconds": sum(r["seconds"] for r in recs),
                                    "peak_rss_gb": max((r["peak_rss_gb"] for r in recs), default=0.0),
                                    "tasks": len(recs), "resumed": False}
        run.result.tiles += sum(r.get("tiles", 0) for r in recs)
        if stage == "products" and recs:
            run.result.path = recs[-1].get("path")

    def done_seed(self, run: _SeedRun) -> None:
        """The seed is committed: remove its work directory, release its lease, record it."""
        run.real.workdir.remove()
        self.beats.remove(run.seed)
        run.lease.release()
        self.active.pop(run.seed, None)
        r = run.result
        r.status, r.seconds, r.attempts = "committed", time.perf_counter() - run.t0, run.attempts
        r.peak_rss_gb = max((s.get("peak_rss_gb", 0.0) for s in r.stages.values()), default=0.0)
        r.note = ", ".join(run.resumed) or None
        self.finish(run.seed, r)

    def fail(self, run: _SeedRun, error: str, final: bool = False) -> None:
        """A task of the seed failed: cancel its others and try the seed again (resumed; the last
        attempt afresh) while attempts remain and not ``final``, else report it as failed."""
        for f in run.futures:
            self.owner.pop(f, None)
        self.client.cancel(list(run.futures))
        run.futures = set()
        if not final and run.attempts < self.seed_attempts:
            run.attempts += 1
            failed = f"seed {run.seed}: attempt {run.attempts - 1} failed ({error})"
            if run.attempts == self.seed_attempts:  # the last attempt afresh: the work files may be at fault
                self.show.line(f"{failed}; starting it afresh")
                run.real.workdir.remove()
                run.real.workdir.state()
                run.resumed = []
                run.result.stages = {}
                run.result.tiles = 0
            else:
                self.show.line(f"{failed}; resuming")
                run.real.workdir.clean_partial()
            run.pending = run.real.workdir.pending()
            try:
                self.submit_next(run)
            except Exception as err:  # noqa: BLE001 - reported below
                self.fail(run, error_text(err), final=True)
            return
        self.beats.remove(run.seed)
        run.lease.release()
        self.active.pop(run.seed, None)
        r = run.result
        r.status, r.error, r.attempts, r.seconds = "failed", error, run.attempts, time.perf_counter() - run.t0
        self.finish(run.seed, r)

    def on_done(self, fut) -> None:
        """One of the job's futures has finished: a failure fails its seed; the last task of a stage
        completes the stage and submits the next."""
        run = self.active.get(self.owner.pop(fut, None))
        if run is None or fut not in run.futures:
            return
        run.futures.discard(fut)
        if fut.status != "finished":
            err = fut.exception() if fut.status == "error" else f"task {fut.status}"
            self.fail(run, error_text(err) if isinstance(err, BaseException) else str(err))
            return
        run.records.append(fut.result())
        if not run.futures:
            try:
                self.complete_stage(run)
                self.submit_next(run)
            except Exception as err:  # noqa: BLE001 - a seed's failure must not stop the others
                self.fail(run, error_text(err), final=True)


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
    if client is None:
        raise ValueError("run_job needs a dask client (mmdl.bulk.cluster.open_client)")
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
    template.check()  # a bad model: one error here, not one per task
    return Job(seeds, template, client, force=force, retries=retries, seed_attempts=seed_attempts,
               seed_memory=seed_memory, memory_budget=memory_budget, max_in_flight=max_in_flight,
               lease_timeout=lease_timeout, heartbeat=heartbeat, log=log, progress=progress,
               wait_held=wait_held, poll=poll, cluster=cluster, job_id=job_id).run()
