"""``skyseal pub``/``echo`` as ``ros2 topic pub``/``echo`` (issue 12, items 1 and 3): real
processes over Zenoh on loopback, with no key service (``--static-trust``)."""

from __future__ import annotations

import contextlib
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import yaml

from skyseal.keyring import LinkNode, parse_grants, write_zenoh_configs
from skyseal.keyring._zenohcfg import access_control
from skyseal.lab import KeystoreFleet, free_port, keystore_fleet

GRANTS = """
[[grant]]
role = "gcs"
publish = ["fleet/*/cmd/**"]

[[grant]]
role = "uav"
subscribe = ["fleet/${name}/cmd/**"]

[[grant]]
role = "rogue"
subscribe = ["fleet/uav1/**"]
"""
SETPOINT = "{position: [1, 2, -5], velocity: [.nan, .nan, .nan], yaw: 1.5}"
TRAJECTORY = "ros2:px4_msgs/msg/TrajectorySetpoint;"
COMMAND = "ros2:px4_msgs/msg/VehicleCommand;"


@pytest.fixture
def fleet(tmp_path: Path) -> KeystoreFleet:
    return keystore_fleet(tmp_path / "fleet", (("gcs1", "gcs"), ("uav1", "uav"),
                                               ("rogue", "rogue")), grants=GRANTS)


def skyseal(*args: str | bytes) -> list[str | bytes]:
    return [sys.executable, "-m", "skyseal", *args]


def env() -> dict[str, str]:
    e = dict(os.environ)
    e.pop("SKYSEAL_KEYSTORE", None)
    e["PYTHONUNBUFFERED"] = "1"
    return e


class Echo:
    """A running ``skyseal echo``; its stderr read by a thread, line by line."""

    def __init__(self, fleet: KeystoreFleet, keyexpr: str, *extra: str,
                 node: str = "uav1") -> None:
        self.port = free_port()
        self.proc = subprocess.Popen(
            skyseal("echo", keyexpr, "--keystore", str(fleet.root), "--node", node,
                    "--listen", f"tcp/127.0.0.1:{self.port}", "--static-trust", *extra),
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env())
        self.lines: queue.Queue[str] = queue.Queue()
        self.err: list[str] = []
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()
        self.wait_for("listening on")

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.put(line)

    def wait_for(self, text: str, timeout: float = 30) -> str:
        """The first stderr line (from now on) holding ``text``, while the echo runs."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.1)
            except queue.Empty:
                assert self.proc.poll() is None, "".join(self.err)
                continue
            self.err.append(line)
            if text in line:
                return line
        raise AssertionError(f"no {text!r} on stderr: {''.join(self.err)}")

    def stop(self, *, exits: bool = False) -> tuple[str, str]:
        """SIGINT (if still running; with ``exits``, after it had 30 s to end on its
        own, e.g. at --count), then its stdout and all of its stderr."""
        if exits:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout=30)
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout=30)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
        assert self.proc.stdout is not None
        out = self.proc.stdout.read()
        self.proc.stdout.close()
        self.reader.join(timeout=10)  # it ends at the pipe's end of file
        assert self.proc.stderr is not None
        self.proc.stderr.close()
        while not self.lines.empty():
            self.err.append(self.lines.get())
        return out, "".join(self.err)


def pub(fleet: KeystoreFleet, *args: str | bytes, ports: tuple[int, ...] = (), node: str = "gcs1",
        stdin: bytes | None = None) -> subprocess.CompletedProcess[bytes]:
    connect: list[str] = []
    for p in ports:
        connect += ["--connect", f"tcp/127.0.0.1:{p}"]
    if not connect:
        connect = ["--listen", f"tcp/127.0.0.1:{free_port()}"]
    return subprocess.run(
        skyseal("pub", *args, "--keystore", str(fleet.root), "--node", node, *connect,
                "--mode", "peer", "--static-trust"),
        input=stdin, capture_output=True, timeout=60, env=env(), check=False)


def last_line(r: subprocess.CompletedProcess[bytes]) -> str:
    """The one error line of a refused pub (after the static-trust warning line)."""
    lines = r.stderr.decode().splitlines()
    assert [ln for ln in lines if ln.startswith("skyseal")] == lines[-1:], lines
    assert "Traceback" not in r.stderr.decode()
    return lines[-1]


def documents(out: str) -> list[Any]:
    """The YAML documents of an echo's output (ros2's trailing ``---`` ends the last one)."""
    docs = list(yaml.safe_load_all(out))
    assert docs, out
    assert docs[-1] is None, out  # every document is ended by a --- line
    return docs[:-1]


def test_echo_decodes_the_type_its_content_type_names_as_block_yaml(
        fleet: KeystoreFleet) -> None:
    """No --type: a TrajectorySetpoint (sent with the ros2-style positional short type)
    prints as its fields; --verbose --field gives metadata fields and one field; a wrong
    --type is said at once, naming both content types."""
    plain = Echo(fleet, "fleet/uav1/cmd/**", "--count", "3")
    verbose = Echo(fleet, "fleet/uav1/cmd/**", "--count", "3", "--verbose",
                   "--field", "position")
    wrong = Echo(fleet, "fleet/uav1/cmd/**", "--type", "px4_msgs/VehicleCommand")
    try:
        r = pub(fleet, "fleet/uav1/cmd/trajectory_setpoint", "px4_msgs/TrajectorySetpoint",
                SETPOINT, "-r", "20", "-t", "3", ports=(plain.port, verbose.port, wrong.port))
        assert r.returncode == 0, r.stderr
        assert r.stdout.decode().count("publishing #") == 3
        line = wrong.wait_for("wrong_content_type")
        assert "fleet/uav1/cmd/trajectory_setpoint from gcs1" in line
        assert TRAJECTORY in line
        assert f"not --type's {COMMAND}" in line
        assert len(line.strip().splitlines()) == 1
    finally:
        (out, err), (vout, _) = plain.stop(exits=True), verbose.stop(exits=True)
        wout, werr = wrong.stop()
    docs = documents(out)
    assert [d["position"] for d in docs] == [[1.0, 2.0, -5.0]] * 3, (out, err)
    assert all(d["yaw"] == 1.5 for d in docs)
    heads = [ln for ln in out.splitlines() if ln.startswith("#")]
    assert len(heads) == 3
    assert heads[0].startswith("# fleet/uav1/cmd/trajectory_setpoint from gcs1 (gcs) seq ")
    assert " suite ed25519 " in heads[0]
    assert TRAJECTORY in heads[0]
    assert "\n---\n" in out
    assert "[" not in out.replace(heads[0], "")
    assert "3 verified" in err
    vdocs = documents(vout)
    assert [d["message"] for d in vdocs] == [[1.0, 2.0, -5.0]] * 3
    assert {(d["keyexpr"], d["sender"], d["role"], d["suite"]) for d in vdocs} == {
        ("fleet/uav1/cmd/trajectory_setpoint", "gcs1", "gcs", "ed25519")}
    assert all(d["content_type"].startswith(TRAJECTORY) for d in vdocs)
    assert len({d["seq"] for d in vdocs}) == 3
    assert wout == ""
    assert "0 verified, rejected: wrong_content_type 3" in werr


def test_text_binary_stdin_and_file_data(fleet: KeystoreFleet, tmp_path: Path) -> None:
    """DATA that is not UTF-8 is sent as the bytes given (no UnicodeEncodeError); `-`
    reads stdin; --file reads a file; echo shows text as `data:` and bytes as !!binary."""
    echo = Echo(fleet, "fleet/uav1/cmd/**", "--count", "3")
    blob = bytes(range(256))
    f = tmp_path / "note.txt"
    f.write_text("from a file\n")
    try:
        for args, stdin in (((b"fleet/uav1/cmd/raw", b"\xff\xfeok"), None),
                            (("fleet/uav1/cmd/blob", "-"), blob),
                            (("fleet/uav1/cmd/note", "--file", str(f)), None)):
            r = pub(fleet, *args, "--once", ports=(echo.port,), stdin=stdin)
            assert r.returncode == 0, r.stderr
            assert b"Traceback" not in r.stderr
            assert r.stdout.count(b"publishing #") == 1
    finally:
        out, err = echo.stop(exits=True)
    assert [d["data"] for d in documents(out)] == [b"\xff\xfeok", blob, "from a file\n"]
    assert "application/octet-stream" in out
    assert "text/plain" in out
    assert "3 verified" in err


def test_pub_refuses_what_receivers_would_reject_and_echo_says_each_rejection(
        fleet: KeystoreFleet) -> None:
    """rogue has no publish grant: pub refuses in one line; --force sends, and echo says
    at once that it rejected them and whom they named."""
    r = pub(fleet, "fleet/uav1/cmd/land", "land now", "--once", node="rogue")
    assert r.returncode == 2
    assert last_line(r) == (
        "skyseal: node 'rogue' (role rogue) has no grant to publish on fleet/uav1/cmd/land: "
        "every receiver rejects it (not_authorized); --force sends it anyway")
    assert b"publishing" not in r.stdout
    echo = Echo(fleet, "fleet/uav1/cmd/**")
    try:
        r = pub(fleet, "fleet/uav1/cmd/land", "land now", "-t", "2", "-r", "20", "--force",
                node="rogue", ports=(echo.port,))
        assert r.returncode == 0, r.stderr
        assert b"skyseal pub: --force: node 'rogue'" in r.stderr
        line = echo.wait_for("not_authorized")
        assert "sent as rogue (rogue) on fleet/uav1/cmd/land" in line
    finally:
        out, err = echo.stop()
    assert "land now" not in out
    assert "0 verified" in err


def test_pub_refuses_a_revoked_node(fleet: KeystoreFleet) -> None:
    cert = fleet.identities["gcs1"].certificate
    assert cert is not None
    fleet.keystore.revoke(fleet.authority, [cert.serial])
    r = pub(fleet, "fleet/uav1/cmd/land", "land now", "--once")
    assert r.returncode == 2
    assert last_line(r) == ("skyseal: node 'gcs1' is revoked: every receiver rejects what it "
                            "sends (revoked); --force sends it anyway")


@pytest.mark.parametrize(("keyexpr", "said"), [
    ("fleet/uav2/cmd/**", "has no grant to read fleet/uav2/cmd/**: publishers do not seal "
                          "for it, nothing will be delivered (wrong_recipient)"),
    ("fleet/**", "may read only some keys of fleet/**"),
])
def test_echo_says_at_start_what_its_node_may_not_read(fleet: KeystoreFleet, keyexpr: str,
                                                        said: str) -> None:
    echo = Echo(fleet, keyexpr)  # the warning comes before "listening on"
    try:
        assert any(said in ln and ln.startswith("skyseal echo: warning: node 'uav1' (role uav)")
                   for ln in echo.err), echo.err
    finally:
        echo.stop()


def test_config_is_the_session_flag_and_session_a_hidden_alias(
        fleet: KeystoreFleet, tmp_path: Path) -> None:
    for command in ("pub", "echo"):
        h = subprocess.run(skyseal(command, "--help"), capture_output=True, text=True,
                           timeout=60, env=env(), check=False)
        assert "--config FILE" in h.stdout
        assert "--session" not in h.stdout
    missing = tmp_path / "none.toml"
    for flag in ("--config", "--session"):
        r = subprocess.run(skyseal("pub", "fleet/uav1/cmd/x", "hi", "--keystore",
                                   str(fleet.root), "--node", "gcs1", flag, str(missing)),
                           capture_output=True, text=True, timeout=60, env=env(), check=False)
        assert r.returncode == 2
        assert r.stderr.startswith("skyseal: "), r.stderr
        assert str(missing) in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1


def test_pub_warns_when_the_generated_router_acl_drops_it(fleet: KeystoreFleet,
                                                          tmp_path: Path) -> None:
    """The router config was generated from grants without gcs's mission key; the policy
    has it since: pub warns before it connects (here to no router at all)."""
    old = parse_grants('[[grant]]\nrole = "gcs"\npublish = ["fleet/*/cmd/**"]\n')
    out = tmp_path / "zenoh"
    write_zenoh_configs(fleet.authority, out=out, router_listen=[f"tls/127.0.0.1:{free_port()}"],
                        nodes=[LinkNode("gcs1", "gcs"), LinkNode("uav1", "uav")], grants=old)
    fleet.keystore.publish_policy(fleet.authority, parse_grants(
        GRANTS + '\n[[grant]]\nrole = "gcs"\npublish = ["fleet/*/mission/**"]\n'))
    args = ("--keystore", str(fleet.root), "--node", "gcs1", "--static-trust", "--once",
            "--config", str(out / "gcs1.toml"), "--wait", "0")
    r = subprocess.run(skyseal("pub", "fleet/uav1/mission/x", "hi", *args),
                       capture_output=True, text=True, timeout=60, env=env(), check=False)
    first = r.stderr.splitlines()[0]
    assert first.startswith(f"skyseal pub: warning: the router configured by "
                            f"{out / 'router.json5'} drops gcs1's put on fleet/uav1/mission/x")
    assert first.endswith("see: skyseal keys zenoh-config --help)")
    assert subprocess.run(skyseal("keys", "zenoh-config", "--help"), capture_output=True,
                          timeout=60, env=env(), check=False).returncode == 0  # runs as printed
    r = subprocess.run(skyseal("pub", "fleet/uav1/cmd/x", "hi", *args),
                       capture_output=True, text=True, timeout=60, env=env(), check=False)
    assert "warning" not in r.stderr


@pytest.mark.parametrize("default_deny", [True, False])
def test_the_acl_reading_matches_the_grants_it_was_made_from(default_deny: bool) -> None:
    from skyseal.cli._pubsub_checks import acl_allows_put  # noqa: PLC0415 - the unit

    nodes = [LinkNode("gcs1", "gcs"), LinkNode("uav1", "uav"), LinkNode("rogue", "rogue")]
    acl = access_control(parse_grants(GRANTS), nodes, default_deny=default_deny)
    assert acl_allows_put(acl, "gcs1", "fleet/uav1/cmd/land") is True
    assert acl_allows_put(acl, "uav1", "fleet/uav1/cmd/land") is False
    assert acl_allows_put(acl, "rogue", "fleet/uav2/cmd/land") is False
    assert acl_allows_put(acl, "stranger", "fleet/uav1/cmd/land") is False
    assert acl_allows_put(acl, "gcs1", "@skyseal/key/fleet/uav1/cmd/land") is True
    assert acl_allows_put({**acl, "subjects": [{"id": "x", "interfaces": ["lo"]}]},
                          "gcs1", "fleet/uav1/cmd/land") is None


def test_pub_repeats_until_stopped_by_default_and_echo_once_takes_one(
        fleet: KeystoreFleet) -> None:
    """As ros2 topic pub: with no --once or --times it publishes (at 1 Hz) until Ctrl-C."""
    echo = Echo(fleet, "fleet/uav1/cmd/**", "--once")
    proc = subprocess.Popen(
        skyseal("pub", "fleet/uav1/cmd/land", "land now", "--keystore",
                str(fleet.root), "--node", "gcs1", "--connect", f"tcp/127.0.0.1:{echo.port}",
                "--mode", "peer", "--static-trust"),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env())
    try:
        assert proc.stdout is not None
        for _ in range(2):  # one second apart
            assert proc.stdout.readline().startswith("publishing #")
        assert proc.poll() is None
        out, err = echo.stop(exits=True)
        proc.send_signal(signal.SIGINT)
        _, perr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0
    assert "skyseal pub: stopped after" in perr
    assert [d["data"] for d in documents(out)] == ["land now"]
    assert "1 verified" in err


def test_field_and_type_errors_are_one_line_before_any_zenoh_io(
        fleet: KeystoreFleet, capsys: pytest.CaptureFixture[str]) -> None:
    from skyseal.cli import main  # noqa: PLC0415 - the command's own entry point

    node = ["--keystore", str(fleet.root), "--node", "uav1", "--static-trust",
            "--listen", f"tcp/127.0.0.1:{free_port()}"]
    cases = {
        ("echo", "fleet/uav1/cmd/**", "--type", "px4_msgs/TrajectorySetpoint", "--field",
         "posit"): "skyseal: --field posit: px4_msgs/msg/TrajectorySetpoint has no field "
                   "'posit' (fields: timestamp, position, velocity, acceleration, jerk, yaw, "
                   "yawspeed)",
        ("echo", "fleet/uav1/cmd/**", "--type", "nosuch_msgs/Thing"):
            "skyseal: --type: ROS package 'nosuch_msgs' is not installed (no module "
            "nosuch_msgs.msg)",
        ("pub", "fleet/uav1/cmd/x", "px4_msgs/VehicleCommand", "{}", "--type",
         "px4_msgs/VehicleCommand"): "skyseal: the type is given twice: "
                                     "'px4_msgs/VehicleCommand' and --type px4_msgs/VehicleCommand",
        ("pub", "fleet/uav1/cmd/x"): "skyseal: give DATA (text), - to read it from stdin, or "
                                     "--file PATH",
    }
    for argv, message in cases.items():
        capsys.readouterr()
        assert main([*argv, *node]) == 2
        out, err = capsys.readouterr()
        assert out == ""
        assert err.strip() == message
