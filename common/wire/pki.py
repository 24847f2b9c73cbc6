"""A small certificate authority for a run's roles (mutual TLS between machines).

    python -m common.wire.pki --out certs --names learner a0 a1 gateway --hosts 10.0.0.5 learner.lan

writes `certs/ca.pem` (the run's CA certificate; its key `ca.key` stays with whoever signs),
and `certs/<name>.pem` / `certs/<name>.key` per role: an EC P-256 certificate whose common name
is the role's name (what a Zenoh ACL matches with `cert_common_names`), valid for 127.0.0.1,
localhost and every `--hosts` entry, usable as both TLS server and client (Zenoh peers do both).
Keys are written mode 0600. Give each machine `ca.pem` and its own pair only; start the roles with
`--tls-ca certs/ca.pem --tls-cert certs/NAME.pem --tls-key certs/NAME.key` and tls/ endpoints
(docs/security.md).
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
from collections.abc import Sequence
from pathlib import Path

from common.errors import ConfigError, run_main
from common.wire.keys import check_chunk
from common.wire.signing import write_private


def _crypto():  # noqa: ANN202
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError:
        raise ConfigError("making certificates needs the `cryptography` package (pip install cryptography), "
                          "or make them with openssl") from None
    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def _write_key(path: Path, key: object) -> None:
    _, _, serialization, _, _, _ = _crypto()
    data = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,  # type: ignore[attr-defined]
                             serialization.NoEncryption())
    write_private(path, data)


def make_pki(out: str | Path, names: Sequence[str], hosts: Sequence[str] = (), days: int = 365) -> dict[str, Path]:
    """A CA and one certificate per name in `out`; returns {name: certificate path, "ca": ...}."""
    x509, hashes, serialization, ec, eku, oid = _crypto()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    now = dt.datetime.now(dt.UTC) - dt.timedelta(minutes=5)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(oid.COMMON_NAME, "qroute run CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(now)
          .not_valid_after(now + dt.timedelta(days=days))
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    (out / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    _write_key(out / "ca.key", ca_key)
    sans: list[object] = [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
    for h in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    paths = {"ca": out / "ca.pem"}
    for name in names:
        check_chunk(name, "certificate name")
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(oid.COMMON_NAME, name)])).issuer_name(ca_name)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now).not_valid_after(now + dt.timedelta(days=days))
                .add_extension(x509.SubjectAlternativeName(sans), critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage([eku.SERVER_AUTH, eku.CLIENT_AUTH]), critical=False)
                .sign(ca_key, hashes.SHA256()))
        (out / f"{name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        _write_key(out / f"{name}.key", key)
        paths[name] = out / f"{name}.pem"
    return paths


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m common.wire.pki", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="folder for ca.pem, ca.key and NAME.pem/NAME.key")
    ap.add_argument("--names", nargs="+", required=True, help="one certificate per role name (its common name)")
    ap.add_argument("--hosts", nargs="*", default=[], help="host names or IPs the certificates are valid for")
    ap.add_argument("--days", type=int, default=365)
    a = ap.parse_args(argv)
    paths = make_pki(a.out, a.names, a.hosts, a.days)
    print(f"CA {paths['ca']}; certificates for {', '.join(a.names)} in {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
