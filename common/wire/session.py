"""Zenoh sessions with the project's safe defaults: peer mode, multicast scouting off, loopback only.

Zenoh's own default configuration multicasts scouting packets and listens on every interface;
qroute never uses it. A user opts into more with explicit `--listen` / `--connect` endpoints
(e.g. `tcp/0.0.0.0:7447` on the learner host, `tcp/HOST:7447` on the others), a router
(`--mode client --connect tcp/ROUTER:7447`) or TLS endpoints (`tls/HOST:7447` with
`--zenoh-config` pointing at a JSON5 file holding the certificates).
"""

from __future__ import annotations

import argparse
import json
import re
import socket
from collections.abc import Sequence
from pathlib import Path

import zenoh

from common.errors import ConfigError

DEFAULT_PORT = 7447
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/\S+$")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def check_endpoints(endpoints: Sequence[str], what: str) -> list[str]:
    out = []
    for e in endpoints:
        if not _ENDPOINT.match(e):
            raise ConfigError(f"bad {what} endpoint {e!r} (expected e.g. tcp/127.0.0.1:7447)")
        out.append(e)
    return out


def make_config(listen: Sequence[str] = (), connect: Sequence[str] = (), mode: str = "peer",
                config_file: str | None = None) -> zenoh.Config:
    """A zenoh.Config: `mode`, multicast scouting off, the given endpoints (none: listen on a
    loopback port chosen by the OS only when nothing is given to connect to)."""
    if mode not in ("peer", "client", "router"):
        raise ConfigError(f"bad zenoh mode {mode!r} (peer, client or router)")
    if config_file:
        path = Path(config_file)
        if not path.is_file():
            raise ConfigError(f"zenoh config file {config_file} not found")
        try:
            cfg = zenoh.Config.from_file(str(path))
        except Exception as exc:
            raise ConfigError(f"zenoh config file {config_file}: {exc}") from None
    else:
        cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    listen = check_endpoints(listen, "listen")
    connect = check_endpoints(connect, "connect")
    if mode != "client":
        cfg.insert_json5("listen/endpoints", json.dumps(listen or ["tcp/127.0.0.1:0"]))
    cfg.insert_json5("connect/endpoints", json.dumps(connect))
    return cfg


def open_session(listen: Sequence[str] = (), connect: Sequence[str] = (), mode: str = "peer",
                 config_file: str | None = None) -> zenoh.Session:
    cfg = make_config(listen, connect, mode, config_file)
    try:
        return zenoh.open(cfg)
    except Exception as exc:  # e.g. the listen port is taken
        raise ConfigError(f"cannot open a zenoh session (listen {list(listen)}, connect {list(connect)}): "
                          f"{exc}") from None


def add_zenoh_args(ap: argparse.ArgumentParser) -> None:
    g = ap.add_argument_group("zenoh")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on (default: a free port on 127.0.0.1)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint of a peer or router to connect to, e.g. tcp/127.0.0.1:7447")
    g.add_argument("--mode", default="peer", help="zenoh mode: peer (default), client or router")
    g.add_argument("--zenoh-config", default=None, help="JSON5 zenoh config (TLS certificates etc.)")


def session_from_args(a: argparse.Namespace) -> zenoh.Session:
    return open_session(a.listen, a.connect, a.mode, a.zenoh_config)
