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

from common.errors import ConfigError
from common.wire.messages import WireError
from common.wire.signing import read_key_file, strip_signature

log = logging.getLogger(__name__)

ENV = "QROUTE_RUN_SECRET"
MAGIC = b"QRA1"
QUERY = "query:"  # prefixed to the key a query token is sealed for: never a message's own tag
QUERY_WINDOW_S = 300.0
TAG_BYTES = 32
TRAILER = len(MAGIC) + TAG_BYTES


def new_secret() -> str:
    """A fresh run secret: 32 random bytes as hex."""
    return secrets.token_hex(32)


class RunAuth:
    """Seal and open a run's payloads; `RunAuth(None)` passes them through unchanged."""

    def __init__(self, secret: bytes | None) -> None:
        if secret is not None and len(secret) < 16:
            raise ConfigError("a run secret must have at least 16 bytes")
        self._secret = secret

    @property
    def enabled(self) -> bool:
        return self._secret is not None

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
    def from_env(cls, secret_file: str | None = None) -> RunAuth:
        """The secret of `--secret-file`, else of $QROUTE_RUN_SECRET, else none (unauthenticated)."""
        if secret_file:
            auth = cls.from_text(read_key_file(secret_file, "the secret file"), secret_file)
            if not auth.enabled:
                raise ConfigError(f"the secret file {secret_file} is empty")
            return auth
        return cls.from_text(os.environ.get(ENV), f"${ENV}")

    def _tag(self, key: str, body: bytes) -> bytes:
        assert self._secret is not None
        h = hmac.new(self._secret, key.encode(), hashlib.sha256)
        h.update(b"\0")
        h.update(body)  # no concatenated copy of a multi-MB payload
        return h.digest()

    @staticmethod
    def unverified_body(payload: bytes) -> bytes:
        """The body of a payload with its tag (and a learner's signature) cut off, NOT checked: for
        monitors and tests that hold no secret and only read (a version number, say); never for
        anything that acts."""
        if len(payload) >= TRAILER and payload[-TRAILER:-TAG_BYTES] == MAGIC:
            payload = payload[:-TRAILER]
        return strip_signature(payload)

    def seal(self, key: str, body: bytes) -> bytes:
        if self._secret is None:
            return body
        return body + MAGIC + self._tag(key, body)

    def query_token(self, key: str) -> bytes:
        """The payload of a query on `key`: the time, sealed (empty without a secret). A role that
        answers with what only the run may read (weights, configuration, statistics) checks it."""
        return self.seal(QUERY + key, time.time_ns().to_bytes(8, "big")) if self.enabled else b""

    def check_query(self, key: str, payload: bytes | None) -> None:
        """WireError unless `payload` is a `query_token` for `key` made within QUERY_WINDOW_S of now
        (either way: clocks of two hosts differ). Without a secret every query passes."""
        if not self.enabled:
            return
        body = self.open(QUERY + key, payload or b"")
        if len(body) != 8:
            raise WireError("query: not a query token")
        age = abs(time.time_ns() - int.from_bytes(body, "big")) / 1e9
        if age > QUERY_WINDOW_S:
            raise WireError(f"query: a token {age:.0f} s from now (a replay, or a clock far off)")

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


def add_auth_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--secret-file", default=None, metavar="FILE",
                    help=f"the run secret (hex, a file only its owner reads); default ${ENV}; none: messages "
                         "are not authenticated, which is refused beyond loopback without --insecure")
    ap.add_argument("--insecure", action="store_true",
                    help="listen beyond loopback without a run secret (any peer that reaches the port can forge)")


def is_loopback(endpoint: str) -> bool:
    """Whether a Zenoh endpoint ("tcp/127.0.0.1:7447", "tls/[::1]:7447", "tcp/localhost:1") names
    a loopback address; anything else (0.0.0.0, a host name, an interface) counts as beyond."""
    locator = endpoint.split("#", 1)[0].split("?", 1)[0]
    host = locator.split("/", 1)[-1].rsplit(":", 1)[0].strip("[]")
    return host == "localhost" or host == "::1" or host.startswith("127.")


def auth_from_args(a: argparse.Namespace, role: str) -> RunAuth:
    """The role's run secret; without one, a role that listens beyond loopback refuses to start
    unless `--insecure` says it means it (docs/security.md, fail closed)."""
    auth = RunAuth.from_env(a.secret_file)
    beyond = [e for e in getattr(a, "listen", None) or [] if not is_loopback(e)]
    if beyond and not auth.enabled and not a.insecure:
        raise ConfigError(f"{role}: listening on {', '.join(beyond)} without a run secret would let any peer that "
                          f"reaches it forge messages: set ${ENV} or --secret-file (or --insecure if you mean it)")
    if not auth.enabled:
        log.warning("%s: no run secret: messages are neither signed nor checked (launch.local hands one out; "
                    "set $%s or --secret-file when starting roles by hand)", role, ENV)
    return auth
