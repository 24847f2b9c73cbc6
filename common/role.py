"""The start of every role process (learner, actor, gateway): one sequence in one place.

Stop with the launcher (PR_SET_PDEATHSIG), survive a full disk (SIGXFSZ ignored), check the run
id, read the run secret, set the torch threads; `stop_on_signals` turns SIGTERM / SIGINT into a
stop event that the role's loop watches (it finishes its step and checkpoints).
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from collections.abc import Callable
from dataclasses import dataclass

from common.process import die_with_parent, survive_full_disk
from common.threads import set_threads
from common.wire.auth import RunAuth, auth_from_args
from common.wire.keys import check_chunk

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RoleStart:
    run_id: str
    auth: RunAuth


def start_role(args: argparse.Namespace, role: str, threads: int) -> RoleStart:
    die_with_parent()
    survive_full_disk()
    run_id = check_chunk(args.run_id, "run id")
    auth = auth_from_args(args, role)
    set_threads(threads)
    return RoleStart(run_id, auth)


def stopping_handler(stop: threading.Event, said: str = "") -> Callable[[int, object], None]:
    """A signal handler that sets `stop` once. Handlers can nest (a second signal runs its handler
    inside the first's, between two bytecodes): were one to wait on a lock the outer one holds
    (the Event's, logging's), the process would hang for good, as a learner sent three SIGTERMs at
    once did. So its first bytecode marks the signal seen and every later call returns at once."""
    fired: list[int] = []

    def on_signal(signum: int, frame: object) -> None:
        if fired:
            return
        fired.append(signum)
        stop.set()
        if said:
            log.info("%s: signal %d: stopping after the current step", said, signum)

    return on_signal


def stop_on_signals(stop: threading.Event, role: str) -> None:
    """SIGTERM / SIGINT set `stop` (`stopping_handler`)."""
    on_signal = stopping_handler(stop, role)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
