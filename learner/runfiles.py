"""A run folder's files, written so that nothing saved before is lost.

- `RunLock`: an exclusive `flock` on `<run>/.lock` for as long as a learner (or a serial run)
  owns the folder; a second one is refused with the owner's pid. The lock dies with its process
  (kill -9 included), so a crashed run never needs a manual unlock.
- `write_metrics`: the whole `metrics.csv` from the rows kept in memory (and in every
  checkpoint), temp file + fsync + rename: a failed write (disk full) leaves the previous file
  whole, and the next epoch's write brings it up to date.
- `write_json`: the same for small JSON files (`learner_stats.json`).
"""

from __future__ import annotations

import csv
import fcntl
import io
import json
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from common.errors import ConfigError
from common.process import file_mode


def write_atomic(path: Path, data: bytes) -> None:
    """Write `path` whole or not at all: a temp file beside it, fsync, rename, the folder fsynced."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, file_mode())  # readable by others as the umask allows (mkstemp gives 0o600)
        os.replace(tmp, path)
        sync_dir(path.parent)  # the rename itself survives a power cut
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def sync_dir(directory: Path) -> None:
    """fsync a folder (its entries: a rename in it), where the platform allows it."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_metrics(path: Path, rows: Sequence[dict[str, Any]], fields: Sequence[str]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(fields), lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    write_atomic(path, buf.getvalue().encode())


def read_metrics(path: Path) -> list[dict[str, str]]:
    if not path.exists() or path.stat().st_size == 0:
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def write_json(path: Path, data: Any) -> None:
    write_atomic(path, json.dumps(data, indent=1).encode())


class RunLock:
    """An exclusive lock on a run folder (see the module doc)."""

    def __init__(self, run_dir: Path) -> None:
        self.path = Path(run_dir) / ".lock"
        self._fd: int | None = None

    def acquire(self) -> RunLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                owner = os.read(fd, 32).decode(errors="replace").strip() or "?"
            finally:
                os.close(fd)
            raise ConfigError(f"run {self.path.parent} is in use by another learner (pid {owner}); "
                              "stop it first or use another --run-id") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None
