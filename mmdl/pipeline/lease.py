"""Per-seed leases: at most one run works on a seed's work directory and commits it, whether a
bulk job (``mmdl.bulk.jobs``) or a single-seed run (``Realization.run``, ``mmdl generate --seed N``).

A lease is a small JSON file ``store/_staging/lease-<release>-<seed:05d>.json`` created with
``O_CREAT | O_EXCL`` (atomic on POSIX filesystems, NFS included) holding the holder's host, pid,
job id and a random token. Its modification time is the heartbeat: the holder touches it every few
seconds (:class:`Heartbeat`). A lease is *stale*, and may be broken by anyone, when

- its heartbeat is older than ``timeout`` seconds, measured against the filesystem's own clock
  (the mtime of a file just touched in the same directory), so clock skew between nodes does not
  matter; or
- its holder ran on this host and its pid is no longer alive (a job killed by SIGKILL or walltime is
  detected at once).

Breaking renames the stale file to a unique name and checks that the renamed file is the one judged
stale (same token) before creating a new lease; a holder whose heartbeat finds another token in
its lease file has lost it and stops working on that seed (:meth:`Lease.check`).
"""

from __future__ import annotations

import json
import os
import socket
import threading
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from mmdl.store import STAGING, root_dir

DEFAULT_TIMEOUT = 120.0  # [s] a heartbeat older than this makes a lease stale
HOST = socket.gethostname()


class LeaseLost(RuntimeError):
    """The lease of a seed is no longer ours (it was judged stale and taken over)."""


class SeedHeld(RuntimeError):
    """Another live run holds the seed's lease; ``holder`` is its lease record."""

    def __init__(self, message: str, holder: dict):
        super().__init__(message)
        self.holder = holder


def lease_path(root, release: str, seed: int) -> Path:
    return root_dir(root) / "store" / STAGING / f"lease-{release}-{int(seed):05d}.json"


def fs_now(directory: Path) -> float:
    """The filesystem's current time: the mtime of a probe file touched now in ``directory``."""
    probe = directory / f".clock-{HOST}-{os.getpid()}"
    probe.touch()
    os.utime(probe, None)
    try:
        return probe.stat().st_mtime
    finally:
        probe.unlink(missing_ok=True)


def pid_alive(pid: int) -> bool:
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    # a zombie (killed, not yet reaped by its parent) holds nothing
    try:
        with open(f"/proc/{int(pid)}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return True


def read_holder(path: Path) -> dict | None:
    """The lease record at ``path`` with its heartbeat age, or None when there is no lease."""
    try:
        record = json.loads(path.read_text())
        record["heartbeat"] = path.stat().st_mtime
    except FileNotFoundError:
        return None
    except (json.JSONDecodeError, OSError):  # being created right now, or damaged: judge by its age
        try:
            return {"token": None, "heartbeat": path.stat().st_mtime}
        except FileNotFoundError:
            return None
    return record


def describe_holder(record: dict, now: float) -> str:
    """Who holds a lease, in words: job, host, pid, start and heartbeat age (``now``: filesystem time)."""
    age = now - record["heartbeat"]
    return (f"job {record.get('job')!r} (pid {record.get('pid')} on {record.get('host')}, started "
            f"{record.get('started', '?')}, heartbeat {age:.0f} s ago)")


def stale_reason(record: dict, now: float, timeout: float) -> str | None:
    """Why a lease record is stale (a sentence), or None while its holder is alive."""
    age = now - record["heartbeat"]
    if age > timeout:
        return f"heartbeat {age:.0f} s old (> {timeout:.0f} s)"
    if record.get("host") == HOST and record.get("pid") is not None and not pid_alive(record["pid"]):
        return f"holder pid {record['pid']} on {HOST} is dead"
    return None


@dataclass
class Lease:
    path: Path
    token: str
    record: dict

    @classmethod
    def acquire(cls, root, release: str, seed: int, job: str = "", timeout: float = DEFAULT_TIMEOUT,
                log=None) -> Lease | None:
        """Take the seed's lease: the new Lease, or None while a live holder has it. A stale lease
        is broken (``log(message)`` says whose and why)."""
        path = lease_path(root, release, seed)
        path.parent.mkdir(parents=True, exist_ok=True)
        token = uuid.uuid4().hex
        record = {"release": release, "seed": int(seed), "host": HOST, "pid": os.getpid(), "job": job,
                  "token": token, "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        for _ in range(3):
            try:
                fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                current = read_holder(path)
                if current is None:
                    continue  # released in between: try again
                reason = stale_reason(current, fs_now(path.parent), timeout)
                if reason is None:
                    return None
                if not _break(path, current):
                    continue
                if log:
                    log(f"seed {seed}: broke the stale lease of job {current.get('job')!r} "
                        f"({current.get('host')}:{current.get('pid')}): {reason}")
                continue
            with os.fdopen(fd, "w") as fh:
                fh.write(json.dumps(record))
                fh.flush()
                os.fsync(fh.fileno())
            return cls(path, token, record)
        return None

    def token_on_disk(self) -> str | None:
        rec = read_holder(self.path)
        return rec.get("token") if rec else None

    def check(self) -> None:
        """Raise :class:`LeaseLost` unless the lease file is still ours."""
        if self.token_on_disk() != self.token:
            raise LeaseLost(f"the lease {self.path.name} was taken over by another job")

    def refresh(self) -> bool:
        """Touch the heartbeat; False when the lease is no longer ours."""
        if self.token_on_disk() != self.token:
            return False
        try:
            os.utime(self.path, None)
        except FileNotFoundError:
            return False
        return True

    def release(self) -> None:
        """Remove the lease file if it is still ours."""
        if self.token_on_disk() == self.token:
            self.path.unlink(missing_ok=True)


def _break(path: Path, judged: dict) -> bool:
    """Move a stale lease aside; True when the file moved was the one judged stale."""
    aside = path.with_name(f".{path.name}.broken-{uuid.uuid4().hex[:12]}")
    try:
        os.rename(path, aside)
    except FileNotFoundError:
        return False
    moved = read_holder(aside)
    if moved is not None and moved.get("token") == judged.get("token"):
        aside.unlink(missing_ok=True)
        return True
    # we moved a lease taken in between by someone else: put it back unless a new one exists
    try:
        os.link(aside, path)
    except FileExistsError:
        pass
    aside.unlink(missing_ok=True)
    return False


@contextmanager
def held(root, release: str, seed: int, job: str, *, wait: bool = False, timeout: float = DEFAULT_TIMEOUT,
         poll: float = 2.0, log=None):
    """The seed's lease for the length of a ``with`` block, its heartbeat refreshed by a thread,
    released at the end. Held by a live run: raise :class:`SeedHeld` naming it, or with ``wait``
    poll every ``poll`` seconds until it is released or goes stale (``log(message)`` says so once)."""
    path = lease_path(root, release, seed)
    told = False
    while (lease := Lease.acquire(root, release, seed, job, timeout, log=log)) is None:
        holder = read_holder(path)
        if holder is None:
            continue  # released in between: try again
        who = describe_holder(holder, fs_now(path.parent))
        if not wait:
            raise SeedHeld(f"seed {seed} (release {release!r}) is being generated by {who}; wait for it "
                           f"(--wait), or stop it and rerun (a killed run's lease is taken over)", holder)
        if log and not told:
            log(f"seed {seed}: waiting for {who}")
            told = True
        time.sleep(poll)
    with Heartbeat(max(0.5, min(10.0, timeout / 6))) as beats:
        beats.add(seed, lease)
        try:
            yield lease
        finally:
            beats.remove(seed)
            lease.release()


class Heartbeat:
    """A daemon thread touching the given leases every ``interval`` seconds; leases found taken over
    are moved to ``lost`` (their seeds must stop)."""

    def __init__(self, interval: float = 10.0):
        self.interval = float(interval)
        self.leases: dict[int, Lease] = {}
        self.lost: set[int] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="mmdl-lease-heartbeat", daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(timeout=5)

    def add(self, seed: int, lease: Lease) -> None:
        with self._lock:
            self.leases[seed] = lease

    def remove(self, seed: int) -> Lease | None:
        with self._lock:
            return self.leases.pop(seed, None)

    def beat(self) -> None:
        with self._lock:
            items = list(self.leases.items())
        for seed, lease in items:
            if not lease.refresh():
                with self._lock:
                    self.lost.add(seed)

    def _loop(self):
        while not self._stop.wait(self.interval):
            self.beat()
