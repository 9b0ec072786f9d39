"""Where a bulk job runs: a dask LocalCluster sized to the machine, an existing dask scheduler, or
a SLURM cluster built with dask-jobqueue (the ``hpc`` extra).

- :func:`local_plan` / :func:`local_cluster`: worker processes x threads chosen so that worker
  threads x library threads (torch, ducc0, OpenMP) equal the cores, and the number of processes
  fits the memory (one seed's heaviest task per process);
- :func:`connect`: join a scheduler by address (``tcp://host:port``) or scheduler file, with a
  short timeout and an error naming the address when nothing answers;
- :func:`slurm_cluster`: a ``dask_jobqueue.SLURMCluster`` from options and an optional TOML file,
  with worker lifetimes shorter than the walltime so that workers retire and hand their work back
  before SLURM kills them; :func:`slurm_job_script` prints the job script (``--dry-run``);
- :func:`worker_threads`: the library threads each worker should use, per host.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import importlib.util
import json
import re
import tomllib
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import psutil
from dask.utils import parse_bytes
from distributed import Client, LocalCluster
from distributed.comm import connect as comm_connect

from mmdl.bulk.log import error_text
from mmdl.pipeline.process import host_cores, library_env

HPC_HINT = "SLURM clusters need dask-jobqueue: pip install 'mmdl[hpc]' (or pip install dask-jobqueue)"
SLURM_KEYS = ("account", "partition", "walltime", "cores", "memory", "gpus", "processes", "jobs",
              "lifetime", "lifetime_stagger", "job_extra", "prologue", "local_directory", "log_directory",
              "interface", "python")


class ClusterError(ConnectionError):
    """A cluster could not be built or joined (the message says which and why)."""


# ----------------------------------------------------------------------------- local

@dataclass
class LocalPlan:
    workers: int
    threads_per_worker: int
    library_threads: int
    memory_limit: int  # [bytes] per worker

    def describe(self) -> str:
        return (f"LocalCluster: {self.workers} worker process(es) x {self.threads_per_worker} thread(s), "
                f"{self.library_threads} torch/ducc0 thread(s) each, "
                f"{self.memory_limit / 2**30:.1f} GiB per worker")


def local_plan(workers: int | None = None, threads_per_worker: int | None = None,
               seed_memory: float | None = None, cores: int | None = None,
               memory: float | None = None) -> LocalPlan:
    """Size a LocalCluster: by default one single-threaded worker process per core, fewer when
    ``seed_memory`` (bytes of one seed's heaviest task) times the processes would exceed 80 % of the
    memory; each process's torch/ducc0 threads are its share of the cores."""
    cores = cores or host_cores()
    memory = memory or psutil.virtual_memory().total
    tpw = max(1, int(threads_per_worker or 1))
    if workers is None:
        workers = max(1, cores // tpw)
        if seed_memory:
            workers = max(1, min(workers, int(0.8 * memory // (seed_memory * tpw))))
    workers = max(1, int(workers))
    return LocalPlan(workers, tpw, max(1, cores // (workers * tpw)), int(0.9 * memory / workers))


def local_cluster(plan: LocalPlan, dashboard_address: str | None = ":8787", processes: bool = True):
    """A LocalCluster sized by ``plan``; ``dashboard_address`` None: no dashboard, and the HTTP
    server distributed starts anyway (health and metrics routes, on :8787 unless told otherwise)
    on a free port, so that a busy 8787 (another cluster's dashboard) is not warned about."""
    quiet = None if dashboard_address is not None else {"dashboard": False, "dashboard_address": ":0"}
    return LocalCluster(n_workers=plan.workers, threads_per_worker=plan.threads_per_worker,
                        processes=processes, memory_limit=plan.memory_limit,
                        dashboard_address=dashboard_address, scheduler_kwargs=quiet,
                        env=library_env(plan.library_threads) if processes else None)


# ----------------------------------------------------------------------------- existing scheduler

def connect(address: str, timeout: float = 5.0):
    """A ``distributed.Client`` on an existing scheduler: ``tcp://host:port`` (any dask protocol) or
    the path of a scheduler file. Raises :class:`ClusterError` naming the address when no scheduler
    answers within ``timeout`` seconds."""
    text = str(address)
    is_address = "://" in text or re.fullmatch(r"[\w.\-]+:\d+", text) is not None
    if not is_address:
        path = Path(text)
        if not path.is_file():
            raise ClusterError(f"{text!r} is neither a scheduler address (tcp://host:port) nor an existing "
                               f"scheduler file")
        kwargs = {"scheduler_file": str(path)}
    else:
        kwargs = {"address": text}
    def unanswered(err):
        why = error_text(err)
        return ClusterError(f"no dask scheduler answered at {text} within {timeout:g} s ({why}); "
                            f"is the scheduler running and reachable from here?")

    try:
        target = kwargs.get("address") or json.loads(Path(kwargs["scheduler_file"]).read_text())["address"]
        _probe(target, timeout)
        return Client(**kwargs, timeout=timeout, set_as_default=False)
    except (OSError, TimeoutError, concurrent.futures.TimeoutError) as err:
        raise unanswered(err) from None
    except (KeyError, json.JSONDecodeError) as err:
        raise ClusterError(f"{text}: not a dask scheduler file ({err})") from None


def _probe(address: str, timeout: float) -> None:
    """Open and close one dask comm to ``address`` (tcp only) within ``timeout`` seconds.

    ``Client(timeout=...)`` waits for ever on a peer that accepts TCP connections but never
    answers the dask handshake; this probe is bounded, in a thread of its own so that it works
    beside a running event loop (notebooks)."""
    if not (address.startswith("tcp://") or "://" not in address):
        return

    async def go():
        comm = await asyncio.wait_for(comm_connect(address, timeout=timeout), timeout)
        await comm.close()

    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        fut = pool.submit(asyncio.run, go())
        fut.result(timeout + 2)


# ----------------------------------------------------------------------------- SLURM

def walltime_seconds(text: str) -> int:
    """SLURM walltime ("MM", "HH:MM:SS", "D-HH", "D-HH:MM", "D-HH:MM:SS", "MM:SS") in seconds."""
    m = re.fullmatch(r"(?:(\d+)-)?(\d+)(?::(\d+))?(?::(\d+))?", str(text).strip())
    if not m:
        raise ValueError(f"walltime must look like HH:MM:SS or D-HH:MM:SS; got {text!r}")
    d, a, b, c = m.groups()
    if d is not None:  # D-HH[:MM[:SS]]
        return int(d) * 86400 + int(a) * 3600 + int(b or 0) * 60 + int(c or 0)
    if b is None:
        return int(a) * 60  # MM
    if c is None:
        return int(a) * 60 + int(b)  # MM:SS
    return int(a) * 3600 + int(b) * 60 + int(c)


def default_lifetime(walltime: str) -> tuple[str, str]:
    """(lifetime, stagger) for dask workers: end 10 % (at least 5 min, at most 30 min) before the
    walltime, staggered by up to 5 % so that workers do not all retire at once."""
    w = walltime_seconds(walltime)
    margin = min(max(300, w // 10), 1800)
    margin = min(margin, w // 2)
    return f"{max(60, w - margin)}s", f"{max(0, min(300, w // 20))}s"


@dataclass
class SlurmOptions:
    account: str | None = None
    partition: str | None = None
    walltime: str = "04:00:00"
    cores: int = 16
    memory: str = "64GB"
    gpus: int = 0
    processes: int | None = None  # worker processes per job (default: 1 with GPUs, else cores // 4)
    jobs: int = 1
    lifetime: str | None = None
    lifetime_stagger: str | None = None
    job_extra: list = field(default_factory=list)  # more #SBATCH directives, e.g. "--constraint=cpu"
    prologue: list = field(default_factory=list)  # shell lines run first, e.g. "module load python"
    local_directory: str | None = None
    log_directory: str | None = None
    interface: str | None = None
    python: str | None = None

    @classmethod
    def from_sources(cls, config: str | Path | None = None, **overrides) -> SlurmOptions:
        """Options from a TOML file (its ``[slurm]`` table, or the top level), then ``overrides``
        that are not None."""
        values = {}
        if config:
            raw = tomllib.loads(Path(config).read_text())
            raw = raw.get("slurm", raw)
            unknown = set(raw) - set(SLURM_KEYS)
            if unknown:
                raise ValueError(f"{config}: unknown SLURM keys {sorted(unknown)}; "
                                 f"valid: {', '.join(SLURM_KEYS)}")
            values.update(raw)
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)

    def worker_processes(self, seed_memory: float | None = None) -> int:
        """Worker processes per job: as set, else as many single-threaded processes as the job's
        memory holds seeds' heaviest tasks (at most one per core; with GPUs at most two per GPU, so
        that one seed's CPU stages overlap another's inference)."""
        if self.processes:
            return int(self.processes)
        cores = int(self.cores)
        fit = int(0.8 * parse_bytes(str(self.memory)) // seed_memory) if seed_memory else cores
        procs = max(1, min(cores, fit))
        return min(procs, 2 * int(self.gpus)) if self.gpus else procs


def slurm_cluster(opts: SlurmOptions, seed_memory: float | None = None, **kwargs):
    """A dask-jobqueue ``SLURMCluster`` (not yet scaled) for ``opts``: each job books ``opts.cores``
    cores and runs single-threaded worker processes, each with its share of the cores for torch and
    ducc0; workers retire before the walltime. ``kwargs`` go to ``SLURMCluster`` as they are."""
    try:
        from dask_jobqueue import SLURMCluster  # noqa: PLC0415 - lazy: the optional hpc extra
    except ImportError:
        raise ClusterError(HPC_HINT) from None
    procs = opts.worker_processes(seed_memory)
    lib = max(1, int(opts.cores) // procs)
    lifetime, stagger = default_lifetime(opts.walltime)
    extra = list(opts.job_extra)
    if opts.gpus:
        extra.append(f"--gres=gpu:{int(opts.gpus)}")
    env = [f"export {k}={v}" for k, v in library_env(lib).items()]
    # cores=procs gives every worker process one dask thread; job_cpu books the job's cores
    kw = {"queue": opts.partition, "account": opts.account, "walltime": opts.walltime, "cores": procs,
          "job_cpu": int(opts.cores), "processes": procs, "memory": opts.memory,
          "job_extra_directives": extra, "job_script_prologue": list(opts.prologue) + env,
          "worker_extra_args": ["--lifetime", opts.lifetime or lifetime,
                                "--lifetime-stagger", opts.lifetime_stagger or stagger],
          "scheduler_options": {"dashboard_address": ":8787"}}
    for key in ("local_directory", "log_directory", "interface", "python"):
        if getattr(opts, key):
            kw[key] = getattr(opts, key)
    kw.update(kwargs)
    return SLURMCluster(**kw)


def slurm_job_script(opts: SlurmOptions, seed_memory: float | None = None) -> str:
    """The SLURM job script a bulk job would submit (for ``--dry-run``); needs no SLURM."""
    cluster = slurm_cluster(opts, seed_memory, scheduler_options={"dashboard_address": ":0"})
    try:
        return cluster.job_script()
    finally:
        cluster.close()


# ----------------------------------------------------------------------------- running

def worker_threads(client) -> dict:
    """{worker address: library threads}: each host's cores shared among the threads of the dask
    workers on that host (so torch/ducc0 threads x worker threads never exceed the cores)."""
    workers = client.scheduler_info(n_workers=-1)["workers"]
    if not workers:
        return {}
    cores = client.run(host_cores)
    per_host: dict[str, int] = {}
    for w in workers.values():
        per_host[w["host"]] = per_host.get(w["host"], 0) + int(w["nthreads"])
    return {addr: max(1, int(cores.get(addr, 1)) // max(1, per_host[w["host"]]))
            for addr, w in workers.items()}


def dashboard_link(client) -> str | None:
    """The dask dashboard address when the scheduler runs one (it needs bokeh), else None."""
    local = isinstance(getattr(client, "cluster", None), LocalCluster)
    if local and importlib.util.find_spec("bokeh") is None:
        return None  # the local scheduler serves no dashboard pages without bokeh
    if local and client.cluster.scheduler_spec["options"].get("dashboard") is False:
        return None  # turned off (--dashboard none): the HTTP server left serves no pages
    try:
        services = client.scheduler_info(n_workers=0).get("services", {})
    except (OSError, KeyError, TimeoutError):
        return None
    return client.dashboard_link if "dashboard" in services else None


@contextmanager
def open_client(scheduler: str | None = None, slurm: SlurmOptions | None = None,
                plan: LocalPlan | None = None, dashboard_address: str | None = ":8787", timeout: float = 5.0,
                seed_memory: float | None = None):
    """Yield ``(client, description)`` for a job: the scheduler at ``scheduler``, a SLURM cluster
    kept at ``slurm.jobs`` jobs (workers retiring before the walltime are replaced), or a
    LocalCluster from ``plan``. Clusters built here are closed on exit."""
    if scheduler:
        client = connect(scheduler, timeout)
        try:
            yield client, f"scheduler {client.scheduler.address}"
        finally:
            client.close()
        return
    if slurm is not None:
        cluster = slurm_cluster(slurm, seed_memory)
        cluster.adapt(minimum_jobs=int(slurm.jobs), maximum_jobs=int(slurm.jobs))
        desc = (f"SLURMCluster: {slurm.jobs} job(s) of {slurm.cores} cores, {slurm.memory}, "
                f"{slurm.gpus} GPU(s), {slurm.worker_processes(seed_memory)} worker process(es) each, "
                f"walltime {slurm.walltime}")
    else:
        plan = plan or local_plan()
        cluster = local_cluster(plan, dashboard_address)
        desc = plan.describe()
    try:
        client = Client(cluster, set_as_default=False)
        try:
            yield client, desc
        finally:
            client.close()
    finally:
        cluster.close()
