"""A Zenoh router for a run: the roles join it in client mode instead of meeting as peers.

    python -m common.wire.router --listen tls/0.0.0.0:7447 --tls-ca ca.pem --tls-cert router.pem \\
        --tls-key router.key --acl docs/zenoh/acl.json5
    python -m learner --mode client --connect tls/ROUTER:7447 ...   (and each actor, the gateway)

The router holds no run secret and needs none: every payload is sealed by the role that sent it
(common/wire/auth.py) and checked by the role that receives it, so a router can drop or delay
messages but cannot forge one, and a replayed one is refused by its sequence number. What it can
do is enforce who may send what: with mutual TLS and `--acl`, the access control judges each
client by its certificate's name at the router, the one place every message passes (the
clients then need no ACL of their own: docs/security.md). It listens on 127.0.0.1 unless told
otherwise; beyond loopback it needs mutual TLS (or `--insecure` if you mean it). Multicast
scouting is off, as for every role; SIGTERM or Ctrl-C closes it.
"""

from __future__ import annotations

import argparse
import logging
import threading
from collections.abc import Sequence

from common.errors import ConfigError, run_main
from common.role import stop_on_signals
from common.wire.auth import is_loopback
from common.wire.session import DEFAULT_PORT, add_zenoh_args, open_session, tls_from_args

log = logging.getLogger("qroute.router")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m common.wire.router", description=__doc__.split("\n\n")[0])
    add_zenoh_args(ap)
    ap.add_argument("--insecure", action="store_true",
                    help="listen beyond loopback without mutual TLS (anyone who reaches the port joins the run's "
                         "traffic; the roles' seals still refuse what they did not send)")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.mode not in ("peer", "router"):  # --mode is the shared zenoh option; a router is a router
        raise ConfigError(f"the router runs in router mode, got --mode {args.mode}")
    listen = args.listen or [f"tcp/127.0.0.1:{DEFAULT_PORT}"]
    tls = tls_from_args(args)
    beyond = [e for e in listen if not is_loopback(e)]
    if beyond and tls is None and not args.insecure:
        raise ConfigError(f"the router would listen beyond loopback ({', '.join(beyond)}) without mutual TLS: give "
                          "--tls-ca, --tls-cert and --tls-key (or --insecure if you mean it)")
    stop = threading.Event()
    stop_on_signals(stop, "router")
    session = open_session(listen, args.connect, "router", args.zenoh_config, tls, args.acl)
    try:
        print(f"router {session.info.zid()} listening on {', '.join(listen)}"
              + (" (mutual TLS" + (", access control)" if args.acl else ")") if tls else ""), flush=True)
        stop.wait()
    finally:
        session.close()
    log.info("router stopped")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
