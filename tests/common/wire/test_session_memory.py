"""Zenoh sessions share no memory between processes: a large message from another process arrives
over the link, and the receiver maps none of the sender's /dev/shm pool (with Zenoh's default it
does, and keeps the mapping after the sender dies: 19 MB per restarted peer, for good)."""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import pytest

from common.wire import session as wire_session
from common.wire.session import free_port, open_session
from tests.helpers import ROOT

SENDER = """
import sys, time
from common.wire import session
session.SHARED_MEMORY = sys.argv[2] == "on"
s = session.open_session(connect=[sys.argv[1]])
pub = s.declare_publisher("qroute/test/shm")
for i in range(40):
    pub.put(bytes([i % 256]) * 1_000_000)
    time.sleep(0.05)
time.sleep(1.0)
s.close()
"""


def _shm_pools_mapped() -> set[str]:
    return {line.split()[-1] for line in Path("/proc/self/maps").read_text().splitlines()
            if line.split()[-1].startswith("/dev/shm/") and line.endswith(".zenoh")}


def _receive_from_another_process(shared: bool) -> tuple[int, set[str]]:
    """Messages of 1 MB from a sender in another process (shared memory as `shared`) to this one
    (as the module says): how many arrived whole, and the /dev/shm pools this process mapped."""
    port = free_port()
    before = _shm_pools_mapped()
    got: list[bytes] = []
    done = threading.Event()

    def on_sample(sample: object) -> None:
        data = sample.payload.to_bytes()  # type: ignore[attr-defined]
        if len(data) == 1_000_000 and data == data[:1] * 1_000_000:
            got.append(data[:1])
        if len(got) >= 5:
            done.set()

    s = open_session([f"tcp/127.0.0.1:{port}"])
    try:
        sub = s.declare_subscriber("qroute/test/shm", on_sample)
        sender = subprocess.Popen([sys.executable, "-c", SENDER, f"tcp/127.0.0.1:{port}", "on" if shared else "off"],
                                  cwd=ROOT)
        try:
            done.wait(30.0)
            mapped = _shm_pools_mapped() - before
        finally:
            sender.wait(30)
        sub.undeclare()
    finally:
        s.close()
    return len(got), mapped


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="reads /proc/self/maps (Linux)")
def test_a_large_message_from_another_process_maps_none_of_its_memory(monkeypatch: pytest.MonkeyPatch) -> None:
    received, mapped = _receive_from_another_process(wire_session.SHARED_MEMORY)  # the project's sessions
    assert received >= 5 and mapped == set()
    # the control: Zenoh's default shares the sender's pool, which the receiver maps (16 MiB)
    monkeypatch.setattr(wire_session, "SHARED_MEMORY", True)
    received, mapped = _receive_from_another_process(True)
    assert received >= 5 and mapped
