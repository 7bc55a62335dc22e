"""``skyseal sim --mavlink``: the vehicle's MAVLink face as a process, signing enforced."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from skyseal.flight import MavlinkSetpointSink, MavResult, NoAckError


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_sim_mavlink_face_arms_only_for_the_key(tmp_path: Path) -> None:
    key = os.urandom(32)
    key_file = tmp_path / "mavlink.key"
    key_file.write_text(key.hex())
    port = free_udp_port()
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
