"""supervision/link_faults.py: the relay passes bytes both ways unchanged, and each fault does what
it says: a cut closes every connection and refuses new ones until healed, a blackhole keeps the
connection and passes nothing, a delay holds every byte at least that long, a throttle bounds the
rate. Against a plain echo server on 127.0.0.1."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator

import pytest

from supervision.link_faults import FaultyLink
from tests.helpers import wait_for


@pytest.fixture
def echo() -> Iterator[int]:
    server = socket.create_server(("127.0.0.1", 0))
    server.settimeout(0.2)
    done = threading.Event()

    def serve(conn: socket.socket) -> None:
        with conn:
            while data := conn.recv(4096):
                conn.sendall(data)

    def accept() -> None:
        while not done.is_set():
            try:
                conn, _ = server.accept()
            except TimeoutError:
                continue
            threading.Thread(target=serve, args=(conn,), daemon=True).start()

    t = threading.Thread(target=accept, daemon=True)
    t.start()
    yield int(server.getsockname()[1])
    done.set()
    t.join()
    server.close()


def talk(link: FaultyLink, data: bytes, timeout: float = 5.0) -> bytes:
    with socket.create_connection(("127.0.0.1", link.port), timeout=timeout) as s:
        s.sendall(data)
        got = b""
        while len(got) < len(data):
            chunk = s.recv(65536)
            if not chunk:
                break
            got += chunk
        return got


def test_bytes_pass_both_ways_unchanged_and_are_counted(echo: int) -> None:
    payload = bytes(range(256)) * 1000
    with FaultyLink(echo) as link:
        assert talk(link, payload) == payload
        assert link.counters.accepted == 1
        assert link.counters.bytes_up == len(payload) == link.counters.bytes_down


def test_a_cut_closes_the_connections_and_refuses_new_ones_until_healed(echo: int) -> None:
    with FaultyLink(echo) as link:
        s = socket.create_connection(("127.0.0.1", link.port), timeout=5.0)
        s.sendall(b"x")
        assert s.recv(1) == b"x"
        link.cut()
        assert s.recv(1) == b""  # closed by the relay: the role sees its link go
        s.close()
        with socket.create_connection(("127.0.0.1", link.port), timeout=5.0) as t:
            assert t.recv(1) == b""  # accepted by the OS, closed at once by the relay
        wait_for(lambda: link.counters.refused >= 1, 5.0)
        link.heal()
        assert talk(link, b"again") == b"again"


def test_a_blackhole_keeps_the_connection_and_passes_nothing(echo: int) -> None:
    with FaultyLink(echo) as link:
        s = socket.create_connection(("127.0.0.1", link.port), timeout=5.0)
        s.sendall(b"a")
        assert s.recv(1) == b"a"
        link.blackhole()
        s.sendall(b"lost")
        s.settimeout(0.5)
        with pytest.raises(TimeoutError):
            s.recv(1)
        assert link.open_connections == 1 and link.counters.dropped == 4
        link.heal()
        s.settimeout(5.0)
        s.sendall(b"b")
        assert s.recv(1) == b"b"  # the same connection carries bytes again
        s.close()


def test_a_delay_holds_every_byte_at_least_that_long(echo: int) -> None:
    """A lower bound the relay enforces by construction (each chunk waits out its delay both ways),
    not a speed: nothing can arrive sooner."""
    with FaultyLink(echo) as link:
        link.delay(0.3)
        t0 = time.monotonic()
        assert talk(link, b"slow") == b"slow"
        assert time.monotonic() - t0 >= 0.6  # 0.3 s up and 0.3 s back
        with pytest.raises(ValueError):
            link.delay(-1.0)
        with pytest.raises(ValueError):
            link.throttle(0.0)


def test_a_throttle_bounds_the_rate(echo: int) -> None:
    """At 100 kB/s each way, 20 kB up and back cannot take less than 0.4 s (a bound by construction:
    each chunk waits its length over the rate before it is sent)."""
    with FaultyLink(echo) as link:
        link.throttle(100_000.0)
        payload = b"z" * 20_000
        t0 = time.monotonic()
        assert talk(link, payload) == payload
        assert time.monotonic() - t0 >= 0.4
