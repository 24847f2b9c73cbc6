"""Zenoh sessions with the project's safe defaults: peer mode, multicast scouting off, loopback only.

Zenoh's own default configuration multicasts scouting packets and listens on every interface;
qroute never uses it. A user opts into more with explicit `--listen` / `--connect` endpoints, a
router (`--mode client --connect tcp/ROUTER:7447`), and across machines mutual TLS plus access
control (docs/security.md): `tls/HOST:7447` endpoints with `--tls-ca CA.pem --tls-cert NAME.pem
--tls-key NAME.key` (each side proves its certificate, signed by the run's CA: a peer without one
cannot connect) and `--acl docs/zenoh/acl.json5` (who may put what, by certificate name).
"""

from __future__ import annotations

import argparse
import json
import re
import socket
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import zenoh

from common.errors import ConfigError

DEFAULT_PORT = 7447
_ENDPOINT = re.compile(r"(tcp|udp|tls|quic|ws|unixsock-stream)/\S+")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def check_endpoints(endpoints: Sequence[str], what: str) -> list[str]:
    out = []
    for e in endpoints:
        if not _ENDPOINT.fullmatch(e):
            raise ConfigError(f"bad {what} endpoint {e!r} (expected e.g. tcp/127.0.0.1:7447)")
        out.append(e)
    return out


@dataclass(frozen=True)
class Tls:
    """Mutual TLS: the run CA's certificate and this peer's certificate and key (PEM files)."""

    ca: str
    cert: str
    key: str

    def check(self) -> Tls:
        for what, path in (("--tls-ca", self.ca), ("--tls-cert", self.cert), ("--tls-key", self.key)):
            if not Path(path).is_file():
                raise ConfigError(f"{what} {path}: no such file")
        return self


MAX_MESSAGE_BYTES = 64 << 20
"""The largest message a session receives, far above a weights message (2.8 MB for the Kool model)
and a rollout batch (`RolloutBatch.max_bytes`); Zenoh's default is 1 GiB."""
MAX_SESSIONS = 256  # open sessions a role accepts (a run's actors, gateway and monitors); Zenoh's: 1,000
MAX_PENDING = 32  # sessions being opened at once; Zenoh's: 100
SHARED_MEMORY = False
"""Zenoh's shared-memory transport, off: with it on (Zenoh 1.x's default), every process makes a
16 MiB pool in /dev/shm for its large messages and every process that receives from it maps that
pool, and keeps the mapping after the sender dies, so each restart of a peer cost the router and
each role that heard from it 19 MB for good (a learner +19.3 MB per actor `kill -9`, the router
the same, linear over seven kills: docs/results/reliability.md); and a payload in a pool its
sender can still write is not the bytes the receiver checked. Loopback TCP carries it instead."""


def _base_config(config_file: str | None) -> zenoh.Config:
    """The user's --zenoh-config (its own limits and shared memory), else Zenoh's defaults with the
    project's limits (Zenoh's own: 1 GiB messages, 1,000 sessions) and no shared memory."""
    if config_file:
        path = Path(config_file)
        if not path.is_file():
            raise ConfigError(f"zenoh config file {config_file} not found")
        try:
            return zenoh.Config.from_file(str(path))
        except Exception as exc:
            raise ConfigError(f"zenoh config file {config_file}: {exc}") from None
    cfg = zenoh.Config()
    cfg.insert_json5("transport/link/rx/max_message_size", str(MAX_MESSAGE_BYTES))
    cfg.insert_json5("transport/unicast/max_sessions", str(MAX_SESSIONS))
    cfg.insert_json5("transport/unicast/accept_pending", str(MAX_PENDING))
    cfg.insert_json5("transport/shared_memory/enabled", json.dumps(SHARED_MEMORY))
    return cfg


def make_config(listen: Sequence[str] = (), connect: Sequence[str] = (), mode: str = "peer",
                config_file: str | None = None, tls: Tls | None = None, acl: str | None = None) -> zenoh.Config:
    """A zenoh.Config: `mode`, multicast scouting off, the given endpoints (none: listen on a
    loopback port chosen by the OS only when nothing is given to connect to), mutual TLS with
    `tls`, the access control block of the JSON5 file `acl`."""
    if mode not in ("peer", "client", "router"):
        raise ConfigError(f"bad zenoh mode {mode!r} (peer, client or router)")
    cfg = _base_config(config_file)
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    listen = check_endpoints(listen, "listen")
    connect = check_endpoints(connect, "connect")
    if mode != "client":
        cfg.insert_json5("listen/endpoints", json.dumps(listen or ["tcp/127.0.0.1:0"]))
    cfg.insert_json5("connect/endpoints", json.dumps(connect))
    if tls is not None:
        tls.check()
        base = "transport/link/tls"
        cfg.insert_json5(f"{base}/root_ca_certificate", json.dumps(str(Path(tls.ca).resolve())))
        cfg.insert_json5(f"{base}/enable_mtls", "true")
        for side in ("listen", "connect"):
            cfg.insert_json5(f"{base}/{side}_certificate", json.dumps(str(Path(tls.cert).resolve())))
            cfg.insert_json5(f"{base}/{side}_private_key", json.dumps(str(Path(tls.key).resolve())))
    elif any(e.startswith("tls/") for e in (*listen, *connect)) and not config_file:
        raise ConfigError("tls/ endpoints need --tls-ca, --tls-cert and --tls-key (or a --zenoh-config)")
    if acl:
        try:
            cfg.insert_json5("access_control", Path(acl).read_text())
        except OSError as exc:
            raise ConfigError(f"--acl {acl}: {exc.strerror}") from None
        except Exception as exc:
            raise ConfigError(f"--acl {acl}: not a Zenoh access_control block ({exc})") from None
    return cfg


def open_session(listen: Sequence[str] = (), connect: Sequence[str] = (), mode: str = "peer",
                 config_file: str | None = None, tls: Tls | None = None, acl: str | None = None) -> zenoh.Session:
    cfg = make_config(listen, connect, mode, config_file, tls, acl)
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
    g.add_argument("--zenoh-config", default=None, help="a JSON5 zenoh config to start from")
    g.add_argument("--tls-ca", default=None, metavar="PEM", help="mutual TLS: the run CA's certificate")
    g.add_argument("--tls-cert", default=None, metavar="PEM", help="mutual TLS: this role's certificate")
    g.add_argument("--tls-key", default=None, metavar="PEM", help="mutual TLS: this role's private key")
    g.add_argument("--acl", default=None, metavar="JSON5", help="Zenoh access control (docs/zenoh/acl.json5)")


def tls_from_args(args: argparse.Namespace) -> Tls | None:
    given = [args.tls_ca, args.tls_cert, args.tls_key]
    if not any(given):
        return None
    if not all(given):
        raise ConfigError("mutual TLS needs all three of --tls-ca, --tls-cert and --tls-key")
    return Tls(args.tls_ca, args.tls_cert, args.tls_key).check()


def session_from_args(args: argparse.Namespace) -> zenoh.Session:
    return open_session(args.listen, args.connect, args.mode, args.zenoh_config, tls_from_args(args), args.acl)
