"""``skyseal gateway`` refuses a weakened session and warns about an accepted one, first thing.

The warnings and refusals come from the configuration alone, before any keystore,
Zenoh or ROS work, so these runs point at a keystore that does not exist: the
process prints its session lines, then fails to load the node (exit 2).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROUTE = """
[[route]]
name = "setpoint"
direction = "inbound"
keyexpr = "fleet/${name}/cmd/trajectory_setpoint"
topic = "/fmu/in/trajectory_setpoint"
type = "px4_msgs/msg/TrajectorySetpoint"
roles = ["gcs"]
[route.safety]
geofence_min = [-10.0, -10.0, -20.0]
geofence_max = [10.0, 10.0, 0.5]
max_speed = 5.0
"""


def run_gateway(tmp_path: Path, session: str) -> subprocess.CompletedProcess[str]:
    config = tmp_path / "gateway.toml"
    config.write_text(f'[node]\nkeystore = "{tmp_path / "nokeys"}"\nname = "uav1"\n\n'
                      f"[session]\n{session}\n{ROUTE}", encoding="utf-8")
    return subprocess.run([sys.executable, "-m", "skyseal", "gateway", "--config", str(config)],
                          capture_output=True, text=True, timeout=120, check=False)


def test_plain_tcp_to_a_local_router_prints_one_warning_line(tmp_path: Path) -> None:
    r = run_gateway(tmp_path, 'mode = "client"\nconnect = ["tcp/127.0.0.1:7447"]')
    assert r.returncode == 2
    warnings = [ln for ln in r.stderr.splitlines() if "warning" in ln]
    assert len(warnings) == 1
    assert warnings[0].startswith("skyseal gateway: warning: tcp/127.0.0.1:7447: no TLS")
    assert r.stdout == ""


def test_a_listener_on_the_radio_side_is_refused(tmp_path: Path) -> None:
    r = run_gateway(tmp_path, 'mode = "peer"\nlisten = ["tls/0.0.0.0:7447"]')
    assert r.returncode == 2
    (line,) = r.stderr.strip().splitlines()
    assert "the gateway listens on tls/0.0.0.0:7447" in line
    assert "allow_insecure" in line


@pytest.mark.parametrize(
    ("session", "refusal"),
    [
        ('mode = "peer"\nlisten = ["tcp/0.0.0.0:7447"]', "is tcp/ without TLS"),
        ('mode = "client"\nconnect = ["tls/127.0.0.1:7447"]\ngossip = true', "gossip is on"),
        ('mode = "client"\nconnect = ["tls/127.0.0.1:7447"]\n[session.zenoh]\n'
         '"adminspace/enabled" = true', "turns on adminspace"),
    ],
)
def test_weakened_sessions_are_refused_then_warned_when_allowed(tmp_path: Path, session: str,
                                                                refusal: str) -> None:
    r = run_gateway(tmp_path, session)
    assert r.returncode == 2
    (line,) = r.stderr.strip().splitlines()
    assert refusal in line
    assert "allow_insecure" in line
    allowed = session.replace("\n", "\nallow_insecure = true\n", 1)
    r = run_gateway(tmp_path, allowed)
    assert r.returncode == 2  # the node's keystore does not exist: it stops there
    warnings = [ln for ln in r.stderr.splitlines() if ln.startswith("skyseal gateway: warning:")]
    assert any(refusal in w for w in warnings), r.stderr
    assert "nokeys" in r.stderr.splitlines()[-1]
