"""Access across machines: mutual TLS and Zenoh access control, on 127.0.0.1.

A CA and certificates are made at test time (common.wire.pki). A learner and an actor process
train over `tls/127.0.0.1:PORT` with mTLS, the shipped ACL template and a run secret; a peer
without a certificate cannot connect; a peer whose certificate the CA signed but whose name the
ACL does not list gets nothing through; an actor may not put weights."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.errors import ConfigError
from common.wire import keys
from common.wire.auth import ENV as SECRET_ENV
from common.wire.auth import new_secret
from common.wire.pki import make_pki
from common.wire.session import Tls, free_port, open_session
from supervision.children import wait_port
from tests.helpers import ROOT, SMALL

ACL = ROOT / "docs" / "zenoh" / "acl.json5"


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("pki")
    make_pki(d, ["learner", "a0", "a1", "evil"])
    assert (d / "a0.key").stat().st_mode & 0o077 == 0  # keys are private
    return d


def tls(d: Path, name: str) -> Tls:
    return Tls(str(d / "ca.pem"), str(d / f"{name}.pem"), str(d / f"{name}.key"))


def _settle(pred, timeout: float = 20.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.1)
    return False


def test_acl_lets_each_role_put_only_its_own_keys(pki: Path) -> None:
    ep = f"tls/127.0.0.1:{free_port()}"
    run = "sec"
    with open_session([ep], tls=tls(pki, "learner"), acl=str(ACL)) as learner, \
            open_session(connect=[ep], tls=tls(pki, "a0"), acl=str(ACL)) as actor, \
            open_session(connect=[ep], tls=tls(pki, "a1"), acl=str(ACL)) as other, \
            open_session(connect=[ep], tls=tls(pki, "evil"), acl=str(ACL)) as evil, _plain(ep) as plain:
        at_learner: list[tuple[str, bytes]] = []
        at_actor: list[tuple[str, bytes]] = []
        for k in (keys.rollouts(run), keys.weights(run), keys.acks(run)):
            learner.declare_subscriber(k, lambda s: at_learner.append((str(s.key_expr), s.payload.to_bytes())))
        for k in (keys.weights(run), keys.acks(run)):
            actor.declare_subscriber(k, lambda s: at_actor.append((str(s.key_expr), s.payload.to_bytes())))
        # the plain peer has no certificate: the TLS handshake fails, it never joins
        assert _settle(lambda: len(list(learner.info.peers_zid())) >= 3)
        time.sleep(1.0)
        zids = {str(z) for z in learner.info.peers_zid()}
        assert str(plain.info.zid()) not in zids and str(actor.info.zid()) in zids and str(evil.info.zid()) in zids

        def round_of_puts() -> None:
            actor.put(keys.rollouts(run, "a0"), b"a0 rollout")
            actor.put(keys.weights(run), b"a0 weights")
            other.put(keys.rollouts(run, "a0"), b"a1 as a0 rollout")  # certified, but another actor's key
            other.put(keys.rollouts(run, "a1"), b"a1 rollout")
            evil.put(keys.rollouts(run, "a0"), b"evil rollout")
            evil.put(keys.acks(run), b"evil acks")
            evil.put(keys.weights(run), b"evil weights")
            plain.put(keys.rollouts(run, "a0"), b"plain rollout")
            learner.put(keys.weights(run), b"learner weights")
            learner.put(keys.acks(run), b"learner acks")

        assert _settle(lambda: (round_of_puts(), at_learner and at_actor)[1])  # declarations have propagated
        time.sleep(1.0)
        remote = {p for _, p in at_learner if not p.startswith(b"learner")}  # its own puts arrive locally
        assert remote == {b"a0 rollout", b"a1 rollout"}
        assert {p for _, p in at_actor if not p.startswith(b"a0")} == {b"learner weights", b"learner acks"}


def test_learner_and_actor_train_over_mutual_tls(pki: Path, tmp_path: Path) -> None:
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    env = {**os.environ, "PYTHONUNBUFFERED": "1", SECRET_ENV: new_secret()}

    def certs(name: str) -> list[str]:
        return ["--tls-ca", str(pki / "ca.pem"), "--tls-cert", str(pki / f"{name}.pem"), "--tls-key",
                str(pki / f"{name}.key"), "--acl", str(ACL)]

    learner = subprocess.Popen([sys.executable, "-m", "learner", "--run-id", "mtls", "--runs-dir", str(tmp_path),
                                "--listen", ep, "--epochs", "1", "--batches", "6", *SMALL, *certs("learner")],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        # the learner listening first (on a loaded machine its start takes seconds: an actor's client
        # session refuses to open without a router or peer to reach)
        assert wait_port(port, 120.0), "the learner did not listen"
        # no certificate: the session opens but cannot reach the learner, so no weights come back
        with _plain(ep) as plain:
            time.sleep(2.0)
            assert not [r for r in plain.get(keys.weights("mtls"), timeout=2.0) if r.ok is not None]
        actor = subprocess.run([sys.executable, "-m", "actors", "--run-id", "mtls", "--actor-id", "a0", "--connect", ep,
                                "--stats", str(tmp_path / "a0.json"), *certs("a0")], capture_output=True, text=True,
                               env=env, timeout=600)
        assert actor.returncode == 0, actor.stdout + actor.stderr
    finally:
        out, _ = learner.communicate(timeout=120)
    assert learner.returncode == 0, out
    stats = json.loads((tmp_path / "mtls" / "learner_stats.json").read_text())
    assert stats["accepted"] == 6 and stats["rejected"] == {}
    assert json.loads((tmp_path / "a0.json").read_text())["rejected"] == {}


def _plain(ep: str):  # noqa: ANN202
    """A peer that speaks TLS with no certificate of its own (it trusts nothing; it cannot connect)."""
    import zenoh

    from common.wire.session import make_config

    cfg = make_config(connect=[], mode="peer")
    cfg.insert_json5("connect/endpoints", json.dumps([ep]))
    return zenoh.open(cfg)


def test_tls_options_are_checked(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="tls/ endpoints need"):
        open_session(connect=["tls/127.0.0.1:1"])
    with pytest.raises(ConfigError, match="no such file"):
        Tls(str(tmp_path / "ca.pem"), "x", "y").check()
    bad = tmp_path / "acl.json5"
    bad.write_text("{ enabled: maybe }")
    with pytest.raises(ConfigError, match="--acl"):
        open_session(acl=str(bad))


def test_roles_fail_closed_on_an_open_secret_file_and_on_listening_beyond_loopback(tmp_path: Path) -> None:
    """A secret file its group or others can read is refused with the chmod that fixes it; a role
    listening beyond loopback without a secret refuses to start (one line, exit 2) unless --insecure;
    key files are rewritten private even where a readable file was there before."""
    from common.wire.auth import RunAuth, is_loopback
    from tests.helpers import call_module

    secret = tmp_path / "run.secret"
    secret.write_text(new_secret())
    secret.chmod(0o644)
    with pytest.raises(ConfigError, match=f"readable by others \\(mode 0644\\): chmod 600 {secret}"):
        RunAuth.from_env(str(secret))
    secret.chmod(0o600)
    assert RunAuth.from_env(str(secret)).enabled
    assert all(is_loopback(e) for e in ("tcp/127.0.0.1:7447", "tls/[::1]:1", "tcp/localhost:9", "tcp/127.3.2.1:5"))
    assert not any(is_loopback(e) for e in ("tcp/0.0.0.0:7447", "tcp/[::]:1", "tls/host-a:7447", "tcp/10.0.0.1:7"))
    env = os.environ.pop(SECRET_ENV, None)
    try:
        for role, extra in (("learner", ["--runs-dir", str(tmp_path)]), ("actors", ["--actor-id", "a0"])):
            r = call_module(role, "--run-id", "open", "--listen", "tcp/0.0.0.0:1", *extra)
            assert r.returncode == 2, (role, r.stdout, r.stderr)
            assert "without a run secret" in r.stderr and "--insecure" in r.stderr
            assert len(r.stderr.strip().splitlines()) == 1
    finally:
        if env is not None:
            os.environ[SECRET_ENV] = env
    key = tmp_path / "pki" / "a0.key"
    key.parent.mkdir()
    key.write_text("old")
    key.chmod(0o644)
    make_pki(tmp_path / "pki", ["a0"])
    assert key.stat().st_mode & 0o077 == 0


def test_each_certificate_names_only_its_host_and_the_ca_key_stays_apart(tmp_path: Path) -> None:
    """`NAME=HOST` certificates are valid for their own host (and loopback) only; `--hosts` adds to
    every one; the CA's key is written apart from what hosts receive (0600), and an old `ca.key`
    among the hosts' files is removed; a CA-key folder equal to the hosts' one is refused."""
    from cryptography import x509

    from common.errors import ConfigError
    from common.wire.pki import main

    out = tmp_path / "certs"
    (out).mkdir()
    (out / "ca.key").write_text("an older layout's CA key")
    assert main(["--out", str(out), "--names", "learner=10.0.0.5", "a0=host-b+10.0.0.6", "a1",
                 "--hosts", "shared.lan"]) == 0

    def sans(name: str) -> set[str]:
        cert = x509.load_pem_x509_certificate((out / f"{name}.pem").read_bytes())
        ext = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        return {str(v) for v in ext.get_values_for_type(x509.DNSName)} | \
               {str(v) for v in ext.get_values_for_type(x509.IPAddress)}

    base = {"localhost", "127.0.0.1", "shared.lan"}
    assert sans("learner") == base | {"10.0.0.5"}
    assert sans("a0") == base | {"host-b", "10.0.0.6"} and sans("a1") == base
    assert not (out / "ca.key").exists()  # nothing a host receives holds the CA's key
    ca_key = tmp_path / "certs-ca" / "ca.key"
    assert ca_key.exists() and ca_key.stat().st_mode & 0o077 == 0
    assert all((out / f"{n}.key").stat().st_mode & 0o077 == 0 for n in ("learner", "a0", "a1"))
    with pytest.raises(ConfigError, match="apart from --out"):
        main(["--out", str(out), "--names", "a0", "--ca-dir", str(out)])
    with pytest.raises(ConfigError, match="given twice"):
        main(["--out", str(out), "--names", "a0=x", "a0=y"])
