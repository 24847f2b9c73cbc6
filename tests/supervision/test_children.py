"""supervision.children: stopping children that do not stop when asked; their logs bounded."""

from __future__ import annotations

import sys
from pathlib import Path

from supervision.children import Child, RotatingLog, stop_all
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


# A child that prints numbered lines, as fast as it can, then its last words on stderr
CHATTY = r"""
import sys
for i in range(int(sys.argv[1])):
    print(f"line {i:07d} " + "x" * 40)
print("last words", file=sys.stderr)
"""


def test_a_childs_log_rotates_and_holds_the_tail_of_its_output_in_order(tmp_path: Path) -> None:
    n, limit = 60_000, 512 * 1024  # ~3.2 MB of output, half-megabyte files, two kept beside the current
    c = Child("chatty", [sys.executable, "-c", CHATTY, str(n)], tmp_path / "chatty.log", log_max_bytes=limit)
    c.start()
    wait_for(lambda: c.exited() is not None, 120)
    files = sorted(tmp_path.glob("chatty.log*"))
    assert [f.name for f in files] == ["chatty.log", "chatty.log.1", "chatty.log.2"]
    assert all(f.stat().st_size <= limit for f in files)
    kept = b"".join((tmp_path / name).read_bytes() for name in ("chatty.log.2", "chatty.log.1", "chatty.log"))
    lines = kept.decode().splitlines()
    assert lines[-1] == "last words" and c.last_line() == "last words"
    numbered = [int(x.split()[1]) for x in lines[1:-1]]  # the first may be cut by the rotation
    assert numbered == list(range(numbered[0], n))  # the tail of the output, nothing lost or reordered in it
    assert len(kept) > 2 * limit  # the rotated files are full ones


def test_a_rotating_log_keeps_the_newest_and_deletes_beyond_keep(tmp_path: Path) -> None:
    sink = RotatingLog(tmp_path / "r.log", max_bytes=10, keep=1)
    for k in range(5):
        sink.write((f"{k}" * 10).encode())
    sink.close()
    assert (tmp_path / "r.log.1").read_text() == "3" * 10 and (tmp_path / "r.log").read_text() == "4" * 10
    assert not (tmp_path / "r.log.2").exists()
