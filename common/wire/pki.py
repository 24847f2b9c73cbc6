"""A small certificate authority for a run's roles (mutual TLS between machines).

    python -m common.wire.pki --out certs --names learner=10.0.0.5 a0=10.0.0.6 a1=10.0.0.7 gateway=qpu.lan

writes `certs/ca.pem` (the run's CA certificate) and `certs/<name>.pem` / `certs/<name>.key` per
role: an EC P-256 certificate whose common name is the role's name (what a Zenoh ACL matches with
`cert_common_names`), valid for 127.0.0.1, localhost and the hosts named after its `=` (`+` between
several) and nothing else, so a certificate stolen from one host cannot serve as another host;
`--hosts` adds hosts to every certificate (broader; for one machine's roles). The CA's key goes to
a folder apart, `--ca-dir` (default `<out>-ca`), never among what hosts receive. Keys are written
mode 0600. Give each machine `ca.pem` and its own pair only; start the roles with `--tls-ca
certs/ca.pem --tls-cert certs/NAME.pem --tls-key certs/NAME.key` and tls/ endpoints
(docs/security.md).
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
from collections.abc import Sequence
from pathlib import Path
from typing import Any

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


def parse_names(names: Sequence[str]) -> dict[str, list[str]]:
    """{role name: its own hosts} from NAME or NAME=HOST[+HOST...] entries."""
    out: dict[str, list[str]] = {}
    for entry in names:
        name, _, hosts = entry.partition("=")
        check_chunk(name, "certificate name")
        if name in out:
            raise ConfigError(f"certificate name {name!r} given twice")
        out[name] = [h for h in hosts.split("+") if h]
    return out


def _san(x509: Any, host: str) -> Any:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def make_pki(out: str | Path, names: Sequence[str], hosts: Sequence[str] = (), days: int = 365,
             ca_dir: str | Path | None = None) -> dict[str, Path]:
    """A CA and one certificate per name (NAME or NAME=HOST[+HOST]) in `out`, the CA's key in
    `ca_dir` (default: `<out>-ca`); returns {name: certificate path, "ca": ..., "ca_key": ...}."""
    x509, hashes, serialization, ec, eku, oid = _crypto()
    out = Path(out)
    own_hosts = parse_names(names)
    ca_dir = Path(ca_dir) if ca_dir is not None else out.with_name(out.name + "-ca")
    if ca_dir.resolve() == out.resolve():
        raise ConfigError("--ca-dir must be apart from --out (hosts receive what is in --out)")
    out.mkdir(parents=True, exist_ok=True)
    ca_dir.mkdir(parents=True, exist_ok=True)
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
    _write_key(ca_dir / "ca.key", ca_key)
    (out / "ca.key").unlink(missing_ok=True)  # one an older version wrote among the hosts' files
    shared = [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
    paths = {"ca": out / "ca.pem", "ca_key": ca_dir / "ca.key"}
    for name, mine in own_hosts.items():
        sans = shared + [_san(x509, h) for h in dict.fromkeys([*mine, *hosts])]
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
    ap.add_argument("--out", required=True, help="folder for ca.pem and NAME.pem/NAME.key (what hosts receive)")
    ap.add_argument("--names", nargs="+", required=True,
                    help="one certificate per role: NAME (its common name) or NAME=HOST[+HOST...], its own hosts")
    ap.add_argument("--hosts", nargs="*", default=[], help="hosts added to every certificate (broader)")
    ap.add_argument("--ca-dir", help="folder for the CA's key, apart from --out (default: <out>-ca)")
    ap.add_argument("--days", type=int, default=365)
    args = ap.parse_args(argv)
    paths = make_pki(args.out, args.names, args.hosts, args.days, args.ca_dir)
    print(f"CA {paths['ca']} (its key {paths['ca_key']}: keep it apart); certificates for "
          f"{', '.join(parse_names(args.names))} in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
