"""``skyseal pub`` → ``skyseal echo`` as two processes over real Zenoh on loopback."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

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
            echo.wait()
    assert echo.returncode == 0, err
    assert out.count("from gcs1 (gcs)") == 3
    assert "position: [1.0, 2.0, -5.0]" in out
    assert "3 verified" in err


def test_unauthorized_publisher_is_rejected_and_summarised(keystore: Path) -> None:
    port = free_port()
    echo = start_echo(keystore, port)
    try:
        pub = subprocess.run(
            skyseal("pub", "fleet/uav1/cmd/land", "land now", "--count", "3", "--rate", "20",
                    "--keystore", str(keystore), "--node", "rogue",
                    "--connect", f"tcp/127.0.0.1:{port}", "--mode", "peer", "--static-trust"),
            capture_output=True, text=True, timeout=60, env=env(), check=False)
        assert pub.returncode == 0, pub.stderr
        time.sleep(0.5)  # let the last sample arrive before stopping the subscriber
        echo.send_signal(signal.SIGINT)
        out, err = echo.communicate(timeout=30)
    finally:
        if echo.poll() is None:
            echo.kill()
            echo.wait()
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
    assert "Unable to connect" in r.stderr
    # no key service answers: refused in one line, unless --static-trust (the tests above)
    r = subprocess.run(skyseal("echo", "x/**", "--keystore", str(keystore), "--node", "uav1",
                               "--listen", f"tcp/127.0.0.1:{free_port()}"),
                       capture_output=True, text=True, timeout=60, env=env(), check=False)
    assert r.returncode == 2
    assert r.stderr.startswith("skyseal: node 'uav1' has no trust source: no key service "
                               "answered"), r.stderr
    assert r.stderr.rstrip().endswith("(here: --static-trust)")
    assert len(r.stderr.strip().splitlines()) == 1
