"""``skyseal keys``: every subcommand, its help, and one-line errors, through a real process."""

from __future__ import annotations

import os
import pty
import re
import select
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

SUBCOMMANDS = ["init-authority", "new-node", "issue", "policy", "revoke", "list", "show",
               "export-public", "enroll-token", "import", "mavlink-key"]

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


class Cli:
    """Runs ``python -m skyseal keys ...`` with a clean environment and a private HOME."""

    def __init__(self, tmp_path: Path) -> None:
        self.home = tmp_path / "home"
        self.home.mkdir(parents=True)
        self.ks = tmp_path / "ks"
        self.env = {k: v for k, v in os.environ.items()
                    if not k.startswith("SKYSEAL_") and k != "XDG_DATA_HOME"}
        self.env["HOME"] = str(self.home)
        self.outputs: list[str] = []

    def __call__(self, *args: str, ok: bool = True, keystore: bool = True,
                 env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
        argv = [sys.executable, "-m", "skyseal", "keys", *args]
        if keystore:
            argv += ["--keystore", str(self.ks)]
        result = subprocess.run(argv, capture_output=True, text=True, timeout=60, check=False,
                                env={**self.env, **(env or {})})
        self.outputs += [result.stdout, result.stderr]
        if ok:
            assert result.returncode == 0, result.stderr
        return result

    def fails(self, *args: str, match: str, **kw: object) -> str:
        result = self(*args, ok=False, **kw)  # type: ignore[arg-type]  # test-only keyword pass-through
        assert result.returncode == 2, (result.stdout, result.stderr)
        err = result.stderr.strip()
        assert err.startswith("skyseal: "), err
        assert "\n" not in err, err  # one line, no traceback
        assert re.search(match, err), err
        return err


@pytest.fixture
def cli(tmp_path: Path) -> Cli:
    return Cli(tmp_path)


@pytest.fixture
def fleet(cli: Cli, tmp_path: Path) -> Cli:
    cli.env["SKYSEAL_PASSPHRASE"] = "fleet test passphrase"  # keys made here are protected
    cli("init-authority", "--name", "test-ca")
    cli("new-node", "gcs1", "--role", "gcs")
    cli("new-node", "uav1", "--role", "uav")
    cli("issue", str(cli.ks / "nodes/gcs1/request.csr"), "--role", "gcs")
    cli("issue", str(cli.ks / "nodes/uav1/request.csr"), "--role", "uav",
        "-o", str(tmp_path / "uav1.crt"))
    (tmp_path / "grants.toml").write_text(GRANTS)
    cli("policy", str(tmp_path / "grants.toml"))
    return cli


def test_help(cli: Cli) -> None:
    top = subprocess.run([sys.executable, "-m", "skyseal", "--help"], capture_output=True,
                         text=True, check=True, timeout=30)
    assert "keys" in top.stdout
    group = cli("--help", keystore=False)
    for name in SUBCOMMANDS:
        assert name in group.stdout
    assert "SKYSEAL_KEYSTORE" in group.stdout
    for name in SUBCOMMANDS:
        out = cli(name, "--help", keystore=False).stdout
        assert f"skyseal keys {name}" in out
        assert "example" in out
        assert "--keystore" in out


def test_full_flow(fleet: Cli, tmp_path: Path) -> None:
    cli = fleet
    ks = cli.ks
    assert (ks / "nodes/uav1/node.crt").is_file()  # issued and installed in one keystore
    assert (tmp_path / "uav1.crt").read_bytes() == (ks / "nodes/uav1/node.crt").read_bytes()
    assert len(list((ks / "authority/issued").glob("*.crt"))) == 2

    listing = cli("list").stdout
    assert "authority: test-ca (ed25519, kept here)" in listing
    assert "policy: serial 1, 2 grant(s)" in listing
    assert "revocation list: number 1, 0 revoked" in listing
    assert re.search(r"uav1\s+role uav\s+ed25519\s+serial [0-9a-f]+\s+valid", listing)

    show = cli("show", "uav1").stdout
    assert "name          uav1" in show
    assert "status        valid" in show
    assert "sender id" in show
    assert "recipient id" in show
    assert "pin" in cli("show", "authority").stdout
    assert "grant role=uav" in cli("show", str(ks / "authority/policy.bin")).stdout
    assert "number        1" in cli("show", str(ks / "authority/crl.pem")).stdout
    assert "certificate request" in cli("show", str(ks / "nodes/gcs1/request.csr")).stdout
    assert "node certificate" in cli("show", str(tmp_path / "uav1.crt")).stdout

    cli("policy", str(tmp_path / "grants.toml"))
    assert "policy: serial 2" in cli("list").stdout

    token = cli("enroll-token", "uav7", "--role", "uav", "--ttl", "15m")
    assert re.fullmatch(r"sks1-[a-z2-7]{77}-[0-9a-f]{32}\n", token.stdout)
    assert "shown only now" in token.stderr
    assert re.search(r"uav7\s+role uav\s+unused", cli("list").stdout)

    bundle = cli("export-public").stdout
    assert bundle.count("BEGIN CERTIFICATE") == 3
    cli("export-public", "uav1", "-o", str(tmp_path / "uav1-bundle.pem"))
    assert (tmp_path / "uav1-bundle.pem").read_text().count("BEGIN CERTIFICATE") == 2

    out = cli("revoke", "uav1", "--reason", "key-compromise").stdout
    assert "revocation list number 2" in out
    assert re.search(r"uav1 .*revoked", cli("list").stdout)
    assert "status        revoked" in cli("show", "uav1").stdout
    assert cli("export-public").stdout.count("BEGIN CERTIFICATE") == 2  # revoked left out
    gcs_serial = re.search(r"gcs1 .*serial ([0-9a-f]+)", cli("list").stdout)
    assert gcs_serial is not None
    cli("revoke", gcs_serial.group(1))
    assert "revocation list: number 3, 2 revoked" in cli("list").stdout

    crl = subprocess.run(["openssl", "crl", "-text", "-noout", "-in",  # setup.sh installs it
                          str(ks / "authority/crl.pem")], capture_output=True, text=True,
                         check=False)
    assert crl.returncode == 0
    assert "Key Compromise" in crl.stdout
    assert not any("PRIVATE KEY" in text for text in cli.outputs)


def test_import_on_a_separate_node(fleet: Cli, tmp_path: Path) -> None:
    """A node with its own keystore: new-node there, issue on the authority, import back."""
    node = Cli(tmp_path / "n")
    node.ks = tmp_path / "n/ks"
    node("new-node", "uav2", "--role", "uav", "--family", "ed25519")
    fleet("issue", str(node.ks / "nodes/uav2/request.csr"), "--role", "uav",
          "-o", str(tmp_path / "uav2.crt"))
    fleet("export-public", "-o", str(tmp_path / "fleet.pem"))
    pin = re.search(r"pin\s+(\w+)", fleet("show", "authority").stdout)
    assert pin is not None
    node.fails("import", str(tmp_path / "fleet.pem"), match="without a matching --pin")
    node.fails("import", str(tmp_path / "fleet.pem"), "--pin", "00" * 16,
               match="without a matching --pin")
    out = node("import", str(tmp_path / "fleet.pem"), "--pin", pin.group(1)).stdout
    assert "trusted authority 'test-ca'" in out
    assert out.count("added peer") == 2
    assert out.count("installed") == 1
    out = node("import", str(tmp_path / "uav2.crt"), str(fleet.ks / "authority/crl.pem"),
               str(fleet.ks / "authority/policy.bin")).stdout
    assert "installed" in out
    assert "policy serial 1" in out
    listing = node("list").stdout
    assert "authority: test-ca (ed25519, pinned)" in listing
    assert re.search(r"uav2\s+role uav\s+ed25519\s+serial [0-9a-f]+\s+valid", listing)
    # an older policy is refused on the node
    fleet("policy", str(tmp_path / "grants.toml"))
    node("import", str(fleet.ks / "authority/policy.bin"))
    older = tmp_path / "old-policy.bin"
    shutil.copy(node.ks / "peers/policy.bin", older)
    fleet("policy", str(tmp_path / "grants.toml"))
    node("import", str(fleet.ks / "authority/policy.bin"))
    node.fails("import", str(older), match="older than the current")


def test_errors_are_one_line(fleet: Cli, tmp_path: Path) -> None:
    cli = fleet
    missing = tmp_path / "nowhere"
    cli.fails("list", "--keystore", str(missing), match="no keystore at", keystore=False)
    cli.fails("show", "uav1", "--keystore", str(missing), match="no keystore at",
              keystore=False)
    bad = tmp_path / "bad.toml"
    bad.write_text("[[grant]\nrole = 'x'\n")
    cli.fails("policy", str(bad), match=r"bad\.toml: invalid TOML")
    bad.write_text("[[grant]]\nrole = 'uav'\npublish = ['fleet/**/x*']\n")
    cli.fails("policy", str(bad), match="whole chunks")
    cli.fails("policy", str(tmp_path / "none.toml"), match="cannot read grants file")
    cli.fails("show", "ghost", match="unknown node 'ghost'")
    cli.fails("revoke", "ghost", match="unknown node or serial 'ghost'")
    cli.fails("export-public", "ghost", match="unknown node 'ghost'")
    cli.fails("issue", str(tmp_path / "none.csr"), "--role", "uav",
              match="no such certificate request")
    cli.fails("init-authority", match="already exists; refusing to overwrite")
    cli.fails("new-node", "uav1", "--role", "uav", match="already exists")
    cli.fails("new-node", "bad/name", "--role", "uav", match="invalid node name")
    cli.fails("show", str(cli.ks / "nodes/uav1/signing.key"), match="never prints private keys")
    csr = (cli.ks / "nodes/uav1/request.csr").read_bytes()
    tampered = tmp_path / "tampered.csr"
    tampered.write_bytes(csr.replace(b"MIIB", b"MIIC", 1) if b"MIIB" in csr else csr[:40])
    cli.fails("issue", str(tampered), "--role", "uav", match="request")
    cli("new-node", "uav3", "--role", "uav")
    key = cli.ks / "authority/authority.key"
    key.chmod(0o644)
    cli.fails("issue", str(cli.ks / "nodes/uav3/request.csr"), "--role", "uav",
              match=r"chmod 600 .*authority\.key")
    key.chmod(0o600)
    cli.fails("enroll-token", "uav9", "--role", "uav", "--keystore", str(missing),
              match="no keystore", keystore=False)
    cli("revoke", "uav1")
    cli.fails("revoke", "uav1", match="already revoked")


def test_passphrase_and_environment(cli: Cli, tmp_path: Path) -> None:
    pw = tmp_path / "pw"
    pw.write_text("s3cret passphrase\n")
    pw.chmod(0o600)
    cli("init-authority", "--family", "p256", "--passphrase-file", str(pw))
    assert b"ENCRYPTED" in (cli.ks / "authority/authority.key").read_bytes()
    cli("new-node", "gcs1", "--role", "gcs")  # family follows the authority: p256
    assert "p256" in cli("show", str(cli.ks / "nodes/gcs1/request.csr")).stdout
    csr = str(cli.ks / "nodes/gcs1/request.csr")
    cli.fails("issue", csr, "--role", "gcs", match="passphrase-protected.*--passphrase-file FILE")
    wrong = tmp_path / "wrong"
    wrong.write_text("nope")
    wrong.chmod(0o600)
    cli.fails("issue", csr, "--role", "gcs", "--passphrase-file", str(wrong),
              match="wrong passphrase")
    pw.chmod(0o644)
    cli.fails("issue", csr, "--role", "gcs", "--passphrase-file", str(pw), match="chmod 600")
    pw.chmod(0o600)
    linked = tmp_path / "linked"
    linked.symlink_to(pw)
    err = cli.fails("issue", csr, "--role", "gcs", "--passphrase-file", str(linked),
                    match="symbolic link")
    assert err == f"skyseal: {linked} is a symbolic link; a passphrase file must be a regular file"
    cli("issue", csr, "--role", "gcs", env={"SKYSEAL_PASSPHRASE": "s3cret passphrase"})
    # the keystore directory from the environment, then the XDG/HOME default
    out = cli("list", keystore=False, env={"SKYSEAL_KEYSTORE": str(cli.ks)}).stdout
    assert f"keystore {cli.ks}" in out
    cli("new-node", "uav1", "--role", "uav", "--family", "pq", keystore=False)
    assert (cli.home / ".local/share/skyseal/nodes/uav1/signing.key").is_file()
    assert not any("PRIVATE KEY" in text for text in cli.outputs)


def test_pq_fleet(cli: Cli) -> None:
    cli("init-authority", "--family", "pq", "--validity-days", "30", "--no-passphrase")
    cli("new-node", "uav1", "--role", "uav")
    cli("issue", str(cli.ks / "nodes/uav1/request.csr"), "--role", "uav", "--validity-days", "7")
    assert re.search(r"uav1\s+role uav\s+pq", cli("list").stdout)
    bad = cli("init-authority", "--validity-days", "0", ok=False)
    assert bad.returncode == 2
    assert "validity must be 1 to 36500 days" in bad.stderr
    bad = cli("enroll-token", "x", "--role", "uav", "--ttl", "30d", ok=False)
    assert bad.returncode == 2
    assert "at most 7 days" in bad.stderr


def test_mavlink_key(cli: Cli, tmp_path: Path) -> None:
    """A MAVLink 2 key the sim and the gateway read; 0600 everywhere; never printed."""
    from skyseal.cli._sim import _mavlink_key  # noqa: PLC0415 - the vehicle side's reader

    made = cli("mavlink-key", "uav1")
    path = cli.ks / "mavlink/uav1.key"
    assert made.stdout == f"created MAVLink 2 signing key 'uav1': {path}\n"
    assert os.stat(path).st_mode & 0o777 == 0o600
    key = _mavlink_key(str(path))
    assert key is not None
    assert len(key) == 32
    again = cli("mavlink-key", "uav1", "--out", str(tmp_path / "vehicle.key"))
    assert "(exists, kept)" in again.stdout
    assert _mavlink_key(str(tmp_path / "vehicle.key")) == key
    assert os.stat(tmp_path / "vehicle.key").st_mode & 0o777 == 0o600
    cli.fails("mavlink-key", "uav1", "--out", str(tmp_path / "vehicle.key"),
              match="vehicle.key already exists; refusing to overwrite it")
    cli.fails("mavlink-key", "bad/name", match="invalid")
    assert not any(key.hex() in text for text in cli.outputs)


def _issued(cli: Cli) -> set[str]:
    return {p.name for p in (cli.ks / "authority/issued").glob("*.crt")}


def test_issue_refuses_impersonation(fleet: Cli, tmp_path: Path) -> None:
    """A CSR only asks: a live name, an ungranted role or a replayed CSR is refused."""
    cli = fleet
    before = _issued(cli)
    attacker = Cli(tmp_path / "mallory")
    attacker.ks = tmp_path / "mallory/ks"
    attacker("new-node", "gcs1", "--role", "gcs")
    evil = str(attacker.ks / "nodes/gcs1/request.csr")
    err = cli.fails("issue", evil, "--role", "gcs",
                    match=r"'gcs1' already has a valid certificate \(serial [0-9a-f]+, role gcs\)")
    assert "pass --replace" in err
    # the genuine gcs1 request offered again is a second certificate too: refused, naming
    # the certificate it already has (the way out) and --replace
    err = cli.fails("issue", str(cli.ks / "nodes/gcs1/request.csr"), "--role", "gcs",
                    match="refusing to issue a second certificate for this request: 'gcs1' "
                          r"has one \(serial [0-9a-f]+, role gcs\) in ")
    recorded = Path(err.split(" in ", 1)[1].split(";", 1)[0])
    assert recorded.read_bytes() == (cli.ks / "nodes/gcs1/node.crt").read_bytes()
    assert "pass --replace" in err
    attacker("new-node", "uav5", "--role", "gcs")
    climb = str(attacker.ks / "nodes/uav5/request.csr")
    cli.fails("issue", climb, match=r"pass --role ROLE: the role you grant 'uav5' "
                                    r"\(the request asks for 'gcs'")
    cli.fails("issue", climb, "--role", "uav",
              match="request for 'uav5' asks for role 'gcs', but --role uav was granted")
    assert _issued(cli) == before  # nothing was signed
    assert "revocation list: number 1, 0 revoked" in cli("list").stdout

    # an explicit replacement: new keys for uav1, the old certificate revoked in the same step
    old = re.search(r"uav1\s+role uav\s+ed25519\s+serial ([0-9a-f]+)\s+valid", cli("list").stdout)
    assert old is not None
    renewed = Cli(tmp_path / "uav1-new")
    renewed.ks = tmp_path / "uav1-new/ks"
    renewed("new-node", "uav1", "--role", "uav")
    out = cli("issue", str(renewed.ks / "nodes/uav1/request.csr"), "--role", "uav",
              "--replace").stdout
    new = re.search(r"serial\s+([0-9a-f]+)\n\s+role\s+uav\n", out)
    assert new is not None, out
    assert f"replaced     serial {old.group(1)} (revoked: superseded)" in out
    listing = cli("list").stdout
    assert re.search(rf"uav1\s+role uav\s+ed25519\s+serial {old.group(1)}\s+revoked", listing)
    assert re.search(rf"uav1\s+role uav\s+ed25519\s+serial {new.group(1)}\s+valid", listing)
    assert "revocation list: number 2, 1 revoked" in listing
    crl = subprocess.run(["openssl", "crl", "-text", "-noout", "-in",
                          str(cli.ks / "authority/crl.pem")], capture_output=True, text=True,
                         check=True)
    assert "Superseded" in crl.stdout


def test_enroll_token_refuses_a_live_name(fleet: Cli) -> None:
    cli = fleet
    err = cli.fails("enroll-token", "gcs1", "--role", "gcs",
                    match=r"refusing a token: 'gcs1' already has a valid certificate")
    assert "pass --replace" in err
    assert "enrollment tokens" not in cli("list").stdout  # no record was made
    cli("enroll-token", "gcs2", "--role", "gcs")  # a new name is fine
    token = cli("enroll-token", "gcs1", "--role", "gcs", "--replace")
    assert token.stdout.startswith("sks1-")
    assert re.search(r"revoked 'gcs1' serial [0-9a-f]+ \(superseded\)", token.stderr)
    listing = cli("list").stdout
    assert re.search(r"gcs1\s+role gcs\s+ed25519\s+serial [0-9a-f]+\s+revoked", listing)
    assert re.search(r"gcs1\s+role gcs\s+unused", listing)


def test_authority_key_needs_a_passphrase(cli: Cli, tmp_path: Path) -> None:
    """No passphrase, no terminal, no --no-passphrase: nothing is created."""
    err = cli.fails("init-authority", match="the authority key needs a passphrase")
    for hint in ("--passphrase-file FILE", "SKYSEAL_PASSPHRASE", "--no-passphrase"):
        assert hint in err
    assert not (cli.ks / "authority").exists()
    pw = tmp_path / "pw"
    pw.write_text("pw\n")
    pw.chmod(0o600)
    cli.fails("init-authority", "--no-passphrase", "--passphrase-file", str(pw),
              match="not both")
    cli.fails("init-authority", "--no-passphrase", env={"SKYSEAL_PASSPHRASE": "x"},
              match="SKYSEAL_PASSPHRASE is set")
    assert not (cli.ks / "authority").exists()

    made = cli("init-authority", env={"SKYSEAL_PASSPHRASE": "from the environment"})
    assert "(passphrase-protected)" in made.stdout
    assert made.stderr == ""
    assert b"ENCRYPTED PRIVATE KEY" in (cli.ks / "authority/authority.key").read_bytes()
    cli("new-node", "uav1", "--role", "uav")
    csr = str(cli.ks / "nodes/uav1/request.csr")
    err = cli.fails("issue", csr, "--role", "uav", match="passphrase-protected and no "
                    "passphrase was given")
    assert "--passphrase-file FILE or set SKYSEAL_PASSPHRASE" in err
    cli("issue", csr, "--role", "uav", env={"SKYSEAL_PASSPHRASE": "from the environment"})
    (tmp_path / "g.toml").write_text(GRANTS)
    for args in (("policy", str(tmp_path / "g.toml"), "--allow-unknown"), ("revoke", "uav1"),
                 ("enroll-token", "uav1", "--role", "uav", "--replace"),
                 ("zenoh-config", "--out", str(tmp_path / "z"), "--router-listen",
                  "tls/127.0.0.1:7447", "--nodes", "uav1", "--grants", str(tmp_path / "g.toml"))):
        cli.fails(*args, match="passphrase-protected and no passphrase was given")


def test_no_passphrase_is_explicit_and_warned(cli: Cli) -> None:
    made = cli("init-authority", "--no-passphrase")
    assert "(NOT passphrase-protected)" in made.stdout
    warnings = made.stderr.strip().splitlines()
    assert len(warnings) == 1
    assert warnings[0].startswith("warning: ")
    assert "is not passphrase-protected (--no-passphrase)" in warnings[0]
    assert b"ENCRYPTED" not in (cli.ks / "authority/authority.key").read_bytes()
    cli("new-node", "uav1", "--role", "uav")
    cli("issue", str(cli.ks / "nodes/uav1/request.csr"), "--role", "uav")


def _on_a_terminal(cli: Cli, answers: list[str], *args: str,
                   keystore: Path | None = None) -> tuple[int, str]:
    """Run ``skyseal keys ARGS`` on a pseudo-terminal, typing each answer at each prompt."""
    argv = [sys.executable, "-m", "skyseal", "keys", *args, "--keystore",
            str(keystore or cli.ks)]
    pid, fd = pty.fork()
    if pid == 0:  # pragma: no cover - the child
        os.execve(argv[0], argv, cli.env)  # noqa: S606 - a fixed argv, no shell
    out = b""
    answered = 0  # out[:answered] holds the prompts answered so far
    pending = list(answers)
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline:
            ready, _, _ = select.select([fd], [], [], 0.2)
            if ready:
                try:
                    chunk = os.read(fd, 4096)
                except OSError:  # EIO: the child closed the terminal
                    break
                if not chunk:
                    break
                out += chunk
                if pending and out[answered:].rstrip().endswith(b":"):
                    os.write(fd, pending.pop(0).encode() + b"\n")
                    answered = len(out)
    finally:
        os.close(fd)
        _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status), out.decode(errors="replace")


def test_passphrase_asked_on_a_terminal(cli: Cli) -> None:
    code, out = _on_a_terminal(cli, ["typed passphrase", "typed passphrase"], "init-authority")
    assert code == 0, out
    assert "passphrase for the new authority key:" in out
    assert "typed passphrase" not in out  # not echoed
    assert b"ENCRYPTED PRIVATE KEY" in (cli.ks / "authority/authority.key").read_bytes()
    cli("new-node", "uav1", "--role", "uav")
    csr = str(cli.ks / "nodes/uav1/request.csr")
    code, out = _on_a_terminal(cli, ["wrong"], "issue", csr, "--role", "uav")
    assert code == 2
    assert "wrong passphrase" in out
    code, out = _on_a_terminal(cli, ["typed passphrase"], "issue", csr, "--role", "uav")
    assert code == 0, out
    assert "issued certificate for 'uav1' (role uav" in out
    code, out = _on_a_terminal(cli, ["one", "two"], "init-authority",
                               keystore=cli.ks.parent / "other")
    assert code == 2
    assert "the two passphrases differ" in out


def test_unsafe_keystore_directories_and_inputs_are_refused(fleet: Cli, tmp_path: Path) -> None:
    """Issue 10: one rule for every directory and file the commands read (docs/keystore.md §3)."""
    cli = fleet
    for d in (cli.ks, cli.ks / "nodes", cli.ks / "authority/issued"):
        d.chmod(0o777)
        err = cli.fails("list", match="writable by group or others")
        assert err == (f"skyseal: {d} is writable by group or others (mode 0777); "
                       f"fix it with: chmod 700 {d}")
        d.chmod(0o700)
    node = cli.ks / "nodes/uav1"
    node.rename(tmp_path / "uav1-real")
    node.symlink_to(tmp_path / "uav1-real", target_is_directory=True)
    cli.fails("list", match=f"{node} is a symbolic link; a directory must be a real directory")
    node.unlink()
    (tmp_path / "uav1-real").rename(node)
    cli("list")
    # a request named on the command line is read under the public-file rule: a group-writable
    # one could have been swapped for another key's
    csr = tmp_path / "uav1.csr"
    csr.write_bytes((node / "request.csr").read_bytes())
    csr.chmod(0o664)
    cli.fails("issue", str(csr), "--role", "uav",
              match=re.escape(f"{csr} is writable by group or others (mode 0664); "
                              f"fix it with: chmod 644 {csr}"))


def _run_hint(cli: Cli, line: str, **subst: str) -> subprocess.CompletedProcess[str]:
    """Run the command quoted in a printed hint (`skyseal ...`) as printed, nothing added."""
    m = re.search(r"`(skyseal [^`]+)`", line)
    assert m is not None, line
    argv = [subst.get(a, a) for a in shlex.split(m.group(1))]
    return subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True,
                          timeout=60, check=False, env=cli.env, cwd=cli.ks.parent)


def test_printed_next_steps_run_as_printed(cli: Cli, tmp_path: Path) -> None:
    """Issue 12: a `next:` line carries the --keystore and --passphrase-file it was given."""
    pw = tmp_path / "pw"
    pw.write_text("hint passphrase\n")
    pw.chmod(0o600)
    secret = ("--passphrase-file", str(pw))
    cli("init-authority", *secret)
    out = cli("new-node", "gcs1", "--role", "gcs", *secret).stdout
    hint = out.splitlines()[-1]
    assert hint.startswith("next: `skyseal keys issue "), out
    done = _run_hint(cli, hint)  # no SKYSEAL_* in the environment: the line must say it all
    assert done.returncode == 0, done.stderr
    assert "issued certificate for 'gcs1' (role gcs" in done.stdout
    assert (cli.ks / "nodes/gcs1/node.crt").is_file()
    err = cli.fails("revoke", "ghost", match="unknown node or serial 'ghost'")
    listed = _run_hint(cli, err)
    assert listed.returncode == 0, listed.stderr
    assert f"keystore {cli.ks}" in listed.stdout

    rotated = cli("rotate-authority", *secret).stdout
    retire = next(line for line in rotated.splitlines() if "`skyseal keys retire-authority" in line)
    done = _run_hint(cli, retire)
    assert done.returncode == 0, done.stderr
    assert "retired authority" in done.stdout


def test_policy_refuses_no_grants_and_unknown_roles(fleet: Cli, tmp_path: Path) -> None:
    """Issue 12: an empty grants file or a role/name nobody has is refused unless asked for."""
    cli = fleet
    empty = tmp_path / "empty.toml"
    empty.write_text("# nothing yet\n")
    err = cli.fails("policy", str(empty), match="refusing to sign: .*empty.toml has no grants")
    assert "--allow-empty" in err
    assert "policy: serial 1," in cli("list").stdout  # nothing was signed
    assert "with 0 grant(s)" in cli("policy", str(empty), "--allow-empty").stdout

    typo = tmp_path / "typo.toml"
    typo.write_text(GRANTS + '\n[[grant]]\nrole = "uva"\nsubscribe = ["fleet/x/**"]\n'
                    '\n[[grant]]\nname = "gsc1"\npublish = ["fleet/x/**"]\n')
    err = cli.fails("policy", str(typo), match=r"refusing to sign: role=uva, name=gsc1 in "
                    r".*typo\.toml matches no certificate, request or enrollment token")
    assert "--allow-unknown" in err
    assert "policy: serial 2," in cli("list").stdout
    assert "with 4 grant(s)" in cli("policy", str(typo), "--allow-unknown").stdout
    # a role or name that an enrollment token (or a kept request) carries is known
    later = tmp_path / "later.toml"
    later.write_text('[[grant]]\nrole = "relay"\npublish = ["fleet/relay/**"]\n'
                     '\n[[grant]]\nname = "uav9"\npublish = ["fleet/uav9/**"]\n')
    cli.fails("policy", str(later), match="role=relay, name=uav9 in")
    cli("enroll-token", "relay1", "--role", "relay")
    cli("new-node", "uav9", "--role", "uav")
    assert "with 2 grant(s)" in cli("policy", str(later)).stdout


def test_a_damaged_policy_is_reported_and_replaced(fleet: Cli, tmp_path: Path) -> None:
    """Issue 12: a truncated policy.bin does not stop `keys list`, and `keys policy` replaces it."""
    cli = fleet
    cli("policy", str(tmp_path / "grants.toml"))  # serial 2
    path = cli.ks / "authority/policy.bin"
    path.write_bytes(path.read_bytes()[:60])
    listing = cli("list")
    line = next(x for x in listing.stdout.splitlines() if x.startswith("policy:"))
    assert line.startswith(f"policy: DAMAGED: {path}: ")
    assert re.search(r"uav1\s+role uav", listing.stdout)  # the rest is still listed
    fixed = _run_hint(cli, line, **{"GRANTS.toml": str(tmp_path / "grants.toml")})
    assert fixed.returncode == 0, fixed.stderr
    assert fixed.stderr.startswith(f"warning: replaced a damaged policy ({path}: ")
    signed = re.search(r"signed policy serial (\d+)", fixed.stdout)
    assert signed is not None, fixed.stdout
    serial = int(signed.group(1))
    assert serial > 2  # above any serial a node may hold
    assert f"policy: serial {serial}, 2 grant(s)" in cli("list").stdout
    path.write_bytes(b"")  # nothing left, not even the header
    cli("policy", str(tmp_path / "grants.toml"))
    assert "policy: serial " in cli("list").stdout


def test_revoked_keys_are_not_certified_again(fleet: Cli) -> None:
    """Issue 12: re-issuing the request of a revoked node minted a valid certificate."""
    cli = fleet
    csr = str(cli.ks / "nodes/uav1/request.csr")
    cli("revoke", "uav1", "--reason", "key-compromise")
    for extra in ((), ("--replace",)):
        err = cli.fails("issue", csr, "--role", "uav", *extra,
                        match=r"the keys of this request for 'uav1' were revoked \(serial "
                              r"[0-9a-f]+, key-compromise\); refusing to certify them again")
        assert "make new keys on the node" in err
    assert len(list((cli.ks / "authority/issued").glob("uav1-*.crt"))) == 1
