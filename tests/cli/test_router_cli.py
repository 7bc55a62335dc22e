"""``skyseal keys zenoh-config`` and ``skyseal router`` through the real CLI.

Commands run in-process through :func:`skyseal.cli.main` (so exit statuses and
one-line errors are the CLI's), with output captured.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

import skyseal.cli
from skyseal.keyring import Authority, Keystore, NodeIdentity, parse_grants
from skyseal.lab import free_port

GRANTS = """\
[[grant]]
role = "gcs"
publish = ["fleet/*/cmd/**"]
subscribe = ["fleet/*/telemetry/**"]

[[grant]]
role = "uav"
publish = ["fleet/${name}/telemetry/**"]
subscribe = ["fleet/${name}/cmd/**"]
"""
NODES = (("gcs1", "gcs"), ("uav1", "uav"), ("insider", "uav"))


Run = Callable[..., tuple[int, str, str]]


@pytest.fixture
def run(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> Run:
    for var in ("SKYSEAL_KEYSTORE", "SKYSEAL_PASSPHRASE"):
        monkeypatch.delenv(var, raising=False)

    def call(*argv: str) -> tuple[int, str, str]:
        try:
            status = skyseal.cli.main(list(argv))
        except SystemExit as exc:  # --help and usage errors
            status = int(exc.code or 0)
        out, err = capsys.readouterr()
        return status, out, err

    return call


def make_keystore(root: Path, *, family: str = "ed25519", passphrase: bytes | None = None,
                  policy: bool = True) -> tuple[Keystore, Authority]:
    ks = Keystore(root)
    authority = Authority.create(family=family)
    ks.create_authority(authority, passphrase=passphrase, unprotected=passphrase is None)
    for name, role in NODES:
        ks.issue(authority, NodeIdentity.generate(name, role=role, family=family).request(),
                 role=role)
    if policy:
        ks.publish_policy(authority, parse_grants(GRANTS))
    return ks, authority


def one_line_error(status: int, err: str, match: str) -> None:
    assert status == 2, err
    text = err.strip()
    assert text.startswith("skyseal: "), text
    assert "\n" not in text, text
    assert re.search(match, text), text


def acl_of(out: Path) -> Any:
    return json.loads((out / "router.json5").read_text().split("\n", 1)[1])["access_control"]


# --- help --------------------------------------------------------------------------


def test_help_texts(run: Run) -> None:
    status, out, _ = run("keys", "zenoh-config", "--help")
    assert status == 0
    for word in ("--keystore", "--passphrase-file", "--out", "--router-listen",
                 "--router-connect", "--router-name", "--nodes", "--default-deny", "--csr",
                 "--grants", "openssl req", "ed25519 or p256", "router.json5"):
        assert word in out, word
    status, out, _ = run("router", "--help")
    assert status == 0
    for word in ("--config", "--listen", "skyseal router: listening on", "SIGTERM"):
        assert word in out, word
    status, out, _ = run("keys", "--help")
    assert status == 0
    assert "zenoh-config" in out


# --- zenoh-config ------------------------------------------------------------------


def test_zenoh_config_from_the_keystore(run: Run, tmp_path: Path) -> None:
    ks, _ = make_keystore(tmp_path / "ks")
    out = tmp_path / "zenoh"
    status, stdout, err = run("keys", "zenoh-config", "--keystore", str(ks.root), "--out",
                              str(out), "--router-listen", "tls/127.0.0.1:7447",
                              "--default-deny")
    assert status == 0, err
    assert "access control: default deny" in stdout
    assert f"skyseal router --config {out / 'router.json5'}" in stdout
    assert "PRIVATE KEY" not in stdout + err
    assert "generate each node's TLS key on the node" in err
    for name in ("gcs1", "uav1", "insider"):
        assert (out / f"{name}.json5").is_file()
        assert (out / f"{name}.key").stat().st_mode & 0o777 == 0o600
        assert re.search(rf"node {name}\s+{out / (name + '.json5')}", stdout), stdout
    acl = acl_of(out)
    assert acl["default_permission"] == "deny"
    assert sorted(s["cert_common_names"][0] for s in acl["subjects"]) == [
        "gcs1", "insider", "uav1"]
    rules = {r["id"]: r["key_exprs"] for r in acl["rules"]}
    assert rules["subscribe/insider"] == ["fleet/insider/cmd/**"]  # role uav from its certificate
    assert rules["publish/gcs1"] == ["fleet/*/cmd/**"]
    # Running again into the same directory overwrites nothing.
    status, _, err = run("keys", "zenoh-config", "--keystore", str(ks.root), "--out", str(out),
                         "--router-listen", "tls/127.0.0.1:7447")
    one_line_error(status, err, "already exists; refusing to overwrite")


def test_nodes_selection_and_revoked_nodes(run: Run, tmp_path: Path) -> None:
    ks, authority = make_keystore(tmp_path / "ks")
    base = ("keys", "zenoh-config", "--keystore", str(ks.root), "--router-listen",
            "tls/127.0.0.1:7447")
    status, out, err = run(*base, "--out", str(tmp_path / "a"), "--nodes", "gcs1,uav1")
    assert status == 0, err
    assert not (tmp_path / "a" / "insider.json5").exists()
    assert "access control: default deny" in out  # the secure mode needs no flag
    assert "cannot stop wildcard puts" not in err
    status, out, err = run(*base, "--out", str(tmp_path / "a2"), "--nodes", "gcs1,uav1",
                           "--default-allow")
    assert status == 0, err
    assert "default-allow access control cannot stop wildcard puts" in err
    status, _, err = run(*base, "--out", str(tmp_path / "b"), "--nodes", "gcs1,ghost")
    one_line_error(status, err, "no valid, unrevoked certificate issued to 'ghost'")
    insider = next(c for c in ks.issued() if c.name == "insider")
    ks.revoke(authority, [insider.serial])
    status, _, err = run(*base, "--out", str(tmp_path / "c"), "--nodes", "insider")
    one_line_error(status, err, "'insider'")
    status, _, err = run(*base, "--out", str(tmp_path / "d"))
    assert status == 0, err
    assert not (tmp_path / "d" / "insider.pem").exists()
    assert (tmp_path / "d" / "uav1.pem").exists()
    status, _, err = run(*base, "--out", str(tmp_path / "e"), "--nodes", ",")
    assert status == 2
    assert "at least one node name" in err


def test_grants_come_from_the_policy_or_a_file(run: Run, tmp_path: Path) -> None:
    ks, _ = make_keystore(tmp_path / "ks", policy=False)
    base = ("keys", "zenoh-config", "--keystore", str(ks.root), "--router-listen",
            "tls/127.0.0.1:7447")
    status, _, err = run(*base, "--out", str(tmp_path / "a"))
    one_line_error(status, err, r"no policy in .*skyseal keys policy")
    grants = tmp_path / "grants.toml"
    grants.write_text('[[grant]]\nname = "gcs1"\npublish = ["fleet/uav1/cmd/**"]\n')
    status, _, err = run(*base, "--out", str(tmp_path / "b"), "--grants", str(grants),
                         "--default-deny")
    assert status == 0, err
    rules = {r["id"]: r["key_exprs"] for r in acl_of(tmp_path / "b")["rules"]}
    assert rules["publish/gcs1"] == ["fleet/uav1/cmd/**"]
    assert "subscribe/uav1" not in rules


def test_pq_authority_is_refused(run: Run, tmp_path: Path) -> None:
    ks, _ = make_keystore(tmp_path / "ks", family="pq", passphrase=b"secret")
    status, _, err = run("keys", "zenoh-config", "--keystore", str(ks.root), "--out",
                         str(tmp_path / "z"), "--router-listen", "tls/127.0.0.1:7447")
    one_line_error(status, err, r"pq \(ML-DSA-65\).*needs an ed25519 or p256 fleet authority")
    assert not (tmp_path / "z").exists()


def test_passphrase_protected_authority(run: Run, tmp_path: Path,
                                       monkeypatch: pytest.MonkeyPatch) -> None:
    ks, _ = make_keystore(tmp_path / "ks", family="p256", passphrase=b"s3cret")
    base = ("keys", "zenoh-config", "--keystore", str(ks.root), "--router-listen",
            "tls/127.0.0.1:7447")
    status, _, err = run(*base, "--out", str(tmp_path / "a"))
    one_line_error(status, err, "passphrase.*--passphrase-file FILE or set SKYSEAL_PASSPHRASE")
    assert not (tmp_path / "a").exists()
    pw = tmp_path / "pw"
    pw.write_text("s3cret\n")
    pw.chmod(0o600)
    status, _, err = run(*base, "--out", str(tmp_path / "b"), "--passphrase-file", str(pw))
    assert status == 0, err
    monkeypatch.setenv("SKYSEAL_PASSPHRASE", "s3cret")
    status, _, err = run(*base, "--out", str(tmp_path / "c"))
    assert status == 0, err
    root = x509.load_pem_x509_certificate((tmp_path / "c" / "authority.pem").read_bytes())
    x509.load_pem_x509_certificate((tmp_path / "c" / "gcs1.pem").read_bytes(
        )).verify_directly_issued_by(root)


def test_csr_made_on_the_node(run: Run, tmp_path: Path) -> None:
    ks, _ = make_keystore(tmp_path / "ks")
    key = ec.generate_private_key(ec.SECP256R1())
    csr = (x509.CertificateSigningRequestBuilder()
           .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "uav1")]))
           .sign(key, hashes.SHA256()))
    csr_file = tmp_path / "uav1-link.csr"
    csr_file.write_bytes(csr.public_bytes(serialization.Encoding.PEM))
    base = ("keys", "zenoh-config", "--keystore", str(ks.root), "--router-listen",
            "tls/127.0.0.1:7447")
    status, stdout, err = run(*base, "--out", str(tmp_path / "z"), "--csr", str(csr_file),
                              "--install-dir", "/etc/skyseal/zenoh")
    assert status == 0, err
    assert "certified     uav1 from its request: install its own key as " \
           "/etc/skyseal/zenoh/uav1.key" in stdout
    assert not (tmp_path / "z" / "uav1.key").exists()
    cert = x509.load_pem_x509_certificate((tmp_path / "z" / "uav1.pem").read_bytes())
    assert cert.public_key() == key.public_key()
    assert "generate each node's TLS key on the node" in err  # gcs1's and insider's were not
    requests = []
    for name, _ in NODES:
        node_csr = (x509.CertificateSigningRequestBuilder()
                    .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
                    .sign(ec.generate_private_key(ec.SECP256R1()), hashes.SHA256()))
        requests += ["--csr", str(tmp_path / f"{name}-all.csr")]
        (tmp_path / f"{name}-all.csr").write_bytes(node_csr.public_bytes(
            serialization.Encoding.PEM))
    status, _, err = run(*base, "--out", str(tmp_path / "all"), *requests)
    assert status == 0, err
    assert err == ""  # the normal path: every node made its own key; no note
    assert sorted(p.name for p in (tmp_path / "all").glob("*.key")) == ["router1.key"]
    junk = tmp_path / "junk.csr"
    junk.write_text("not a csr")
    status, _, err = run(*base, "--out", str(tmp_path / "y"), "--csr", str(junk))
    one_line_error(status, err, r"junk\.csr: not a certificate request")
    status, _, err = run(*base, "--out", str(tmp_path / "x"), "--csr", str(tmp_path / "nope"))
    one_line_error(status, err, "no such certificate request")


@pytest.mark.parametrize(("args", "match"), [
    (("--router-listen", "tcp/127.0.0.1:7447"), "needs a tls/ or quic/ endpoint"),
    (("--router-listen", "tls/0.0.0.0:7447"), "--router-connect"),
    (("--router-listen", "tls/127.0.0.1:7447", "--router-name", "bad/name"), "invalid node name"),
])
def test_bad_router_arguments(run: Run, tmp_path: Path, args: tuple[str, ...], match: str
                              ) -> None:
    ks, _ = make_keystore(tmp_path / "ks")
    status, _, err = run("keys", "zenoh-config", "--keystore", str(ks.root), "--out",
                         str(tmp_path / "z"), *args)
    one_line_error(status, err, match)


def test_missing_keystore(run: Run, tmp_path: Path) -> None:
    status, _, err = run("keys", "zenoh-config", "--keystore", str(tmp_path / "none"), "--out",
                         str(tmp_path / "z"), "--router-listen", "tls/127.0.0.1:7447")
    one_line_error(status, err, "no keystore at")


# --- router ------------------------------------------------------------------------


def test_router_config_errors_in_process(run: Run, tmp_path: Path) -> None:
    status, _, err = run("router", "--config", str(tmp_path / "missing.json5"))
    one_line_error(status, err, "no such configuration file")
    status, _, err = run("router", "--listen", "bogus")
    one_line_error(status, err, "not of the form proto/address")
    status, _, err = run("router", "--config", "x", "--listen", "tcp/127.0.0.1:1")
    assert status == 2
    assert "not allowed with argument" in err


def test_router_module_runs_until_sigterm(tmp_path: Path) -> None:
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "skyseal.cli._router", "--listen", f"tcp/127.0.0.1:{port}"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()  # blocks until the ready line (or EOF on failure)
        assert re.fullmatch(rf"skyseal router: listening on tcp/127\.0\.0\.1:{port} "
                            r"\(zid [0-9a-f]+\)\n", line), line
        end = time.monotonic() + 10
        while time.monotonic() < end:  # the port accepts connections
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
        assert proc.stderr is not None
        warning = [ln for ln in proc.stderr.read().splitlines() if "warning" in ln]
        assert warning == [f"skyseal router: warning: tcp/127.0.0.1:{port} has no TLS; "
                           "no access control"]
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
        for pipe in (proc.stdout, proc.stderr):
            if pipe is not None:
                pipe.close()


def test_plain_listen_beyond_loopback_is_refused_without_insecure(run: Run) -> None:
    status, _, err = run("router", "--listen", "tcp/0.0.0.0:1")
    assert status == 2
    assert "tcp/0.0.0.0:1 is tcp/ without TLS on a non-loopback address" in err
    assert "allow_insecure" in err
    assert len(err.strip().splitlines()) == 1


def test_router_module_help_and_usage() -> None:
    result = subprocess.run([sys.executable, "-m", "skyseal.cli._router", "--help"],
                            capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 0
    assert "usage: skyseal router" in result.stdout
    result = subprocess.run([sys.executable, "-m", "skyseal.cli._router"],
                            capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 2
    assert "one of the arguments --config --listen is required" in result.stderr
