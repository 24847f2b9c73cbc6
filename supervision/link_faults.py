"""Link faults on loopback: a TCP relay between a role and the endpoint it connects to (the
learner, a router), with the faults a test or the chaos harness sets while traffic flows.

    link = FaultyLink(upstream_port=7447).start()   # the role connects to link.endpoint instead
    link.cut()          # every connection closed, new ones refused: a partition
    link.heal()         # connections accepted again (the role reconnects by itself)
    link.blackhole()    # connections kept open, every byte dropped: a half-open link
    link.delay(2.0)     # every byte delivered 2 s after it was sent (the throughput kept)
    link.throttle(1e5)  # at most 100 kB/s each way

Only 127.0.0.1: the relay listens there and connects there. Each direction of each connection is
a reader thread (receive, stamp, queue) and a writer thread (wait out the delay and the
throttle, send), so a delay adds latency without cutting the throughput. `counters` says what
passed: connections accepted and refused, bytes each way, bytes dropped.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import socket
import threading
import time
from dataclasses import dataclass

log = logging.getLogger(__name__)

_CHUNK = 1 << 16


@dataclass
class LinkCounters:
    accepted: int = 0
    refused: int = 0
    bytes_up: int = 0  # role -> upstream
    bytes_down: int = 0  # upstream -> role
    dropped: int = 0


class FaultyLink:
    """A relay from `listen_port` (0: a free one) on 127.0.0.1 to `upstream_port` on 127.0.0.1."""

    def __init__(self, upstream_port: int, listen_port: int = 0) -> None:
        self.upstream = ("127.0.0.1", upstream_port)
        self._server = socket.create_server(("127.0.0.1", listen_port))
        self._server.settimeout(0.2)
        self.port = int(self._server.getsockname()[1])
        self.counters = LinkCounters()
        self._lock = threading.Lock()
        self._conns: list[tuple[socket.socket, socket.socket]] = []
        self._cut = self._dropping = False
        self._delay_s = 0.0
        self._rate: float | None = None
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._accept_loop, name=f"link-{self.port}", daemon=True)

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def start(self) -> FaultyLink:
        self._thread.start()
        return self

    def close(self) -> None:
        self._closed.set()
        self._thread.join(timeout=5.0)
        self._server.close()
        self._close_all()

    def __enter__(self) -> FaultyLink:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ the faults
    def cut(self) -> None:
        """A partition: every connection closed now, new ones refused until `heal`."""
        with self._lock:
            self._cut = True
        self._close_all()

    def blackhole(self) -> None:
        """A half-open link: connections stay up, nothing passes either way until `heal`."""
        with self._lock:
            self._dropping = True

    def delay(self, seconds: float) -> None:
        """Every byte from now on delivered `seconds` after it was received (0: none)."""
        if not seconds >= 0:
            raise ValueError(f"a delay must be >= 0 s, got {seconds!r}")
        with self._lock:
            self._delay_s = float(seconds)

    def throttle(self, bytes_per_s: float | None) -> None:
        """At most `bytes_per_s` each way per connection (None: no limit)."""
        if bytes_per_s is not None and not bytes_per_s > 0:
            raise ValueError(f"a throttle must be > 0 bytes/s, got {bytes_per_s!r}")
        with self._lock:
            self._rate = bytes_per_s

    def heal(self) -> None:
        """Every fault off: connections accepted, bytes passed at once and unthrottled."""
        with self._lock:
            self._cut = self._dropping = False
            self._delay_s, self._rate = 0.0, None

    @property
    def open_connections(self) -> int:
        with self._lock:
            return len(self._conns)

    # ------------------------------------------------------------------ the relay
    def _accept_loop(self) -> None:
        while not self._closed.is_set():
            try:
                client, _ = self._server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            with self._lock:
                cut = self._cut
            if cut:
                self.counters.refused += 1
                _close(client)
                continue
            try:
                upstream = socket.create_connection(self.upstream, timeout=5.0)
            except OSError:
                self.counters.refused += 1
                _close(client)
                continue
            upstream.settimeout(None)
            client.settimeout(None)
            with self._lock:
                self._conns.append((client, upstream))
            self.counters.accepted += 1
            for src, dst, up in ((client, upstream, True), (upstream, client, False)):
                q: queue.Queue[tuple[float, bytes] | None] = queue.Queue()
                threading.Thread(target=self._read, args=(src, q, up), daemon=True).start()
                threading.Thread(target=self._write, args=(dst, q, (client, upstream)), daemon=True).start()

    def _read(self, src: socket.socket, q: queue.Queue[tuple[float, bytes] | None], up: bool) -> None:
        try:
            while True:
                data = src.recv(_CHUNK)
                if not data:
                    break
                with self._lock:
                    dropping = self._dropping
                if dropping:
                    self.counters.dropped += len(data)
                    continue
                if up:
                    self.counters.bytes_up += len(data)
                else:
                    self.counters.bytes_down += len(data)
                q.put((time.monotonic(), data))
        except OSError:
            pass
        q.put(None)

    def _write(self, dst: socket.socket, q: queue.Queue[tuple[float, bytes] | None],
               pair: tuple[socket.socket, socket.socket]) -> None:
        try:
            while (item := q.get()) is not None:
                received, data = item
                with self._lock:
                    delay_s, rate = self._delay_s, self._rate
                wait = received + delay_s - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                if rate is not None:  # store and forward at the rate: a chunk takes len / rate to pass
                    time.sleep(len(data) / rate)
                dst.sendall(data)
        except OSError:
            pass
        self._drop(pair)

    def _drop(self, pair: tuple[socket.socket, socket.socket]) -> None:
        with self._lock:
            if pair in self._conns:
                self._conns.remove(pair)
        for s in pair:
            _close(s)

    def _close_all(self) -> None:
        with self._lock:
            conns, self._conns = self._conns, []
        for pair in conns:
            for s in pair:
                _close(s)


def _close(s: socket.socket) -> None:
    with contextlib.suppress(OSError):
        s.shutdown(socket.SHUT_RDWR)
    with contextlib.suppress(OSError):
        s.close()
