"""The job log: JSON lines under ``<root>/logs/``, one record per event (``start``, one ``seed`` per
seed, ``end``), appended and flushed as written so that it is readable while the job runs."""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

from mmdl.store import root_dir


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


def error_text(err: BaseException) -> str:
    """An exception as the log and the summary record it: ``Type: message``, or ``Type (no
    message)`` for one raised without a message (never a bare colon)."""
    return f"{type(err).__name__}: {err}" if str(err) else f"{type(err).__name__} (no message)"


def read_log(path) -> list[dict]:
    """The records of a job log, in order."""
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def default_log_path(root) -> Path:
    """``<root>/logs/generate-<time>-<host>-<pid>.jsonl``."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return root_dir(root) / "logs" / f"generate-{stamp}-{socket.gethostname()}-{os.getpid()}.jsonl"
