"""Child processes of `launch.local`: spawned on loopback, watched, restarted, stopped cleanly.

Every child gets PR_SET_PDEATHSIG = SIGTERM in the fork, before exec (common.process), so that
even a `kill -9` of the launcher leaves no orphans -- the Rerun viewer binary included; the roles
also check the launcher's pid (QROUTE_PARENT_PID) at start. Actors also stop by themselves when
the learner is gone. A child that exits is restarted after a backoff that doubles with each
consecutive failure (1 s, 2 s, ... at most 30 s).

A child's output (stdout and stderr) goes through a pipe to its log file, which rotates past
LOG_MAX_BYTES (NAME -> NAME.1 -> NAME.2; LOG_KEEP rotated files kept, older ones deleted): a
role's log holds at most (LOG_KEEP + 1) x LOG_MAX_BYTES whatever it prints and however long it
runs or often it restarts (tests/supervision/test_children.py).
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from common.process import ENV as PARENT_ENV
from common.process import pdeathsig_preexec

log = logging.getLogger(__name__)

LOG_MAX_BYTES = 16 * 2**20  # a child's log file rotates past this
LOG_KEEP = 2  # rotated files kept beside it (NAME.1 the newer)


class RotatingLog:
    """Bytes appended to `path`, which moves to `path.1` (`.1` to `.2`, ...; beyond `keep` deleted)
    once it holds `max_bytes`; every write flushed (a failing child's last line is read from it)."""

    def __init__(self, path: Path, max_bytes: int = LOG_MAX_BYTES, keep: int = LOG_KEEP) -> None:
        self.path, self.max_bytes, self.keep = path, max_bytes, keep
        path.parent.mkdir(parents=True, exist_ok=True)
        self._f = path.open("ab")

    def write(self, data: bytes) -> None:
        while data:
            room = self.max_bytes - self._f.tell()
            if room <= 0:
                self._rotate()
                continue
            self._f.write(data[:room])
            data = data[room:]
        self._f.flush()

    def _rotate(self) -> None:
        self._f.close()
        for k in range(self.keep, 0, -1):
            older = self.path.with_name(f"{self.path.name}.{k}")
            if k == self.keep:
                older.unlink(missing_ok=True)
            newer = self.path.with_name(f"{self.path.name}.{k - 1}") if k > 1 else self.path
            if newer.exists():
                newer.rename(older)
        self._f = self.path.open("ab")

    def close(self) -> None:
        self._f.close()


def pump(pipe: int, sink: RotatingLog) -> None:
    """Copy a child's output from the pipe's read end to its log until the child (and whatever it
    spawned that shares the pipe) has closed it; a full disk loses output, never blocks the child."""
    try:
        while chunk := os.read(pipe, 65536):
            try:
                sink.write(chunk)
            except OSError:
                pass
    finally:
        os.close(pipe)
        sink.close()


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen[bytes] | None = None
    starts: int = 0
    exits: list[int] = field(default_factory=list)
    gave_up: bool = False
    env: dict[str, str] = field(default_factory=dict)  # extra environment (the run secret)
    failures: int = 0  # consecutive failed exits (for the backoff)
    restart_at: float | None = None  # when an exited child is due to start again
    log_max_bytes: int = LOG_MAX_BYTES  # the log file rotates past this
    _pump: threading.Thread | None = None

    def start(self) -> None:
        self._join_pump()  # the previous life's output all in the log first
        sink = RotatingLog(self.log_path, self.log_max_bytes)
        sink.write(f"--- start {self.starts} at {time.strftime('%H:%M:%S')}: {' '.join(self.argv)}\n".encode())
        read, write = os.pipe()
        try:
            self.proc = subprocess.Popen(self.argv, stdout=write, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                         env={**os.environ, "PYTHONUNBUFFERED": "1", PARENT_ENV: str(os.getpid()),
                                              **self.env},
                                         preexec_fn=pdeathsig_preexec)
        except BaseException:
            os.close(read)
            sink.close()
            raise
        finally:
            os.close(write)
        self._pump = threading.Thread(target=pump, args=(read, sink), name=f"log-{self.name}", daemon=True)
        self._pump.start()
        self.starts += 1
        self.restart_at = None

    def _join_pump(self, timeout: float = 5.0) -> None:
        """Wait (a while) for the exited child's last output to reach its log."""
        if self._pump is not None:
            self._pump.join(timeout)
            if not self._pump.is_alive():
                self._pump = None

    def exited(self) -> int | None:
        """The exit code when the child has just exited (recorded once), else None."""
        code = self.poll()
        if code is None or self.proc is None:
            return None
        self.exits.append(code)
        self.proc = None
        self._join_pump()
        self.failures = self.failures + 1 if code != 0 else 0
        return code

    def schedule_restart(self) -> float:
        """Plan a restart after the backoff; returns the delay in seconds."""
        delay = min(30.0, 2.0 ** max(0, self.failures - 1))  # 1 s after a clean exit or a first failure
        self.restart_at = time.monotonic() + delay
        return delay

    def due(self) -> bool:
        return self.proc is None and self.restart_at is not None and time.monotonic() >= self.restart_at

    def poll(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    @property
    def pid(self) -> int:
        return -1 if self.proc is None else self.proc.pid

    def signal(self, sig: int) -> None:
        if self.running and self.proc is not None:
            try:
                self.proc.send_signal(sig)
            except ProcessLookupError:
                pass

    def stop(self, timeout: float = 10.0, deadline: float | None = None, term: bool = True) -> int | None:
        """SIGTERM (unless `term` is False: the caller sent it), then SIGKILL after `timeout`
        seconds (or at `deadline`, a `time.monotonic()` that several children share: `stop_all`);
        the exit code."""
        if self.proc is None:
            return None
        if term:
            self.signal(signal.SIGTERM)
        try:
            code = self.proc.wait(timeout if deadline is None else max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop in %.0f s: killing it", self.name, timeout)
            self.proc.kill()
            code = self.proc.wait()
        self._join_pump()
        return code

    def last_line(self) -> str:
        try:
            lines = [x for x in self.log_path.read_text(errors="replace").splitlines() if x.strip()]
        except OSError:
            return ""
        errors = [x for x in lines if x.startswith("error:") or "Error" in x]
        return (errors or lines or [""])[-1]


def stop_all(children: list[Child], timeout: float = 10.0) -> None:
    """Stop several children at once: SIGTERM to each, then SIGKILL to those still running
    `timeout` seconds later. N hung children take `timeout` to stop, not N times it; each gets
    one SIGTERM (a second, sent after a sibling's SIGKILL, would run its handler again)."""
    for c in children:
        c.signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout
    for c in children:
        c.stop(timeout, deadline, term=False)


def pids_matching(*needles: str) -> list[int]:
    """Processes whose command line holds every needle (from /proc): finding a run's roles."""
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if all(n in cmd for n in needles):
            found.append(int(d.name))
    return found


def python_module(module: str, *args: str) -> list[str]:
    return [sys.executable, "-m", module, *args]


def wait_port(port: int, timeout: float, alive: Child | None = None) -> bool:
    """Wait until something accepts TCP connections on 127.0.0.1:port."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if alive is not None and not alive.running:
            return False
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.1)
    return False
