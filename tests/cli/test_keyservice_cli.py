"""``skyseal keyservice`` and ``skyseal enroll`` as separate processes over Zenoh on 127.0.0.1."""

from __future__ import annotations

import argparse
import os
import queue
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO

import pytest

from skyseal.cli import _keyservice
from skyseal.keyring import Authority, Keystore, NodeIdentity
from skyseal.lab import free_port, keystore_fleet

GRANTS = '[[grant]]\nrole = "uav"\nsubscribe = ["fleet/${name}/cmd/**"]\n'
CMD = [sys.executable, "-m", "skyseal.cli._keyservice"]


class Lines:
    """The stdout of a process, line by line, read on a thread (so waits have deadlines)."""

    def __init__(self, stream: IO[str]) -> None:
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        self.thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self.thread.start()

    def _read(self, stream: IO[str]) -> None:
        for line in stream:
            self.lines.put(line.rstrip("\n"))

    def wait(self, prefix: str, timeout: float = 30.0) -> str:
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AssertionError(f"no line starting {prefix!r}; saw {self.seen}")
            try:
                line = self.lines.get(timeout=remaining)
            except queue.Empty:
                continue
            self.seen.append(line)
            if line.startswith(prefix):
                return line


@pytest.fixture
def ground(tmp_path: Path) -> Keystore:
    return keystore_fleet(tmp_path / "ground", (), grants=GRANTS,
                          authority_name="cli-fleet").keystore


@pytest.fixture
def keyservice(ground: Keystore) -> Iterator[tuple[subprocess.Popen[str], Lines, str]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [*CMD, "keyservice", "--keystore", str(ground.root), "--listen", endpoint,
         "--interval", "0.2"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    assert proc.stdout is not None
    lines = Lines(proc.stdout)
    try:
        ready = lines.wait("ready:")
        assert f"pin {ground.authority_certificate().pin}" in ready
        yield proc, lines, endpoint
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        lines.thread.join(timeout=10)  # EOF once the process is gone
        proc.stdout.close()


def run(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CMD, *args], capture_output=True, text=True, timeout=timeout,
                          check=False)


def test_keyservice_and_enroll_processes(tmp_path: Path, ground: Keystore,
                                         keyservice: tuple[subprocess.Popen[str], Lines, str]
                                         ) -> None:
    proc, lines, endpoint = keyservice
    token, _ = ground.new_token(name="uav7", role="uav")
    token_file = tmp_path / "uav7.token"
    token_file.write_text(token.to_string() + "\n")
    token_file.chmod(0o600)  # a one-time secret: a private file (docs/keystore.md §3)
    node = Keystore(tmp_path / "drone")

    done = run("enroll", "uav7", "--role", "uav", "--token-file", str(token_file),
               "--connect", endpoint, "--keystore", str(node.root), "--timeout", "20")
    assert done.returncode == 0, done.stderr
    assert "enrolled 'uav7' (role uav)" in done.stdout
    assert "policy serial 1" in done.stdout
    line = lines.wait("enrolled uav7")
    cert = node.node_certificate("uav7")
    assert cert is not None
    assert f"serial={cert.serial_hex}" in line
    assert node.load_node("uav7").certificate == cert  # the node's own keys
    assert node.trusted_authority() == ground.authority_certificate()
    assert (node.peers_dir / "policy.bin").is_file()
    assert (node.peers_dir / "crl.pem").is_file()
    assert not node.authority_dir.exists()
    assert (node.node_dir("uav7") / "signing.key").stat().st_mode & 0o077 == 0

    # the token is spent: another node cannot use it
    again = run("enroll", "uav7", "--role", "uav", "--token", token.to_string(),
                "--connect", endpoint, "--keystore", str(tmp_path / "other"), "--timeout", "20")
    assert again.returncode == 2
    assert again.stderr.strip() == ("skyseal: token refused: the enrollment token was already "
                                    "used; the keys generated for 'uav7' were removed")
    assert not (tmp_path / "other").exists()
    lines.wait("refused uav7")

    # a revocation made with the keys CLI (another process, same keystore) is announced
    ground.revoke(ground.load_authority(), [cert.serial])
    assert f"serial={cert.serial_hex}" in lines.wait("revoked uav7", timeout=10)

    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=15) == 0
    assert lines.wait("stopped:").startswith("stopped: 1 enrolled, 1 refused")


def test_enroll_errors_are_one_line(tmp_path: Path, ground: Keystore) -> None:
    token, _ = ground.new_token(name="uav7", role="uav")
    dead = f"tcp/127.0.0.1:{free_port()}"
    # a node keystore that already trusts another authority: refused before any traffic
    elsewhere = Keystore(tmp_path / "elsewhere")
    elsewhere.pin_authority(Authority.create(name="cli-fleet").certificate)
    mismatch = run("enroll", "uav7", "--role", "uav", "--token", token.to_string(),
                   "--connect", dead, "--keystore", str(elsewhere.root))
    assert mismatch.returncode == 2
    assert mismatch.stderr.startswith("skyseal: pin mismatch: ")
    assert mismatch.stderr.count("\n") == 1
    # nobody listening: a client cannot connect, a peer gets no reply
    down = run("enroll", "uav7", "--role", "uav", "--token", token.to_string(),
               "--connect", dead, "--keystore", str(tmp_path / "n1"))
    assert down.returncode == 2
    assert down.stderr.startswith("skyseal: cannot connect: ")
    assert down.stderr.rstrip().endswith("; the keys generated for 'uav7' were removed")
    assert not (tmp_path / "n1").exists()  # nothing was sent: nothing is left behind
    silent = run("enroll", "uav7", "--role", "uav", "--token", token.to_string(),
                 "--connect", dead, "--mode", "peer", "--keystore", str(tmp_path / "n1"),
                 "--timeout", "1")
    assert silent.returncode == 2
    assert silent.stderr.startswith("skyseal: no reply: no key service answered")
    assert "the keys in" in silent.stderr  # a lost reply: kept for the retry ...
    again = run("enroll", "uav7", "--role", "uav", "--token", token.to_string(),
                "--connect", dead, "--mode", "peer", "--keystore", str(tmp_path / "n1"),
                "--timeout", "1")
    assert "using the keys of node 'uav7'" in again.stdout  # ... which reuses them
    bad = run("enroll", "uav7", "--role", "uav", "--token", "sks1-nope-00",
              "--connect", dead, "--keystore", str(tmp_path / "n2"))
    assert bad.returncode == 2
    assert bad.stderr.startswith("skyseal: enrollment token is corrupt")


def test_a_refused_enrollment_leaves_nothing_behind(
        tmp_path: Path, ground: Keystore,
        keyservice: tuple[subprocess.Popen[str], Lines, str]) -> None:
    """Issue 12: `enroll uav4 --role gcs` left keys behind and the `--role uav` retry failed."""
    _, lines, endpoint = keyservice
    token, _ = ground.new_token(name="uav4", role="uav")
    node = tmp_path / "uav4-ks"
    wrong = run("enroll", "uav4", "--role", "gcs", "--token", token.to_string(), "--connect",
                endpoint, "--keystore", str(node), "--timeout", "20")
    assert wrong.returncode == 2
    err = wrong.stderr.strip()
    assert err.startswith("skyseal: token refused: the token is for another node name or role")
    assert err.endswith("; the keys generated for 'uav4' were removed")
    assert "\n" not in err
    lines.wait("refused uav4")
    assert not node.exists()  # the keystore this run created is gone too
    right = run("enroll", "uav4", "--role", "uav", "--token", token.to_string(), "--connect",
                endpoint, "--keystore", str(node), "--timeout", "20")
    assert right.returncode == 0, right.stderr
    assert "enrolled 'uav4' (role uav)" in right.stdout

    # keys an older version left behind: the error says how to recover, and that works
    token, _ = ground.new_token(name="uav5", role="uav")
    old = Keystore(tmp_path / "uav5-ks")
    old.create_node(NodeIdentity.generate("uav5", role="gcs"))
    args = ("enroll", "uav5", "--role", "uav", "--token", token.to_string(), "--connect",
            endpoint, "--keystore", str(old.root), "--timeout", "20")
    stuck = run(*args)
    assert stuck.returncode == 2
    err = stuck.stderr.strip()
    assert err.startswith("skyseal: node 'uav5' in ")
    assert "has keys for role 'gcs' and no certificate" in err
    fix = shlex.split(err.rsplit(": ", 1)[1])
    assert fix[:2] == ["rm", "-r"]
    subprocess.run(fix, check=True, timeout=10)
    retried = run(*args)
    assert retried.returncode == 0, retried.stderr
    assert "enrolled 'uav5' (role uav)" in retried.stdout


def test_help_has_examples() -> None:
    parser = argparse.ArgumentParser(prog="skyseal")
    sub = parser.add_subparsers(dest="command")
    _keyservice.register(sub)
    for name, mode in (("keyservice", "else peer"), ("enroll", "else client, or peer with")):
        text = sub.choices[name].format_help()
        assert "examples:" in text
        assert f"skyseal {name} " in text
        assert "see below" not in text  # issue 12: --mode pointed at nothing
        assert mode in " ".join(text.split())
    enroll_args = parser.parse_args(["enroll", "uav7", "--role", "uav", "--token", "t",
                                     "--connect", "tcp/127.0.0.1:1"])
    assert enroll_args.func is not None
    with pytest.raises(SystemExit):
        parser.parse_args(["enroll", "uav7", "--role", "uav"])  # a token is required
