"""Process hygiene for roles started by `launch.local`: stop when the launcher dies."""

from __future__ import annotations

import ctypes
import os
import signal

ENV = "QROUTE_PARENT_PID"
PR_SET_PDEATHSIG = 1


def pdeathsig_preexec() -> None:
    """For `subprocess.Popen(preexec_fn=...)`: the child gets SIGTERM when its parent dies, set in
    the fork before exec, so it holds for children that are not ours (the Rerun viewer binary)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


def die_with_parent() -> None:
    """If started by launch.local (QROUTE_PARENT_PID set), get SIGTERM when the launcher dies,
    even by `kill -9`; exit at once if it is already gone. Linux only; a no-op elsewhere."""
    parent = os.environ.get(ENV)
    if not parent:
        return
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        return
    if str(os.getppid()) != parent:
        os.kill(os.getpid(), signal.SIGTERM)


def survive_full_disk() -> None:
    """A write past a file-size limit (RLIMIT_FSIZE) raises OSError (EFBIG) instead of killing the
    process with SIGXFSZ, so that the writers' own error handling (nothing saved is lost) runs."""
    if hasattr(signal, "SIGXFSZ"):
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)


def file_mode() -> int:
    """The mode a new file gets under this process's umask (0o644 under the usual 022): files
    written through a temporary file (mkstemp makes them 0o600) are chmod-ed to it."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask
