"""DDS stays on the drone: an attacker on its network reaches no participant skyseal starts.

Two network namespaces made by the test, a veth pair between them with both ends
inside them (``ssdrone-<pid>`` 169.254.77.1/24, ``ssatk-<pid>`` 169.254.77.2/24): no
traffic leaves them. In the drone namespace run the real ``skyseal router``,
``skyseal sim`` and ``skyseal gateway`` processes (the gateway a client of the router
on loopback, trust fixed by ``static_trust``), a confined ROS monitor, the ground
station (a SecureNode on the gateway's odometry telemetry, over loopback), and a
plain rclpy participant with ROS defaults (the positive control). In the attacker
namespace a plain rclpy node with ROS defaults and ``ROS_STATIC_PEERS=169.254.77.1``
(its own ``/dev/shm``, as on another machine) publishes setpoints, arm/offboard
commands and fake ``/fmu/out`` odometry at x = 666 and reads
``/fmu/out/vehicle_status_v1``.

The control proves the attack works (it receives the attacker's setpoints and the
attacker reads its status, over the veth); then nothing of the attacker's reached
``/fmu/in`` at the monitor or the vehicle, the attacker read nothing the drone's
skyseal participants wrote, the ground never saw x = 666 in sealed telemetry, and
``ss`` in the drone namespace shows no socket of the sim, gateway or monitor off
loopback and no TCP listener but the router's configured endpoint (the control's
sockets show that the check sees exposure). Needs root (CI is).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from test_gateway_cli import Setup
from test_gateway_cli import setup as fleet  # noqa: F401 - the gateway CLI tests' fleet

pytestmark = pytest.mark.ros

DRONE_IP, ATTACKER_IP = "169.254.77.1", "169.254.77.2"
ROLES = Path(__file__).with_name("dds_roles.py")
ZENOH = "tcp/127.0.0.1:7447"  # the drone's router, on the drone's loopback
DEADLINE_S = 45.0
PY = [sys.executable, "-m", "skyseal"]

GATEWAY_TOML = """\
[node]
keystore = "{keystore}"
name = "uav1"
passphrase_file = "{passphrase}"

[node.options]
metrics_period = 0
static_trust = true  # no key service: the fleet's trust is fixed for the test

[session]
mode = "client"
connect = ["{zenoh}"]

[ros]
domain_id = {domain}
node_name = "skyseal_gateway_dds_test"

[gateway]
metrics_period_s = 0

[[route]]
name = "setpoint"
direction = "inbound"
keyexpr = "fleet/${{name}}/cmd/trajectory_setpoint"
topic = "/fmu/in/trajectory_setpoint"
type = "px4_msgs/msg/TrajectorySetpoint"
senders = ["gcs1"]

[route.safety]
geofence_min = [-10, -10, -20]
geofence_max = [10, 10, 0]
max_speed = 5

[[route]]
name = "odometry"
direction = "outbound"
topic = "/fmu/out/vehicle_odometry"
keyexpr = "fleet/${{name}}/telemetry/vehicle_odometry"
type = "px4_msgs/msg/VehicleOdometry"
qos = "px4_out"
"""


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=30)


@dataclass
class Namespaces:
    drone: str
    attacker: str


@pytest.fixture
def netns() -> Iterator[Namespaces]:
    """Two namespaces joined by a veth whose ends are created inside them; always deleted."""
    pid = os.getpid()
    ns = Namespaces(drone=f"ssdrone-{pid}", attacker=f"ssatk-{pid}")
    made: list[str] = []
    try:
        for name in (ns.drone, ns.attacker):
            _ip("netns", "add", name)
            made.append(name)
        _ip("-n", ns.drone, "link", "add", f"ssd{pid}", "type", "veth", "peer", "name",
            f"ssa{pid}", "netns", ns.attacker)
        for name, dev, addr in ((ns.drone, f"ssd{pid}", DRONE_IP),
                                (ns.attacker, f"ssa{pid}", ATTACKER_IP)):
            _ip("-n", name, "addr", "add", f"{addr}/24", "dev", dev)
            _ip("-n", name, "link", "set", dev, "up")
            _ip("-n", name, "link", "set", "lo", "up")
            # DDS's default discovery multicast goes over the link too, as on a LAN
            _ip("-n", name, "route", "add", "224.0.0.0/4", "dev", dev)
        yield ns
    finally:
        for name in reversed(made):  # the veth goes with its namespaces
            subprocess.run(["ip", "netns", "del", name], check=False,
                           capture_output=True, timeout=30)


def _clean_env(tmp: Path) -> dict[str, str]:
    """This interpreter's environment with ROS's defaults: no skyseal profile, no range."""
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("ROS_", "FASTRTPS_", "FASTDDS_", "SKYSEAL_"))
           and k not in ("SKIP_DEFAULT_XML_FILE", "RMW_IMPLEMENTATION")}
    env.update(PYTHONUNBUFFERED="1", RUST_LOG="error", ROS_LOG_DIR=str(tmp / "ros_log"),
               HOME=str(tmp))
    return env


@dataclass
class _Proc:
    """A process whose stdout and stderr go to ``log`` (no pipe, no reader thread)."""

    name: str
    popen: subprocess.Popen[bytes]
    log: Path

    @classmethod
    def start(cls, name: str, argv: list[str], ready: str, *, log: Path, env: dict[str, str],
              deadline: float) -> _Proc:
        """Start ``argv``; wait until its output has a line matching ``ready``."""
        with log.open("wb") as out:
            proc = cls(name, subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT,
                                              stdin=subprocess.DEVNULL, env=env), log)
        pattern = re.compile(ready, re.MULTILINE)
        while not pattern.search(proc.text()):
            if proc.popen.poll() is not None or time.monotonic() > deadline:
                proc.stop()
                raise AssertionError(f"{name} did not start:\n{proc.text()[-2000:]}")
            time.sleep(0.05)
        return proc

    def text(self) -> str:
        return self.log.read_text(encoding="utf-8", errors="replace")

    def stop(self) -> None:
        """SIGTERM by pid (``ip netns exec`` and ``sh -c exec`` keep it), then SIGKILL."""
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()


class _Counters:
    """The last JSON line a role process printed into its log."""

    def __init__(self, proc: _Proc) -> None:
        self.proc = proc

    def __call__(self) -> dict[str, int]:
        text = self.proc.text()
        for line in reversed(text.splitlines()):
            if line.startswith("{"):
                with contextlib.suppress(ValueError):
                    doc: dict[str, int] = json.loads(line)
                    return doc
        return {}


def _wait(what: str, predicate: Callable[[], bool], deadline: float,
          logs: Callable[[], str]) -> None:
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {DEADLINE_S} s\n{logs()}")
        time.sleep(0.05)


def _sockets(ns: str) -> list[tuple[str, str, int, str]]:
    """``ss`` in namespace ``ns``: (proto, local address, pid, address:port) of every
    bound UDP and listening TCP socket."""
    out = []
    for proto, flags in (("udp", "-H -lunp"), ("tcp", "-H -ltnp")):
        r = subprocess.run(["ip", "netns", "exec", ns, "ss", *flags.split()],
                           check=True, capture_output=True, text=True, timeout=30)
        for line in r.stdout.splitlines():
            local = line.split()[3]
            address = local.rsplit(":", 1)[0]
            out.extend((proto, address, int(pid), local)
                       for pid in re.findall(r"pid=(\d+),", line))
    return out


def _loopback(address: str) -> bool:
    address = address.strip("[]").removeprefix("::ffff:")
    return address.startswith("127.") or address == "::1"


def test_an_attacker_with_static_peers_reaches_no_skyseal_participant(
        netns: Namespaces, fleet: Setup, tmp_path: Path) -> None:  # noqa: F811 - fixture
    keystore, domain = fleet.keystore, fleet.domain  # gcs1 and uav1 certified
    config = tmp_path / "dds-gateway.toml"
    config.write_text(GATEWAY_TOML.format(keystore=keystore, zenoh=ZENOH, domain=domain,
                                          passphrase=tmp_path / "uav1.pass"), encoding="utf-8")
    env = _clean_env(tmp_path)
    attacker_env = {**env, "ROS_STATIC_PEERS": DRONE_IP}
    in_drone = ["ip", "netns", "exec", netns.drone]
    # the attacker's machine has its own /dev/shm (ip netns exec gave it a private mount
    # namespace), so what reaches the control crosses the veth
    in_attacker = ["ip", "netns", "exec", netns.attacker, "sh", "-c",
                   'mount -t tmpfs -o size=64m skyseal-test /dev/shm && exec "$@"', "sh"]
    role = [sys.executable, str(ROLES)]
    logs = tmp_path / "logs"
    logs.mkdir()
    procs: dict[str, _Proc] = {}

    deadline = time.monotonic() + DEADLINE_S

    def start(name: str, argv: list[str], ready: str, penv: dict[str, str]) -> _Proc:
        procs[name] = _Proc.start(name, argv, ready, log=logs / f"{name}.log", env=penv,
                                    deadline=deadline)
        return procs[name]

    def all_logs() -> str:
        return "\n".join(f"--- {n}\n{p.text()[-1500:]}" for n, p in procs.items())

    try:
        # the unconfined control first: it takes the domain's first participant port,
        # which the attacker's static peer tries
        control = _Counters(start("control", [*in_drone, *role, "control", str(domain)],
                                  "^ready", env))
        start("router", [*in_drone, *PY, "router", "--listen", ZENOH], "listening on", env)
        sim = start("sim", [*in_drone, *PY, "sim", "--domain-id", str(domain)], "running", env)
        gateway = start("gateway", [*in_drone, *PY, "gateway", "--config", str(config)],
                        "ready", env)
        monitor_p = start("monitor", [*in_drone, *role, "monitor", str(domain)], "^ready", env)
        monitor = _Counters(monitor_p)
        ground = _Counters(start("ground", [*in_drone, *role, "ground", str(domain), ZENOH,
                                            str(keystore)], "^ready", env))
        attacker = _Counters(start("attacker", [*in_attacker, *role, "attacker", str(domain)],
                                   "^ready", attacker_env))
        # positive control: the attack set-up reaches a participant with ROS defaults
        _wait("the attacker reached the unconfined control",
              lambda: control().get("attacker_setpoints", 0) >= 20
              and attacker().get("status_from_control", 0) >= 5, deadline, all_logs)
        # and the drone's own participants are alive: local DDS and sealed telemetry work
        _wait("the monitor heard the vehicle and the ground got sealed odometry",
              lambda: monitor().get("vehicle_odometry", 0) >= 20
              and ground().get("odometry", 0) >= 20, deadline, all_logs)
        # as long again as the attacker needed to reach the control, for the others
        more = control().get("attacker_setpoints", 0) * 2
        _wait("the control kept receiving the attacker",
              lambda: control().get("attacker_setpoints", 0) >= more, deadline, all_logs)
        sockets = _sockets(netns.drone)
        seen: dict[str, Any] = {"monitor": monitor(), "attacker": attacker(),
                                "ground": ground()}
    finally:
        for p in reversed(list(procs.values())):
            p.stop()
    m, a, g = seen["monitor"], seen["attacker"], seen["ground"]
    # nothing of the attacker's reached /fmu/in (or /fmu/out) on the drone
    for name in ("attacker_setpoints", "attacker_commands", "attacker_offboard",
                 "attacker_odometry"):
        assert m[name] == 0, m
    assert a["status_from_drone"] == 0, a
    assert a["odometry_from_drone"] == 0, a
    assert g["odometry_x666"] == 0, g  # telemetry only from the vehicle
    flown = sim.text()
    assert " armed " not in flown, flown  # the attacker's arm and offboard commands
    assert "OFFBOARD" not in flown, flown
    # nothing skyseal started listens off loopback (its Zenoh endpoints are on loopback
    # too); the control does, which shows the check can see it
    pids = {procs[n].popen.pid: n for n in ("sim", "gateway", "monitor", "router", "ground")}
    exposed = [(pids[pid], proto, local) for proto, addr, pid, local in sockets
               if pid in pids and not _loopback(addr)]
    assert exposed == [], exposed
    assert {pid for _, _, pid, _ in sockets} >= {procs["sim"].popen.pid,
                                                gateway.popen.pid, monitor_p.popen.pid}
    # TCP: the one Zenoh endpoint the configuration names (the router's); DDS has none
    listening = sorted((pids[pid], local) for proto, _, pid, local in sockets
                       if proto == "tcp" and pid in pids)
    assert listening == [("router", ZENOH.removeprefix("tcp/"))], listening
    assert any(pid == procs["control"].popen.pid and not _loopback(addr)
               for _, addr, pid, _ in sockets)
