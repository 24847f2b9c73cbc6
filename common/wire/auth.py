"""Per-run message authentication: every payload on a run's keys carries an HMAC-SHA256 tag.

The tag covers the key expression the payload is put on (or answered on) and the payload itself,
under a secret shared by the run's roles only:

    sealed = body + b"QRA1" + HMAC-SHA256(secret, key + b"\\0" + body)

so a peer that can reach the Zenoh port but does not hold the secret can neither forge a message
nor move a genuine one to another key (a rollout of actor `a0` re-put on `a1`'s key, weights
re-put on the acks key). Replays of genuine messages are the receivers' business: the learner
accepts each (actor, incarnation, sequence number) once, actors load only newer weight versions.

`launch.local` draws a fresh secret per launch and hands it to its children in the environment
(`QROUTE_RUN_SECRET`, never on a command line, where `ps` would show it). A role started by hand
reads the same variable, or `--secret-file`; without either it runs unauthenticated and says so
(fine on a machine of one's own; across machines use a secret and mutual TLS, docs/security.md).
Confidentiality is TLS's job, not this module's.
"""

from __future__ import annotations

import argparse
import hashlib
import hmac
import logging
import os
import secrets
import time
from collections.abc import Sequence

from common.errors import ConfigError
from common.wire.messages import WireError
from common.wire.signing import read_key_file, strip_signature

log = logging.getLogger(__name__)

ENV = "QROUTE_RUN_SECRET"
IDENTITY_ENV = "QROUTE_IDENTITY"  # "ID:HEX": a role's own identity key (launch.local's actors)
MAGIC = b"QRA1"
QUERY = "query:"  # prefixed to the key a query token is sealed for: never a message's own tag
QUERY_WINDOW_S = 300.0
TAG_BYTES = 32
TRAILER = len(MAGIC) + TAG_BYTES


def new_secret() -> str:
    """A fresh run secret: 32 random bytes as hex."""
    return secrets.token_hex(32)


QPU = "qpu"  # the QPU gateway's service: its own secret, derived from the run secret
SERVICES = (QPU,)


def service_secret(secret: bytes, service: str) -> bytes:
    """The secret of a service (the QPU gateway) under the run secret: the service holds it instead
    of the run secret, so it can check (and derive) its clients' keys for that service but not
    the keys the learner checks rollouts by: a gateway can speak for no actor to the learner."""
    return hmac.new(secret, b"qroute service\0" + service.encode(), hashlib.sha256).digest()


def identity_key(secret: bytes, ident: str) -> bytes:
    """The key of identity `ident` (an actor id, a gateway client) under the run secret: only a
    holder of the run secret can derive it, so a role given its own key alone can speak only as
    itself."""
    return hmac.new(secret, b"qroute identity\0" + ident.encode(), hashlib.sha256).digest()


class RunAuth:
    """Seal and open a run's payloads; `RunAuth(None)` passes them through unchanged.

    With the run secret (the learner, the gateway, `launch.local`'s own checks) it seals and opens
    the run's messages and can derive any identity's key (`for_identity`); with an identity's key
    alone (`RunAuth(key, identity=ID)`: an actor started by `launch.local`) it seals and opens only
    what that identity says and is told: its rollouts, its gateway jobs and their replies."""

    def __init__(self, secret: bytes | None, identity: str | None = None,
                 services: dict[str, bytes] | None = None) -> None:
        """`services`: with an identity, its keys for the services (the QPU gateway's jobs)."""
        if secret is not None and len(secret) < 16:
            raise ConfigError("a run secret must have at least 16 bytes")
        self._secret = secret
        self.identity = identity  # set: `secret` is this identity's key, not the run secret
        self._services = dict(services or {})
        self._derived: dict[str, RunAuth] = {}

    def for_service(self, service: str) -> RunAuth:
        """The auth of `service` (the QPU gateway's jobs, replies and statistics): from the run
        secret, the service's own secret (`service_secret`); from an identity's key, that identity's
        key for the service (ConfigError when it was given none); unchanged without a secret."""
        if self._secret is None:
            return self
        if self.identity is None:
            return RunAuth(service_secret(self._secret, service))
        key = self._services.get(service)
        if key is None:
            raise ConfigError(f"the identity {self.identity!r} holds no key for the {service} service (give it an "
                              "identity written by launch.local or python -m common.wire.auth)")
        return RunAuth(key, self.identity)

    @property
    def enabled(self) -> bool:
        return self._secret is not None

    @property
    def holds_run_secret(self) -> bool:
        return self._secret is not None and self.identity is None

    def for_identity(self, ident: str) -> RunAuth:
        """The auth that seals and opens as `ident`: derived from the run secret (cached, at most
        4,096), this auth itself when it is that identity's, WireError for any other identity."""
        if self._secret is None:
            return self
        if self.identity is not None:
            if ident != self.identity:
                raise WireError(f"this role holds the key of {self.identity!r} only, not of {ident!r}")
            return self
        got = self._derived.get(ident)
        if got is None:
            got = RunAuth(identity_key(self._secret, ident), ident)
            self._derived[ident] = got
            while len(self._derived) > 4096:
                del self._derived[next(iter(self._derived))]
        return got

    @classmethod
    def from_text(cls, text: str | None, where: str) -> RunAuth:
        if text is None or not text.strip():
            return cls(None)
        text = text.strip()
        try:
            secret = bytes.fromhex(text)
        except ValueError:
            raise ConfigError(f"{where}: the run secret must be hex (e.g. `openssl rand -hex 32`)") from None
        if len(secret) < 16:
            raise ConfigError(f"{where}: the run secret must have at least 32 hex digits")
        return cls(secret)

    @classmethod
    def from_env(cls, secret_file: str | None = None, identity_file: str | None = None) -> RunAuth:
        """The run secret of `--secret-file`, else an identity's key of `--identity-file`, else of
        $QROUTE_RUN_SECRET, else of $QROUTE_IDENTITY, else none (unauthenticated)."""
        if secret_file:
            auth = cls.from_text(read_key_file(secret_file, "the secret file"), secret_file)
            if not auth.enabled:
                raise ConfigError(f"the secret file {secret_file} is empty")
            return auth
        if identity_file:
            return cls.from_identity(read_key_file(identity_file, "the identity file"), identity_file)
        if os.environ.get(ENV, "").strip():
            return cls.from_text(os.environ.get(ENV), f"${ENV}")
        if os.environ.get(IDENTITY_ENV, "").strip():
            return cls.from_identity(os.environ[IDENTITY_ENV], f"${IDENTITY_ENV}")
        return cls(None)

    @classmethod
    def from_identity(cls, text: str, where: str) -> RunAuth:
        """An identity's keys as `identity_text` writes them: "ID:HEX" then ",SERVICE:HEX" for each
        service."""
        parts = []
        for part in text.strip().split(","):
            name, _, hexkey = part.strip().partition(":")
            try:
                parts.append((name, bytes.fromhex(hexkey)))
            except ValueError:
                parts.append((name, b""))
        (ident, own), *services = parts
        names = [name for name, _ in services]
        if not all(name and len(key) == 32 for name, key in parts) or not set(names) <= set(SERVICES) \
                or len(set(names)) != len(names):
            raise ConfigError(f"{where}: not an identity key (ID:64 hex digits[,qpu:64 hex digits], from "
                              "python -m common.wire.auth)")
        return cls(own, ident, dict(services))

    def identity_text(self, ident: str) -> str:
        """What a role that speaks as `ident` alone is given (needs the run secret): its key for the
        learner, then its key for each service."""
        if not self.holds_run_secret:
            raise ConfigError("deriving an identity's key needs the run secret")
        assert self._secret is not None
        parts = [f"{ident}:{identity_key(self._secret, ident).hex()}"]
        parts += [f"{svc}:{identity_key(service_secret(self._secret, svc), ident).hex()}" for svc in SERVICES]
        return ",".join(parts)

    def service_text(self, service: str) -> str:
        """What the service's own role is given instead of the run secret (hex; needs the run secret)."""
        if not self.holds_run_secret:
            raise ConfigError("deriving a service's secret needs the run secret")
        assert self._secret is not None
        return service_secret(self._secret, service).hex()

    def _tag(self, key: str, body: bytes) -> bytes:
        assert self._secret is not None
        h = hmac.new(self._secret, key.encode(), hashlib.sha256)
        h.update(b"\0")
        h.update(body)  # no concatenated copy of a multi-MB payload
        return h.digest()

    @staticmethod
    def untagged(payload: bytes) -> bytes:
        """The payload with its run tag cut off, NOT checked (a learner's signature is left on for
        its own check: what an actor holding only its identity key does with the learner's weights)."""
        if len(payload) >= TRAILER and payload[-TRAILER:-TAG_BYTES] == MAGIC:
            return payload[:-TRAILER]
        return payload

    @staticmethod
    def unverified_body(payload: bytes) -> bytes:
        """The body of a payload with its tag (and a learner's signature) cut off, NOT checked: for
        monitors and tests that hold no secret and only read (a version number, say); never for
        anything that acts."""
        return strip_signature(RunAuth.untagged(payload))

    def seal(self, key: str, body: bytes) -> bytes:
        if self._secret is None:
            return body
        return body + MAGIC + self._tag(key, body)

    def query_token(self, key: str) -> bytes:
        """The payload of a query on `key`: the time and who asks (this identity, or "run" for a
        holder of the run secret), sealed with the asker's key (empty without a secret). A role that
        answers with what only the run may read (weights, configuration, statistics) checks it."""
        if not self.enabled:
            return b""
        ident = self.identity or "run"
        return self.for_identity(ident).seal(QUERY + key, time.time_ns().to_bytes(8, "big") + ident.encode())

    def check_query(self, key: str, payload: bytes | None) -> str:
        """Who asked (WireError unless `payload` is a `query_token` for `key` of a run member, made
        within QUERY_WINDOW_S of now, either way: clocks of two hosts differ). Without a secret
        every query passes ("")."""
        if not self.enabled:
            return ""
        raw = payload or b""
        head = RunAuth.untagged(raw)  # read to know whose key checks it; the tag is checked next
        if head is raw or len(head) < 9:
            raise WireError("query: not a query token")
        try:
            ident = head[8:].decode()
        except UnicodeDecodeError:
            raise WireError("query: not a query token") from None
        body = self.for_identity(ident).open(QUERY + key, raw)
        age = abs(time.time_ns() - int.from_bytes(body[:8], "big")) / 1e9
        if age > QUERY_WINDOW_S:
            raise WireError(f"query: a token {age:.0f} s from now (a replay, or a clock far off)")
        return ident

    def open(self, key: str, payload: bytes) -> bytes:
        """The body of a payload received on `key`; WireError when its tag is missing or wrong."""
        if self._secret is None:
            if len(payload) >= TRAILER and payload[-TRAILER:-TAG_BYTES] == MAGIC:
                raise WireError("a sealed message, but this role has no run secret (set QROUTE_RUN_SECRET)")
            return payload
        if len(payload) < TRAILER or payload[-TRAILER:-TAG_BYTES] != MAGIC:
            raise WireError("unauthenticated: the message carries no run tag")
        body, tag = payload[:-TRAILER], payload[-TAG_BYTES:]
        if not hmac.compare_digest(tag, self._tag(key, body)):
            raise WireError(f"unauthenticated: bad run tag for {key}")
        return body


def add_auth_args(ap: argparse.ArgumentParser, identity: bool = False) -> None:
    ap.add_argument("--secret-file", default=None, metavar="FILE",
                    help=f"the run secret (hex, a file only its owner reads); default ${ENV}; none: messages "
                         "are not authenticated, which is refused beyond loopback without --insecure")
    if identity:
        ap.add_argument("--identity-file", default=None, metavar="FILE",
                        help=f"instead of the run secret, this role's own key (ID:HEX, a file only its owner "
                             f"reads, from python -m common.wire.auth); default ${IDENTITY_ENV}")
    ap.add_argument("--insecure", action="store_true",
                    help="listen beyond loopback without a run secret (any peer that reaches the port can forge)")


def is_loopback(endpoint: str) -> bool:
    """Whether a Zenoh endpoint ("tcp/127.0.0.1:7447", "tls/[::1]:7447", "tcp/localhost:1") names
    a loopback address; anything else (0.0.0.0, a host name, an interface) counts as beyond."""
    locator = endpoint.split("#", 1)[0].split("?", 1)[0]
    host = locator.split("/", 1)[-1].rsplit(":", 1)[0].strip("[]")
    return host == "localhost" or host == "::1" or host.startswith("127.")


def auth_from_args(args: argparse.Namespace, role: str) -> RunAuth:
    """The role's run secret; without one, a role that listens beyond loopback refuses to start
    unless `--insecure` says it means it (docs/security.md, fail closed)."""
    auth = RunAuth.from_env(args.secret_file, getattr(args, "identity_file", None))
    beyond = [e for e in getattr(args, "listen", None) or [] if not is_loopback(e)]
    if beyond and not auth.enabled and not args.insecure:
        raise ConfigError(f"{role}: listening on {', '.join(beyond)} without a run secret would let any peer that "
                          f"reaches it forge messages: set ${ENV} or --secret-file (or --insecure if you mean it)")
    if not auth.enabled:
        log.warning("%s: no run secret: messages are neither signed nor checked (launch.local hands one out; "
                    "set $%s or --secret-file when starting roles by hand)", role, ENV)
    return auth


def main(argv: Sequence[str] | None = None) -> int:
    """Write identity keys derived from a run secret: DIR/ID.identity (0600) for each ID, to give
    each actor (or gateway client) its own and nothing else (`--identity-file`)."""
    from pathlib import Path

    from common.wire.signing import write_private

    ap = argparse.ArgumentParser(prog="python -m common.wire.auth", description=main.__doc__)
    ap.add_argument("out", help="folder for the ID.identity files")
    ap.add_argument("--secret-file", required=True, metavar="FILE", help="the run secret")
    ap.add_argument("--ids", nargs="+", required=True, help="actor ids (and gateway client ids)")
    ap.add_argument("--gateway", action="store_true",
                    help="also DIR/qpu.secret: the QPU gateway's own secret, to give it instead of the run secret")
    args = ap.parse_args(argv)
    auth = RunAuth.from_env(args.secret_file)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for ident in args.ids:
        if not ident or "/" in ident or ident.startswith("."):
            raise ConfigError(f"bad identity {ident!r}")
        write_private(out / f"{ident}.identity", (auth.identity_text(ident) + "\n").encode())
    if args.gateway:
        write_private(out / "qpu.secret", (auth.service_text(QPU) + "\n").encode())
    print(f"wrote {len(args.ids)} identity files in {out} (each for its role alone)"
          + (" and qpu.secret (the gateway's, as its --secret-file)" if args.gateway else ""))
    return 0


if __name__ == "__main__":
    import sys

    from common.errors import run_main

    sys.exit(run_main(main))
