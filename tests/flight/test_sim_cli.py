"""``skyseal sim --mavlink``: the vehicle's MAVLink face as a process, signing enforced."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from skyseal.flight import MavlinkSetpointSink, MavResult, NoAckError
from skyseal.lab import free_port


def test_sim_mavlink_face_arms_only_for_the_key(tmp_path: Path) -> None:
    key = os.urandom(32)
    key_file = tmp_path / "mavlink.key"
    key_file.write_text(key.hex())
    key_file.chmod(0o600)
    port = free_port(udp=True)
    proc = subprocess.Popen(
        [sys.executable, "-m", "skyseal", "sim", "--mavlink", f"udpin:127.0.0.1:{port}",
         "--mavlink-key-file", str(key_file)],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "running MAVLink face" in line, line
        assert "signing required" in line
        with MavlinkSetpointSink(f"udpout:127.0.0.1:{port}", signing_key=os.urandom(32),
                                 command_retries=1, command_timeout=0.3) as wrong:
            try:
                result = wrong.arm()
            except NoAckError:
                result = None
            assert result is None  # a wrongly signed command gets no answer at all
        with MavlinkSetpointSink(f"udpout:127.0.0.1:{port}", signing_key=key,
                                 link_id=1) as sink:
            assert sink.wait_heartbeat(10.0) is not None
            assert sink.arm() is MavResult.ACCEPTED
            assert sink.wait_heartbeat(5.0, predicate=lambda hb: hb.armed) is not None
        deadline = time.monotonic() + 10
        seen = ""
        while "armed" not in seen.replace("disarmed", "") and time.monotonic() < deadline:
            seen += proc.stdout.readline()
        assert " armed " in seen
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.communicate(timeout=10)  # also closes the pipes
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0


def _sim(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "skyseal", "sim", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _exit(proc: subprocess.Popen[str]) -> tuple[str, str]:
    """Wait for a process that should end by itself (killed, and so failing, if not)."""
    try:
        return proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()


def _stop(proc: subprocess.Popen[str]) -> tuple[str, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        out, err = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    return out, err


def test_sim_mavlink_refuses_to_start_unsigned() -> None:
    """Without a key and without --insecure the face never comes up."""
    proc = _sim("--mavlink", f"udpin:127.0.0.1:{free_port(udp=True)}")
    assert proc.stdout is not None
    first = proc.stdout.readline()  # "" (EOF) when it refused; the ready line if not
    if "running MAVLink face" in first:
        _stop(proc)
        pytest.fail(f"the MAVLink face started unsigned: {first}")
    _, err = _exit(proc)
    assert proc.returncode == 2
    err = err.strip()
    assert "\n" not in err, err
    assert err.startswith("skyseal: refusing to run the MAVLink face unsigned"), err
    assert "--mavlink-key-file FILE" in err
    assert "skyseal keys mavlink-key NAME --out FILE" in err
    assert "--insecure" in err


def test_sim_mavlink_key_file_must_be_private(tmp_path: Path) -> None:
    key_file = tmp_path / "mavlink.key"
    key_file.write_text(os.urandom(32).hex())
    key_file.chmod(0o644)
    proc = _sim("--mavlink", f"udpin:127.0.0.1:{free_port(udp=True)}",
                "--mavlink-key-file", str(key_file))
    _, err = _exit(proc)
    assert proc.returncode == 2
    assert "accessible by group or others" in err
    assert "chmod 600" in err


def test_sim_insecure_is_explicit_and_warned(tmp_path: Path) -> None:
    key_file = tmp_path / "mavlink.key"
    key_file.write_text(os.urandom(32).hex())
    key_file.chmod(0o600)
    both = subprocess.run([sys.executable, "-m", "skyseal", "sim", "--mavlink", "udpin:x:1",
                           "--insecure", "--mavlink-key-file", str(key_file)],
                          capture_output=True, text=True, timeout=60, check=False)
    assert both.returncode == 2
    assert "not allowed with argument" in both.stderr
    alone = subprocess.run([sys.executable, "-m", "skyseal", "sim", "--insecure"],
                           capture_output=True, text=True, timeout=60, check=False)
    assert alone.returncode == 2
    assert "are for --mavlink URL" in alone.stderr

    port = free_port(udp=True)
    proc = _sim("--mavlink", f"udpin:127.0.0.1:{port}", "--insecure")
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "running MAVLink face" in line, line
        assert "signing OFF (--insecure)" in line
        with MavlinkSetpointSink(f"udpout:127.0.0.1:{port}", signing_key=None,
                                 insecure=True) as sink:
            assert sink.wait_heartbeat(10.0) is not None
            assert sink.arm() is MavResult.ACCEPTED  # what --insecure means: anyone can
    finally:
        _, err = _stop(proc)
    assert proc.returncode == 0
    warnings = [x for x in err.splitlines() if "warning" in x]
    assert len(warnings) == 1, err
    assert "MAVLink signing is off (--insecure)" in warnings[0]
