"""supervision.children: stopping children that do not stop when asked."""

from __future__ import annotations

import sys
from pathlib import Path

from supervision.children import Child, stop_all
from tests.helpers import wait_for

# A child that ignores SIGTERM but appends, each time it gets one, whether its sibling (pid on argv;
# 0 for none) still existed at that moment. A sibling that was killed and reaped no longer exists.
HUNG = r"""
import os, signal, sys, time
sibling, out = int(sys.argv[1]), sys.argv[2]
def on_term(*_):
    try:
        os.kill(sibling, 0) if sibling else None
        seen = "alive"
    except ProcessLookupError:
        seen = "gone"
    with open(out, "a") as f:
        f.write(seen + "\n")
signal.signal(signal.SIGTERM, on_term)
open(out + ".ready", "w").close()
while True:
    time.sleep(0.05)
"""


def _hung_pair(tmp: Path) -> tuple[Child, Child]:
    """Two hung children, both ready; b watches a."""
    pair = []
    for name in ("a", "b"):
        sibling = pair[0].pid if pair else 0
        c = Child(name, [sys.executable, "-c", HUNG, str(sibling), str(tmp / name)], tmp / f"{name}.log")
        c.start()
        wait_for(lambda name=name: (tmp / f"{name}.ready").exists(), 60)
        pair.append(c)
    return pair[0], pair[1]


def test_hung_children_all_get_sigterm_before_any_is_killed(tmp_path: Path) -> None:
    a, b = _hung_pair(tmp_path)
    stop_all([a, b], timeout=1.0)
    assert a.poll() == b.poll() == -9  # neither stopped on SIGTERM: both killed
    # b was asked to stop while a still ran (one deadline for all), not after a's SIGKILL as a
    # child-by-child stop does; its handler ran before it was killed, once: one SIGTERM each (a
    # second after a's SIGKILL once raced b's own SIGKILL and wrote "gone")
    assert (tmp_path / "b").read_text() == "alive\n"
    assert (tmp_path / "a").read_text() == "alive\n"


def test_stopping_child_by_child_is_what_the_check_above_tells_apart(tmp_path: Path) -> None:
    """The same pair stopped one after the other: b hears of it only when a is gone (the check
    in the test above can fail)."""
    a, b = _hung_pair(tmp_path)
    for c in (a, b):
        c.stop(timeout=1.0)
    wait_for(lambda: (tmp_path / "b").exists(), 60)
    assert (tmp_path / "b").read_text() == "gone\n"
