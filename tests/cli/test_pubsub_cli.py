"""``skyseal pub`` → ``skyseal echo`` as two processes over real Zenoh on loopback."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from skyseal.lab import free_port, keystore_fleet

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


@pytest.fixture
def keystore(tmp_path: Path) -> Path:
    """A fleet keystore; the tests run no key service, so pub and echo get --static-trust."""
    return keystore_fleet(tmp_path / "fleet", (("gcs1", "gcs"), ("uav1", "uav"),
                                               ("rogue", "rogue")), grants=GRANTS).root


def skyseal(*args: str) -> list[str]:
    return [sys.executable, "-m", "skyseal", *args]


def env() -> dict[str, str]:
    e = dict(os.environ)
    e.pop("SKYSEAL_KEYSTORE", None)
    e["PYTHONUNBUFFERED"] = "1"
    return e


def start_echo(keystore: Path, port: int, *extra: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        skyseal("echo", "fleet/uav1/cmd/**", "--keystore", str(keystore), "--node", "uav1",
                "--listen", f"tcp/127.0.0.1:{port}", "--static-trust", *extra),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env())
    assert proc.stderr is not None
    deadline = time.monotonic() + 30
    line = ""
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if "listening on" in line or not line:
            break
    assert "listening on" in line, line
    return proc


def test_setpoint_from_pub_reaches_echo(keystore: Path) -> None:
    port = free_port()
    echo = start_echo(keystore, port, "--type", "px4_msgs/msg/TrajectorySetpoint",
                      "--count", "3")
    try:
        pub = subprocess.run(
            skyseal("pub", "fleet/uav1/cmd/trajectory_setpoint",
                    "{position: [1, 2, -5], velocity: [.nan, .nan, .nan], yaw: 1.5}",
                    "--type", "px4_msgs/msg/TrajectorySetpoint", "--rate", "20", "--count", "5",
                    "--keystore", str(keystore), "--node", "gcs1",
                    "--connect", f"tcp/127.0.0.1:{port}", "--mode", "peer", "--static-trust"),
            capture_output=True, text=True, timeout=60, env=env(), check=False)
        assert pub.returncode == 0, pub.stderr
        assert pub.stdout.count("publishing #") == 5
        out, err = echo.communicate(timeout=30)
    finally:
        if echo.poll() is None:
            echo.kill()
            echo.communicate()  # reaps it and closes its pipes
    assert echo.returncode == 0, err
    assert out.count("from gcs1 (gcs)") == 3
    docs = [d for d in yaml.safe_load_all(out) if d is not None]
    assert [d["position"] for d in docs] == [[1.0, 2.0, -5.0]] * 3
    assert "3 verified" in err


def test_unauthorized_publisher_is_rejected_and_summarised(keystore: Path) -> None:
    port = free_port()
    echo = start_echo(keystore, port)
    try:
        pub = subprocess.run(
            skyseal("pub", "fleet/uav1/cmd/land", "land now", "--count", "3", "--rate", "20",
                    "--force", "--keystore", str(keystore), "--node", "rogue",
                    "--connect", f"tcp/127.0.0.1:{port}", "--mode", "peer", "--static-trust"),
            capture_output=True, text=True, timeout=60, env=env(), check=False)
        assert pub.returncode == 0, pub.stderr
        time.sleep(0.5)  # let the last sample arrive before stopping the subscriber
        echo.send_signal(signal.SIGINT)
        out, err = echo.communicate(timeout=30)
    finally:
        if echo.poll() is None:
            echo.kill()
            echo.communicate()  # reaps it and closes its pipes
    assert "land now" not in out
    assert "0 verified" in err
    assert "not_authorized 3" in err


def test_pub_errors_are_one_line(keystore: Path) -> None:
    r = subprocess.run(skyseal("pub", "fleet/uav1/cmd/x", "{posit: 1}", "--type",
                               "px4_msgs/msg/TrajectorySetpoint", "--keystore", str(keystore),
                               "--node", "gcs1", "--connect", "tcp/127.0.0.1:1"),
                       capture_output=True, text=True, timeout=60, env=env(), check=False)
    assert r.returncode == 2
    assert r.stderr.strip().startswith("skyseal: posit: no such field")
    assert len(r.stderr.strip().splitlines()) == 1
    r = subprocess.run(skyseal("pub", "fleet/uav1/cmd/x", "hi", "--keystore", str(keystore)),
                       capture_output=True, text=True, timeout=60, env=env(), check=False)
    assert r.returncode == 2
    assert "several nodes" in r.stderr
    r = subprocess.run(skyseal("echo", "x/**", "--keystore", str(keystore), "--node", "uav1",
                               "--connect", f"tcp/127.0.0.1:{free_port()}"),
                       capture_output=True, text=True, timeout=60, env=env(), check=False)
    assert r.returncode == 2
    assert r.stderr.startswith("skyseal: cannot connect to tcp/127.0.0.1:"), r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    # no key service answers: refused in one line, unless --static-trust (the tests above)
    r = subprocess.run(skyseal("echo", "x/**", "--keystore", str(keystore), "--node", "uav1",
                               "--listen", f"tcp/127.0.0.1:{free_port()}"),
                       capture_output=True, text=True, timeout=60, env=env(), check=False)
    assert r.returncode == 2
    assert r.stderr.startswith("skyseal: node 'uav1' has no trust source: no key service "
                               "answered"), r.stderr
    assert r.stderr.rstrip().endswith("(here: --static-trust)")
    assert len(r.stderr.strip().splitlines()) == 1


def _refusal(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    """Run ``skyseal ARGV`` in this process; it must fail in one line before any Zenoh I/O."""
    from skyseal.cli import main  # noqa: PLC0415 - the command's own entry point

    capsys.readouterr()
    assert main(list(argv)) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err.startswith("skyseal: ")
    assert len(err.strip().splitlines()) == 1, err
    return err.strip()


def test_unsafe_passphrase_file_is_refused_alike_by_pub_echo_and_keys(
        keystore: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 10: pub and echo took a 0644 or symlinked passphrase file that keys refused."""
    loose = tmp_path / "loose.pass"
    loose.write_text("a passphrase\n")
    loose.chmod(0o644)
    private = tmp_path / "private.pass"
    private.write_text("a passphrase\n")
    private.chmod(0o600)
    linked = tmp_path / "linked.pass"
    linked.symlink_to(private)
    expected = {
        loose: f"skyseal: {loose} is accessible by group or others (mode 0644); "
               f"fix it with: chmod 600 {loose}",
        linked: f"skyseal: {linked} is a symbolic link; a passphrase file must be a regular file",
    }
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    for path, message in expected.items():
        node = ["--keystore", str(keystore), "--node", "uav1", "--passphrase-file", str(path),
                "--static-trust", "--listen", endpoint]
        assert _refusal(capsys, "pub", "fleet/uav1/telemetry/x", "hi", *node) == message
        assert _refusal(capsys, "echo", "fleet/uav1/cmd/**", *node) == message
        assert _refusal(capsys, "keys", "new-node", "uav9", "--role", "uav", "--keystore",
                        str(keystore), "--passphrase-file", str(path)) == message
    assert not (keystore / "nodes" / "uav9").exists()


@pytest.mark.parametrize("where", ["", "nodes"], ids=["root", "nodes"])
def test_world_writable_keystore_directory_is_refused_by_pub_and_echo(
        keystore: Path, capsys: pytest.CaptureFixture[str], where: str) -> None:
    d = keystore / where if where else keystore
    d.chmod(0o777)
    message = (f"skyseal: {d} is writable by group or others (mode 0777); "
               f"fix it with: chmod 700 {d}")
    node = ["--keystore", str(keystore), "--node", "uav1", "--static-trust",
            "--listen", f"tcp/127.0.0.1:{free_port()}"]
    assert _refusal(capsys, "pub", "fleet/uav1/telemetry/x", "hi", *node) == message
    assert _refusal(capsys, "echo", "fleet/uav1/cmd/**", *node) == message


def test_symlinked_node_directory_is_refused_by_echo(
        keystore: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = keystore / "nodes" / "uav1"
    d.rename(tmp_path / "uav1-elsewhere")
    d.symlink_to(tmp_path / "uav1-elsewhere", target_is_directory=True)
    assert _refusal(capsys, "echo", "fleet/uav1/cmd/**", "--keystore", str(keystore), "--node",
                    "uav1", "--static-trust", "--listen", f"tcp/127.0.0.1:{free_port()}") == (
        f"skyseal: {d} is a symbolic link; a directory must be a real directory")


def test_pub_and_echo_on_the_stream_suite(keystore: Path) -> None:
    """Per route: echo takes ed25519-stream only when asked; by default the per-message
    suite, so a stream-suite sample is refused (unsupported_suite), not quietly taken."""
    for suites, want in (("ed25519-stream", "3 verified"), (None, "unsupported_suite")):
        port = free_port()
        extra = ("--suites", suites) if suites else ()
        echo = start_echo(keystore, port, "--count", "3", *extra)
        try:
            pub = subprocess.run(
                skyseal("pub", "fleet/uav1/cmd/land", "land now", "--count", "5", "--rate",
                        "20", "--suite", "ed25519-stream", "--keystore", str(keystore),
                        "--node", "gcs1", "--connect", f"tcp/127.0.0.1:{port}", "--mode",
                        "peer", "--static-trust"),
                capture_output=True, text=True, timeout=60, env=env(), check=False)
            assert pub.returncode == 0, pub.stderr
            if suites is None:
                time.sleep(0.5)  # let the last sample arrive before stopping the subscriber
                echo.send_signal(signal.SIGINT)
            out, err = echo.communicate(timeout=30)
        finally:
            if echo.poll() is None:
                echo.kill()
                echo.communicate()  # reaps it and closes its pipes
        assert want in err, err
        assert ("land now" in out) == (suites is not None)


def test_pub_refuses_a_suite_that_does_not_encrypt(keystore: Path) -> None:
    got = subprocess.run(skyseal("pub", "fleet/uav1/cmd/land", "x", "--suite", "ed25519-signed",
                                 "--keystore", str(keystore), "--node", "gcs1"),
                         capture_output=True, text=True, timeout=60, env=env(), check=False)
    assert got.returncode != 0
    assert "does not encrypt" in got.stderr
    assert "Traceback" not in got.stderr
