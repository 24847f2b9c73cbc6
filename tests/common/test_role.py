"""Signal handling of the roles: a stop handler never waits on a lock (handlers nest)."""

from __future__ import annotations

import signal
import threading

from common.role import stopping_handler


def test_a_second_signal_inside_the_first_handler_returns_at_once() -> None:
    """A second SIGTERM runs its handler between two bytecodes of the first one; here the first
    holds the stop Event's lock when it does. The handler must return without waiting on it (a
    learner sent three SIGTERMs at once hung for good otherwise)."""
    stop = threading.Event()
    handler = stopping_handler(stop)
    handler(signal.SIGTERM, None)
    assert stop.is_set()
    done = threading.Event()

    def nested() -> None:
        with stop._cond:  # type: ignore[attr-defined]  # as the outer handler inside Event.set()
            handler(signal.SIGTERM, None)
        done.set()

    t = threading.Thread(target=nested, daemon=True)
    t.start()
    t.join(10)  # a bound against the hang this test is about, not a timing assertion
    assert done.is_set()
