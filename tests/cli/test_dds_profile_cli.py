"""``skyseal dds-profile``: the profile for ROS 2 processes skyseal does not start.

The printed environment, given to a plain rclpy process (as an operator gives it to
PX4's XRCE-DDS agent or another node on the drone), keeps its participant on loopback.
"""

from __future__ import annotations

import os
import shlex
import stat
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from skyseal.cli import main
from skyseal.flight import profile_xml
from skyseal.flight._dds import udp_sockets

NODE = textwrap.dedent("""
    import sys, time
    from rclpy.context import Context
    from rclpy.node import Node
    ctx = Context()
    ctx.init(args=[], domain_id=int(sys.argv[1]))
    node = Node("skyseal_test_operator_node", context=ctx)
    print("ready", flush=True)
    time.sleep(60)
""")


def test_prints_the_profile(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["dds-profile"]) == 0
    assert capsys.readouterr().out == profile_xml()


def test_writes_it_private_once(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "dds.xml"
    assert main(["dds-profile", "--out", str(out)]) == 0
    assert out.read_text(encoding="utf-8") == profile_xml()
    assert stat.S_IMODE(out.stat().st_mode) == 0o600
    assert capsys.readouterr().out == (
        f"export FASTRTPS_DEFAULT_PROFILES_FILE={out} FASTDDS_DEFAULT_PROFILES_FILE={out} "
        "SKIP_DEFAULT_XML_FILE=1 ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT\n")
    assert main(["dds-profile", "--out", str(out)]) == 2
    assert capsys.readouterr().err == f"skyseal: {out}: File exists\n"


@pytest.mark.ros
@pytest.mark.parametrize("profiled", [True, False])
def test_a_plain_ros_node_with_that_environment_stays_on_loopback(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], profiled: bool) -> None:
    """With the printed variables a node binds loopback only; without, it does not."""
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("ROS_", "FASTRTPS_", "FASTDDS_")) and k != "SKIP_DEFAULT_XML_FILE"}
    env["ROS_LOG_DIR"] = str(tmp_path / "ros_log")
    if profiled:
        assert main(["dds-profile", "--out", str(tmp_path / "dds.xml")]) == 0
        line = capsys.readouterr().out.removeprefix("export ")
        env.update(kv.split("=", 1) for kv in shlex.split(line))
    proc = subprocess.Popen([sys.executable, "-c", NODE, str(os.getpid() % 200 + 20)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env,
                            text=True, cwd=tmp_path)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline() == "ready\n"  # its node, so its participant, exists
        bound = {addr for addr, _ in udp_sockets(proc.pid).values()}
    finally:
        proc.kill()
        proc.communicate()
    assert bound
    assert (bound == {"127.0.0.1"}) is profiled, bound
