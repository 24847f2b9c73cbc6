"""A learner that dies by SIGKILL at one of its file writes, or finds the disk full at some, for
every Python process that starts with this folder on its path and QROUTE_KILL_AT_WRITE=NAME#K (or
QROUTE_FULL_AT_WRITE=NAME#K,NAME#K,...) in its environment:

    QROUTE_KILL_AT_WRITE=metrics.csv#2 QROUTE_WRITE_LOG=w.txt PYTHONPATH=tests/faults python -m launch.local ...

Every write of the learner's files goes through `learner.runfiles.write_atomic` (checkpoints,
their digests, metrics.csv, progress and stats files). The K-th write of the file NAME writes half
its data to a temp file beside it, then the process kills itself, as a power cut mid-write would;
a write named in QROUTE_FULL_AT_WRITE writes half its data to a temp file, removes it and raises
OSError(ENOSPC), as `write_atomic` does when the disk fills mid-write (the process goes on).
QROUTE_KILL_AT_UNLINK=NAME#K kills the process at the K-th deletion of the checkpoint file NAME
(the rotation's, `learner.checkpoint.rotate`), before it happens. Each write that finished is
appended (fsynced) to QROUTE_WRITE_LOG as "NAME#K", each that found the disk full as
"full:NAME#K", each checkpoint file deleted as "unlink:NAME#K". An empty spec: no fault, only the log.
QROUTE_FULL_FLAG=PATH: whenever the file PATH exists, the next write of a learner file other than
progress.json (a courtesy whose failure is ignored) finds the disk full as above, and PATH is
removed: a full disk for one write, at a moment another process chooses (benchmarks/chaos.py).
tests/system/test_epoch_end_faults.py and benchmarks/chaos.py use it; nothing else puts this
folder on a path.
"""

import errno
import os
import signal
from pathlib import Path

_AT = os.environ.get("QROUTE_KILL_AT_WRITE")
_UNLINK = os.environ.get("QROUTE_KILL_AT_UNLINK")
_FULL = set(filter(None, os.environ.get("QROUTE_FULL_AT_WRITE", "").split(",")))
_FLAG = os.environ.get("QROUTE_FULL_FLAG")
if _AT is not None or _FULL or _UNLINK is not None or _FLAG:
    import learner.checkpoint as _ck
    import learner.runfiles as _rf
    import learner.trainer as _tr

    _real = _rf.write_atomic
    _count: dict[str, int] = {}
    _log = os.environ.get("QROUTE_WRITE_LOG")

    def _note(line: str) -> None:
        if _log:
            with open(_log, "a") as f:
                f.write(line + "\n")
                f.flush()
                os.fsync(f.fileno())

    def _faulty(path: Path, data: bytes) -> None:
        _count[path.name] = _count.get(path.name, 0) + 1
        this = f"{path.name}#{_count[path.name]}"
        if this == _AT:
            (path.parent / f".{path.name}.killed.tmp").write_bytes(data[: len(data) // 2])
            os.kill(os.getpid(), signal.SIGKILL)
        flagged = False
        if _FLAG and path.name != "progress.json" and os.path.exists(_FLAG):
            try:
                os.unlink(_FLAG)
                flagged = True
            except FileNotFoundError:
                pass
        if this in _FULL or flagged:
            tmp = path.parent / f".{path.name}.full.tmp"
            tmp.write_bytes(data[: len(data) // 2])
            tmp.unlink()
            _note("full:" + this)
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        _real(path, data)
        _note(this)

    _rf.write_atomic = _ck.write_atomic = _tr.write_atomic = _faulty

    _real_unlink = Path.unlink
    _unlinks: dict[str, int] = {}

    def _unlink(self: Path, missing_ok: bool = False) -> None:  # the rotation's deletions
        if not self.name.startswith("ckpt_"):
            return _real_unlink(self, missing_ok=missing_ok)
        _unlinks[self.name] = _unlinks.get(self.name, 0) + 1
        this = f"{self.name}#{_unlinks[self.name]}"
        if this == _UNLINK:
            os.kill(os.getpid(), signal.SIGKILL)
        existed = self.exists()
        _real_unlink(self, missing_ok=missing_ok)
        if existed:
            _note("unlink:" + this)

    Path.unlink = _unlink  # type: ignore[method-assign]
