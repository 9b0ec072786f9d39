"""Process tuning for the stages: library threads, the allocator, peak resident memory.

A dask worker runs several stages at once; ``set_threads`` gives each task its share of the host's
cores for torch, ducc0 and pixell (OpenMP), and ``tune_allocator`` undoes dask's malloc setting
that slows band inference. ``peak_rss_gb`` and ``reset_peak_rss`` let a task report its own peak.
"""

from __future__ import annotations

import ctypes
import functools
import os
import resource
import sys

import ducc0

LIBRARY_THREAD_VARS = ("OMP_NUM_THREADS", "DUCC0_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def host_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def library_env(threads: int) -> dict:
    """The environment variables that give torch, ducc0, MKL and OpenBLAS ``threads`` threads."""
    n = str(max(1, int(threads)))
    return dict.fromkeys(LIBRARY_THREAD_VARS, n)


def set_threads(n: int | None) -> None:
    """Threads for torch, ducc0 and pixell (OpenMP) in this process: a dask worker's share of its
    host's cores, so that worker threads x library threads never exceed the cores."""
    if not n:
        return
    n = max(1, int(n))
    os.environ.update(library_env(n))
    import torch  # noqa: PLC0415 - lazy: only band inference needs torch; data readers never load it

    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    # ducc0 sizes its default pool at import; calls that pass no thread count use that pool
    if hasattr(ducc0.misc, "resize_thread_pool") and ducc0.misc.thread_pool_size() != n:
        ducc0.misc.resize_thread_pool(n)


def worker_share(threads=None) -> int | None:
    """Library threads for a task: ``threads`` when an int; from a {worker address: threads} plan
    for this dask worker; else, inside a worker missing from the plan, the host's cores over the
    worker's threads; outside a worker, None (leave the libraries as they are)."""
    if isinstance(threads, int):
        return threads
    try:
        from distributed import get_worker  # noqa: PLC0415 - lazy: distributed only inside dask tasks

        worker = get_worker()
    except (ImportError, ValueError):
        return None
    if isinstance(threads, dict) and worker.address in threads:
        return threads[worker.address]
    return max(1, host_cores() // max(1, worker.state.nthreads))


def peak_rss_gb() -> float:
    """This process's peak resident memory [GiB] (VmHWM; ``getrusage`` where there is no /proc)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 2**20
    except OSError:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # bytes on macOS, kB elsewhere
        return peak / 2**30 if sys.platform == "darwin" else peak / 2**20
    return float("nan")


def reset_peak_rss() -> None:
    """Restart this process's peak-RSS count (Linux ``clear_refs``), so a task measures its own peak."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        pass


@functools.lru_cache(maxsize=1)
def tune_allocator() -> bool:
    """Undo, once per process, dask's ``MALLOC_TRIM_THRESHOLD_=65536`` for its workers: setting it
    turns off glibc's adaptive mmap threshold, so every buffer above 128 kB is a fresh mmap and
    page-faulted again; band inference ran 1.6x slower for it (measured). Buffers below 32 MB come
    from the heap again, and the heap keeps up to 256 MB of free memory."""
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3
    return bool(libc.mallopt(m_mmap_threshold, 32 * 2**20) and libc.mallopt(m_trim_threshold, 256 * 2**20))
