"""Every file a command reads follows the keystore's rule (docs/keystore.md §3), same messages.

Issue 10: one permission rule for every file and directory every command reads.
Besides the keystore and passphrase files (tests/keyring/test_file_rules.py,
test_keys_cli.py, test_pubsub_cli.py): the grants file (``keys policy``), a
session TOML (``pub/echo --session``, ``keyservice --config``), a router
configuration (``skyseal router --config``) and an enrollment token file.
Each command runs in this process and fails before any network I/O.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from skyseal.cli import main
from skyseal.lab import keystore_fleet


def refused(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    capsys.readouterr()
    assert main(list(argv)) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert len(err.strip().splitlines()) == 1, err
    return err.strip()


def writable(path: Path) -> str:
    return (f"skyseal: {path} is writable by group or others (mode 0664); "
            f"fix it with: chmod 644 {path}")


def symlinked(path: Path, what: str) -> str:
    return f"skyseal: {path} is a symbolic link; a {what} must be a regular file"


def public_file(tmp_path: Path, name: str, text: str) -> tuple[Path, Path]:
    """``name`` made group-writable, and a symlink to a safe copy of it."""
    loose = tmp_path / name
    loose.write_text(text)
    loose.chmod(0o664)
    safe = tmp_path / f"safe-{name}"
    safe.write_text(text)
    safe.chmod(0o644)
    link = tmp_path / f"link-{name}"
    link.symlink_to(safe)
    return loose, link


def test_grants_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ks = tmp_path / "ks"
    assert main(["keys", "init-authority", "--no-passphrase", "--keystore", str(ks)]) == 0
    loose, link = public_file(tmp_path, "grants.toml", '[[grant]]\nrole = "gcs"\n')
    assert refused(capsys, "keys", "policy", str(loose), "--keystore", str(ks)) == writable(loose)
    assert refused(capsys, "keys", "policy", str(link), "--keystore", str(ks)) == (
        symlinked(link, "grants file"))


def test_session_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    loose, link = public_file(tmp_path, "session.toml",
                              '[session]\nmode = "peer"\nlisten = ["tcp/127.0.0.1:0"]\n')
    fleet = keystore_fleet(tmp_path / "fleet", (("gcs1", "gcs"),), grants="")
    for path, message in ((loose, writable(loose)),
                          (link, symlinked(link, "session configuration"))):
        assert refused(capsys, "pub", "fleet/uav1/cmd/x", "hi", "--keystore", str(fleet.root),
                       "--static-trust", "--session", str(path)) == message


def test_router_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    loose, link = public_file(tmp_path, "router.json5",
                              '{mode: "router", listen: {endpoints: ["tcp/127.0.0.1:0"]}}\n')
    assert refused(capsys, "router", "--config", str(loose)) == writable(loose)
    assert refused(capsys, "router", "--config", str(link)) == (
        symlinked(link, "router configuration"))


def test_token_file_is_private(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    token = tmp_path / "uav7.token"
    token.write_text("not checked before the file rule\n")
    token.chmod(0o644)
    assert refused(capsys, "enroll", "uav7", "--role", "uav", "--token-file", str(token),
                   "--keystore", str(tmp_path / "drone"), "--connect", "tcp/127.0.0.1:9") == (
        f"skyseal: {token} is accessible by group or others (mode 0644); "
        f"fix it with: chmod 600 {token}")
