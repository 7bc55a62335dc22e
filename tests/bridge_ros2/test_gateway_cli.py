"""``skyseal gateway --config FILE`` as a process: keystore, Zenoh, ROS 2, signals.

Run as ``python -m skyseal.cli._gateway`` (the ``skyseal`` parser gets the same
``register``). The process is started without ``ROS_AUTOMATIC_DISCOVERY_RANGE``
in its environment: it confines DDS itself (the skyseal Fast DDS profile).
"""

from __future__ import annotations

import os
import selectors
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from test_gateway_support import (
    GRANTS,
    OFFBOARD,
    SETPOINT,
    Px4Side,
    connector,
    domain_id,
    keep_sending,
    ros_context,
    ros_env,
    setpoint_cdr,
    wait_for,
)

from skyseal.bridge_ros2 import confine_discovery, message_type
from skyseal.keyring import Keystore
from skyseal.lab import free_port, keystore_fleet
from skyseal.transport import NodeOptions, SecureNode, Session

pytestmark = pytest.mark.ros

PASSPHRASE = b"correct horse battery staple"
READY_S = 60.0


@dataclass
class Setup:
    keystore: Path
    config: Path
    port: int
    domain: int


def write_config(path: Path, *, keystore: Path, port: int, domain: int, extra: str = "") -> None:
    path.write_text(f"""\
[node]
keystore = "{keystore}"
name = "uav1"
passphrase_file = "uav1.pass"

[node.options]
metrics_period = 0
static_trust = true  # no key service in these tests

[session]
mode = "peer"
listen = ["tcp/127.0.0.1:{port}"]

[ros]
domain_id = {domain}
node_name = "skyseal_gateway_cli_test"

[gateway]
metrics_period_s = 0
{extra}
[[route]]
name = "setpoint"
direction = "inbound"
keyexpr = "fleet/${{name}}/cmd/trajectory_setpoint"
topic = "/fmu/in/trajectory_setpoint"
type = "{SETPOINT}"
senders = ["gcs1"]

[route.safety]
geofence_min = [-10, -10, -20]
geofence_max = [10, 10, 0]
max_speed = 5
""", encoding="utf-8")


@pytest.fixture
def setup(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Setup:
    ros_env(monkeypatch, str(tmp_path / "ros_log"))
    keystore_fleet(tmp_path / "fleet", (("gcs1", "gcs"), ("uav1", "uav")), grants=GRANTS,
                   passphrases={"uav1": PASSPHRASE})
    secret = tmp_path / "uav1.pass"
    secret.write_bytes(PASSPHRASE + b"\n")
    secret.chmod(0o600)
    s = Setup(keystore=tmp_path / "fleet", config=tmp_path / "gateway.toml", port=free_port(),
              domain=domain_id())
    write_config(s.config, keystore=s.keystore, port=s.port, domain=s.domain)
    return s


def gateway_env() -> dict[str, str]:
    env = dict(os.environ)
    for name in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "SKYSEAL_PASSPHRASE", "SKYSEAL_KEYSTORE"):
        env.pop(name, None)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def run_gateway(config: Path) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "skyseal.cli._gateway", "--config",
                             str(config)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=gateway_env(), cwd=config.parent)


def ready_line(proc: subprocess.Popen[str], timeout: float = READY_S) -> str:
    """The first stdout line, within ``timeout``; the process's stderr if it died."""
    assert proc.stdout is not None
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        if not sel.select(timeout):
            proc.kill()
            raise AssertionError(f"no ready line in {timeout} s: {proc.communicate()[1]}")
    line = proc.stdout.readline()
    if not line:
        raise AssertionError(f"gateway exited ({proc.wait()}): {proc.communicate()[1]}")
    return line.rstrip("\n")


@pytest.fixture
def gateway(setup: Setup) -> Iterator[subprocess.Popen[str]]:
    proc = run_gateway(setup.config)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def test_gateway_process_forwards_and_stops_on_sigterm(setup: Setup,
                                                       gateway: subprocess.Popen[str]) -> None:
    assert ready_line(gateway) == "skyseal gateway: uav1 ready, 1 routes"
    ks = Keystore(setup.keystore)
    px4_ctx = ros_context(setup.domain)
    sessions: list[Session] = []
    px4 = Px4Side(px4_ctx)
    try:
        px4.listen("/fmu/in/trajectory_setpoint", SETPOINT)
        px4.listen("/fmu/in/offboard_control_mode", OFFBOARD)
        px4.start()
        ground = connector(sessions, f"tcp/127.0.0.1:{setup.port}")
        with SecureNode(ground, ks.load_node("gcs1"), ks.trust(), ks.authorizer(),
                        policies=ks.policies(),
                        options=NodeOptions(alerts=False, metrics_period=0,
                                            static_trust=True)) as gcs:
            pub = gcs.publisher("fleet/uav1/cmd/trajectory_setpoint",
                                content_type=message_type(SETPOINT).content_type, block=True)
            sent = setpoint_cdr(position=[1.0, -1.0, -2.0], yaw=0.625)
            assert keep_sending(lambda: pub.put(sent),
                                lambda: px4.with_yaw("/fmu/in/trajectory_setpoint", 0.625))
            assert wait_for(lambda: px4.messages("/fmu/in/offboard_control_mode"))
            got = px4.with_yaw("/fmu/in/trajectory_setpoint", 0.625)[0]
            assert list(got.position) == [1.0, -1.0, -2.0]
            stopped = time.monotonic()
            gateway.send_signal(signal.SIGTERM)
            out, err = gateway.communicate(timeout=30)
            took = time.monotonic() - stopped
    finally:
        px4.close()
        for s in sessions:
            s.close()
        px4_ctx.try_shutdown()
    assert gateway.returncode == 0, err
    assert took < 10
    assert out == ""
    assert "skyseal gateway: stopped (accepted " in err
    assert "Traceback" not in err


def test_sigint_is_a_clean_stop(setup: Setup, gateway: subprocess.Popen[str]) -> None:
    assert ready_line(gateway).endswith("ready, 1 routes")
    gateway.send_signal(signal.SIGINT)
    _, err = gateway.communicate(timeout=30)
    assert gateway.returncode == 0, err
    assert "skyseal gateway: stopped (nothing)" in err


def test_config_error_is_one_line_with_the_line_number(setup: Setup) -> None:
    text = setup.config.read_text(encoding="utf-8").replace("max_speed = 5",
                                                            "max_speed = 5\nmax_sped = 3")
    setup.config.write_text(text, encoding="utf-8")
    line = text.splitlines().index("max_sped = 3") + 1
    r = subprocess.run([sys.executable, "-m", "skyseal.cli._gateway", "--config",
                        str(setup.config)], capture_output=True, text=True, env=gateway_env(),
                       timeout=120, check=False)
    assert r.returncode == 2
    assert r.stderr.startswith(f"skyseal: {setup.config}:{line}: unknown key 'max_sped' in "
                               "route #1 safety")
    assert len(r.stderr.strip().splitlines()) == 1
    assert r.stdout == ""


def test_unsafe_passphrase_file_is_refused(setup: Setup) -> None:
    (setup.config.parent / "uav1.pass").chmod(0o644)
    r = subprocess.run([sys.executable, "-m", "skyseal.cli._gateway", "--config",
                        str(setup.config)], capture_output=True, text=True, env=gateway_env(),
                       timeout=120, check=False)
    assert r.returncode == 2
    # one error line (after the warning line a plain tcp/127.0.0.1 session prints)
    errors = [ln for ln in r.stderr.strip().splitlines()
              if not ln.startswith("skyseal gateway: warning:")]
    assert len(errors) == 1
    secret = setup.config.parent / "uav1.pass"
    # the message every command gives for a passphrase file (skyseal.keyring._files)
    assert errors[0] == (f"skyseal: {secret} is accessible by group or others (mode 0644); "
                         f"fix it with: chmod 600 {secret}")


def test_unsafe_route_file_is_refused(setup: Setup) -> None:
    """The route file is a public file: not writable by group or others, not a symlink."""
    setup.config.chmod(0o664)
    r = subprocess.run([sys.executable, "-m", "skyseal.cli._gateway", "--config",
                        str(setup.config)], capture_output=True, text=True, env=gateway_env(),
                       timeout=120, check=False)
    assert r.returncode == 2
    assert r.stderr == (f"skyseal: {setup.config} is writable by group or others (mode 0664); "
                        f"fix it with: chmod 644 {setup.config}\n")
    setup.config.chmod(0o644)
    linked = setup.config.with_name("linked.toml")
    linked.symlink_to(setup.config)
    r = subprocess.run([sys.executable, "-m", "skyseal.cli._gateway", "--config",
                        str(linked)], capture_output=True, text=True, env=gateway_env(),
                       timeout=120, check=False)
    assert r.returncode == 2
    assert r.stderr == (f"skyseal: {linked} is a symbolic link; a gateway configuration must "
                        "be a regular file\n")


def test_without_a_key_service_the_gateway_refuses_to_start(setup: Setup) -> None:
    """The fixture's config opts out (static_trust); without that, nobody answers: refused."""
    opt_out = "static_trust = true  # no key service in these tests\n"
    text = setup.config.read_text(encoding="utf-8")
    assert opt_out in text
    setup.config.write_text(text.replace(opt_out, "trust_wait_seconds = 0.5\n"), encoding="utf-8")
    r = subprocess.run([sys.executable, "-m", "skyseal.cli._gateway", "--config",
                        str(setup.config)], capture_output=True, text=True, env=gateway_env(),
                       cwd=setup.config.parent, timeout=120, check=False)
    assert r.returncode == 2
    assert r.stdout == ""  # no ready line
    errors = [line for line in r.stderr.splitlines() if line.startswith("skyseal: ")]
    assert errors == ["skyseal: node 'uav1' has no trust source: no key service answered "
                      "within 0.5 s (start one: skyseal keyservice), or set "
                      "NodeOptions(static_trust=True) to run without revocation updates"]


def test_confine_discovery() -> None:
    """The skyseal Fast DDS profile named; nothing left that adds peers off the host."""
    env = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET", "ROS_STATIC_PEERS": "10.0.0.9",
           "ROS_LOCALHOST_ONLY": "0", "ROS_DISCOVERY_SERVER": "10.0.0.9:11811", "OTHER": "x"}
    confine_discovery(env)
    profile = env.pop("FASTRTPS_DEFAULT_PROFILES_FILE")
    assert env.pop("FASTDDS_DEFAULT_PROFILES_FILE") == profile
    assert "<address>127.0.0.1</address>" in Path(profile).read_text(encoding="utf-8")
    assert env == {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SYSTEM_DEFAULT", "SKIP_DEFAULT_XML_FILE": "1",
                   "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp", "OTHER": "x"}
