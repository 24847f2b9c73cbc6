"""The learner's signature on what only the learner may say: weights and acknowledgements.

The run secret (common/wire/auth.py) is shared by every role, so it tells a message from the run
apart from a stranger's, not the learner's from an actor's. Weights and acks therefore also carry
an Ed25519 signature by a key only the learner holds; actors hold the public key alone:

    signed = body + b"QRS1" + life (8 bytes, big-endian) + Ed25519(SHA-256(key + b"\\0" + life + body))

and the run tag seals `signed` as any payload. `life` is the learner process's start time in
nanoseconds: an actor believes the newest life it has seen, and within a life only newer
versions, so weights or acks captured before a learner restart (a `--resume` included) are
refused after it, and the resumed learner's versions are taken even where they are lower.

`launch.local` draws a key pair per launch: the private key reaches the learner alone
($QROUTE_LEARNER_KEY), the public key every role ($QROUTE_LEARNER_PUBKEY). Roles started by
hand take `--learner-key FILE` (the learner; a file only its owner reads) and `--learner-pubkey
FILE` (actors); `python -m common.wire.signing DIR` writes a pair.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from common.errors import ConfigError
from common.wire.messages import WireError

KEY_ENV = "QROUTE_LEARNER_KEY"
PUB_ENV = "QROUTE_LEARNER_PUBKEY"
SIG_MAGIC = b"QRS1"
LIFE_BYTES = 8
SIG_BYTES = 64
SIG_TRAILER = len(SIG_MAGIC) + LIFE_BYTES + SIG_BYTES


def _ed25519():  # type: ignore[no-untyped-def]
    try:
        from cryptography.hazmat.primitives.asymmetric import ed25519
    except ImportError:
        raise ConfigError("the learner's signature needs the `cryptography` package (pip install cryptography)") \
            from None
    return ed25519


def _message(key: str, life: bytes, body: bytes) -> bytes:
    """What is signed: the SHA-256 of (key, life, body), hashed in one pass without copying a
    multi-MB body (Ed25519 over the body itself would hash it twice)."""
    h = hashlib.sha256(key.encode())
    h.update(b"\0" + life)
    h.update(body)
    return h.digest()


class LearnerSigner:
    """The learner's private key and its life (this process's start time, ns)."""

    def __init__(self, private_hex: str, where: str, life: int | None = None) -> None:
        try:
            raw = bytes.fromhex(private_hex.strip())
            self._key = _ed25519().Ed25519PrivateKey.from_private_bytes(raw)
        except ValueError:
            raise ConfigError(f"{where}: not an Ed25519 private key in hex (64 hex digits)") from None
        self.life = time.time_ns() if life is None else life

    @classmethod
    def new(cls) -> LearnerSigner:
        from cryptography.hazmat.primitives import serialization as s

        raw = _ed25519().Ed25519PrivateKey.generate().private_bytes(s.Encoding.Raw, s.PrivateFormat.Raw,
                                                                   s.NoEncryption())
        return cls(raw.hex(), "a new key")

    @property
    def private_hex(self) -> str:
        from cryptography.hazmat.primitives import serialization as s

        return self._key.private_bytes(s.Encoding.Raw, s.PrivateFormat.Raw, s.NoEncryption()).hex()

    @property
    def public_hex(self) -> str:
        from cryptography.hazmat.primitives import serialization as s

        return self._key.public_key().public_bytes(s.Encoding.Raw, s.PublicFormat.Raw).hex()

    def sign(self, key: str, body: bytes) -> bytes:
        life = self.life.to_bytes(LIFE_BYTES, "big")
        return body + SIG_MAGIC + life + self._key.sign(_message(key, life, body))


class LearnerVerifier:
    """The learner's public key: `open` checks a signed payload and returns (body, life)."""

    def __init__(self, public_hex: str, where: str) -> None:
        try:
            self._key = _ed25519().Ed25519PublicKey.from_public_bytes(bytes.fromhex(public_hex.strip()))
        except ValueError:
            raise ConfigError(f"{where}: not an Ed25519 public key in hex (64 hex digits)") from None

    def open(self, key: str, payload: bytes) -> tuple[bytes, int]:
        from cryptography.exceptions import InvalidSignature

        if not _signed(payload):
            raise WireError("not signed by the learner")
        body = payload[:-SIG_TRAILER]
        life = payload[-SIG_TRAILER + len(SIG_MAGIC):-SIG_BYTES]
        try:
            self._key.verify(payload[-SIG_BYTES:], _message(key, life, body))
        except InvalidSignature:
            raise WireError(f"bad learner signature for {key}") from None
        return body, int.from_bytes(life, "big")


def _signed(payload: bytes) -> bool:
    """Whether `payload` ends in a signature trailer (not whether the signature is good)."""
    return len(payload) >= SIG_TRAILER and payload[-SIG_TRAILER:-SIG_TRAILER + len(SIG_MAGIC)] == SIG_MAGIC


def strip_signature(payload: bytes) -> bytes:
    """A body with a signature trailer cut off, NOT checked (for read-only monitors)."""
    return payload[:-SIG_TRAILER] if _signed(payload) else payload


def read_key_file(path: str, what: str, private: bool = True) -> str:
    """The text of a key or secret file; a private one that its group or others can read is
    refused with the chmod that fixes it. `what` names it in the errors ("the secret file")."""
    p = Path(path)
    try:
        text = p.read_text()
        mode = p.stat().st_mode & 0o777
    except OSError as exc:
        raise ConfigError(f"cannot read {what} {path}: {exc.strerror}") from None
    if private and mode & 0o077:
        raise ConfigError(f"{what} {path} is readable by others (mode {mode:04o}): chmod 600 {path}")
    return text


def write_private(path: Path, data: bytes) -> None:
    """Write a key file that only its owner can read (0600 even where a readable file was before:
    O_CREAT keeps an existing file's mode)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.fchmod(fd, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def signer_from(path: str | None) -> LearnerSigner | None:
    """`--learner-key FILE`, else $QROUTE_LEARNER_KEY, else None (weights carry the run tag only)."""
    if path:
        return LearnerSigner(read_key_file(path, "the learner key"), path)
    text = os.environ.get(KEY_ENV)
    return LearnerSigner(text, f"${KEY_ENV}") if text else None


def verifier_from(path: str | None) -> LearnerVerifier | None:
    """`--learner-pubkey FILE`, else $QROUTE_LEARNER_PUBKEY, else None."""
    if path:
        return LearnerVerifier(read_key_file(path, "the learner's public key", private=False), path)
    text = os.environ.get(PUB_ENV)
    return LearnerVerifier(text, f"${PUB_ENV}") if text else None


def add_signing_args(ap: argparse.ArgumentParser, role: str) -> None:
    if role == "learner":
        ap.add_argument("--learner-key", default=None, metavar="FILE",
                        help=f"the learner's signing key (hex, a file only its owner reads); default ${KEY_ENV}")
    else:
        ap.add_argument("--learner-pubkey", default=None, metavar="FILE",
                        help=f"the learner's public key: weights and acks must carry its signature; "
                             f"default ${PUB_ENV}")


def main(argv: Sequence[str] | None = None) -> int:
    """Write a learner key pair: DIR/learner.key (0600) and DIR/learner.pub."""
    ap = argparse.ArgumentParser(prog="python -m common.wire.signing", description=main.__doc__)
    ap.add_argument("out", help="folder for learner.key and learner.pub")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    signer = LearnerSigner.new()
    write_private(out / "learner.key", (signer.private_hex + "\n").encode())
    (out / "learner.pub").write_text(signer.public_hex + "\n")
    print(f"wrote {out / 'learner.key'} (the learner's alone) and {out / 'learner.pub'} (for every actor)")
    return 0


if __name__ == "__main__":
    from common.errors import run_main

    sys.exit(run_main(main))
