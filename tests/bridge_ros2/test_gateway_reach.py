"""The gateway says at start-up, one line each, what reaches no one under its policy.

A ``skyseal gateway`` process on a keystore whose policy grants commands only
(what the README's walk-through used to sign) prints one warning line per
output before its ready line; with examples/grants.toml it prints none. The
gateway object keeps the same lines in ``Gateway.unreached``.
"""

from __future__ import annotations

import logging
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from test_gateway_cli import PASSPHRASE, gateway_env, ready_line
from test_gateway_support import ODOMETRY, SETPOINT, domain_id, ros_context, ros_env

from skyseal.bridge_ros2 import Gateway, GatewayConfig
from skyseal.keyring import Fleet
from skyseal.lab import free_port, keystore_fleet, on_free_port
from skyseal.transport import NodeOptions, SecureNode, Session, SessionConfig

pytestmark = pytest.mark.ros

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
COMMANDS_ONLY = """
[[grant]]
role = "gcs"
publish = ["fleet/*/cmd/**"]

[[grant]]
role = "uav"
subscribe = ["fleet/${name}/cmd/**"]
"""

ROUTES = f"""
[gateway]
metrics_period_s = 5

[[route]]
name = "setpoint"
direction = "inbound"
keyexpr = "fleet/${{name}}/cmd/trajectory_setpoint"
topic = "/fmu/in/trajectory_setpoint"
type = "{SETPOINT}"
roles = ["gcs"]
[route.safety]
geofence_min = [-10, -10, -20]
geofence_max = [10, 10, 0]
max_speed = 5

[[route]]
name = "odometry"
direction = "outbound"
topic = "/fmu/out/vehicle_odometry"
keyexpr = "fleet/${{name}}/telemetry/vehicle_odometry"
type = "{ODOMETRY}"
"""


def run(tmp_path: Path, grants: str) -> tuple[str, str]:
    """Start a gateway on a fresh keystore with ``grants``; its ready line and its stderr."""
    keystore_fleet(tmp_path / "fleet", (("gcs1", "gcs"), ("uav1", "uav")), grants=grants,
                   passphrases={"uav1": PASSPHRASE})
    secret = tmp_path / "uav1.pass"
    secret.write_bytes(PASSPHRASE + b"\n")
    secret.chmod(0o600)
    config = tmp_path / "gateway.toml"
    config.write_text(f"""\
[node]
keystore = "fleet"
name = "uav1"
passphrase_file = "uav1.pass"

[node.options]
static_trust = true  # no key service here: the keystore's policy is the current one

[session]
mode = "peer"
listen = ["tcp/127.0.0.1:{free_port()}"]

[ros]
domain_id = {domain_id()}
{ROUTES}""", encoding="utf-8")
    proc = subprocess.Popen([sys.executable, "-m", "skyseal.cli._gateway", "--config",
                             str(config)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=gateway_env(), cwd=tmp_path)
    try:
        ready = ready_line(proc)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    return ready, err


def reach_warnings(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines()
            if ln.startswith("skyseal gateway: warning: ") and "no TLS" not in ln]


def test_commands_only_grants_warn_per_output_before_the_ready_line(tmp_path: Path) -> None:
    ready, err = run(tmp_path, COMMANDS_ONLY)
    assert ready == "skyseal gateway: uav1 ready, 2 routes"
    lines = reach_warnings(err)
    labels = [ln.removeprefix("skyseal gateway: warning: ").split(" (", 1)[0] for ln in lines]
    assert labels == ["route 'odometry'", "gateway alerts", "gateway metrics", "node alerts",
                      "node metrics"], err
    assert "(fleet/uav1/telemetry/vehicle_odometry)" in lines[0]
    assert "no role or node may subscribe to it" in lines[0]
    assert "uav1 (role uav) may not publish on it" in lines[0]
    assert "Traceback" not in err


def test_the_example_grants_leave_nothing_to_warn_about(tmp_path: Path) -> None:
    ready, err = run(tmp_path, (EXAMPLES / "grants.toml").read_text(encoding="utf-8"))
    assert ready == "skyseal gateway: uav1 ready, 2 routes"
    assert reach_warnings(err) == [], err


def test_the_gateway_object_keeps_the_lines_and_logs_them(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    ros_env(monkeypatch, str(tmp_path / "ros_log"))
    fleet = Fleet.create(name="reach-object")
    uav = fleet.enroll("uav1", role="uav")
    fleet.enroll("gcs1", role="gcs")
    fleet.set_policy(COMMANDS_ONLY)
    config = GatewayConfig.from_text(f"[ros]\ndomain_id = 1\n{ROUTES}", source="t.toml",
                                     base=tmp_path)
    ctx = ros_context(domain_id())
    session, _ = on_free_port(lambda e: Session(SessionConfig(
        mode="peer", listen=(e,), zenoh={"scouting/delay": 0})))
    try:
        with SecureNode(session, uav, fleet.trust, fleet.authorizer, policies=fleet.policies,
                        options=NodeOptions(static_trust=True, alerts=False,
                                            metrics_period=0)) as node:
            with caplog.at_level(logging.WARNING, logger="skyseal.bridge_ros2"), \
                    Gateway(node, config, context=ctx) as quiet:
                assert quiet.unreached == ()  # a static node and no stores given: no check
            assert not [r for r in caplog.records if "may not" in r.getMessage()]
            with caplog.at_level(logging.WARNING, logger="skyseal.bridge_ros2"), \
                    Gateway(node, config, context=ctx, trust=fleet.trust,
                            policies=fleet.policies) as gateway:
                lines = gateway.unreached
            logged = [r.getMessage() for r in caplog.records
                      if r.name == "skyseal.bridge_ros2" and r.levelno == logging.WARNING]
            assert [ln.split(" (", 1)[0] for ln in lines] == [
                "route 'odometry'", "gateway alerts", "gateway metrics"]  # node's own: off
            assert logged == [f"skyseal gateway: warning: {ln}" for ln in lines]
            fleet.set_policy((EXAMPLES / "grants.toml").read_text(encoding="utf-8"))
            with Gateway(node, config, context=ctx, trust=fleet.trust,
                         policies=fleet.policies) as gateway:
                assert gateway.unreached == ()
    finally:
        session.close()
        ctx.try_shutdown()
