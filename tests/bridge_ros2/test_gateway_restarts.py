"""Restarts with real processes: ``skyseal router``, ``skyseal gateway``, ``skyseal sim``.

The drone's router listens on loopback; the gateway is its client (as in
examples/gateway.toml), the simulated PX4 reads ``/fmu/in`` on the test's own
DDS domain, and the test process is the ground station (a SecureNode client of
the router, a 50 Hz setpoint stream whose yaw numbers each setpoint, in
thousandths of a radian) and a
ROS recorder with PX4's reader QoS.

- Gateway ``kill -9`` and restart while the stream goes on: every setpoint the
  new gateway counts ``accepted`` reaches the recorder (it holds what arrives
  before the sim's and the recorder's readers have matched it: ``held``,
  ``match_readers = 2``), and 200 envelopes captured before the restart,
  replayed after it, are not forwarded (the new node's replay windows are
  empty, but the envelopes predate its start: ``stale``).
- Router ``kill -9`` and restart: delivery resumes, every process survives, and
  the vehicle stays armed in OFFBOARD: the gap in the gateway's
  ``OffboardControlMode`` stream, taken from the messages' own timestamps, is
  well under PX4's COM_OF_LOSS_T (1 s): below 0.75 s, which the sim is run
  with. The replacement router process is started ahead and waits, imports
  done, until the old one is killed (a router supervisor's restart; ``skyseal
  router`` itself needs 2-3 s to start on this machine, longer than
  COM_OF_LOSS_T whatever the reconnect period): what is under test is how fast
  the gateway and the ground station reconnect (``SessionConfig``'s
  ``connect/retry`` default, docs/gateway.md §10).
"""

from __future__ import annotations

import contextlib
import itertools
import re
import signal
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from test_dds_confinement import _Proc
from test_gateway_cli import Setup, gateway_env
from test_gateway_cli import setup as fleet  # noqa: F401 - the gateway CLI tests' fleet
from test_gateway_support import (
    COMMAND,
    OFFBOARD,
    SETPOINT,
    Px4Side,
    command_cdr,
    ros_context,
    setpoint_cdr,
    wait_for,
)

from skyseal.bridge_ros2 import message_type
from skyseal.keyring import Keystore
from skyseal.transport import NodeOptions, SecureNode, SecurePublisher, Session, SessionConfig

pytestmark = pytest.mark.ros

PY = [sys.executable, "-m", "skyseal"]
SP_KEY = "fleet/uav1/cmd/trajectory_setpoint"
CMD_KEY = "fleet/uav1/cmd/vehicle_command"
SP_TOPIC = "/fmu/in/trajectory_setpoint"
HB_TOPIC = "/fmu/in/offboard_control_mode"
COM_OF_LOSS_T = "0.75"
"""The sim's offboard-loss timeout: a quarter below PX4's default 1 s, the margin a radio
link's own delays need ("well under COM_OF_LOSS_T"); Zenoh's default reconnect period
alone makes the gap 0.96-1.0 s here."""
COM_OF_LOSS_T_US = 750_000
DEADLINE_S = 60.0

GATEWAY_TOML = """\
[node]
keystore = "{keystore}"
name = "uav1"
passphrase_file = "{passphrase}"

[node.options]
metrics_period = 0
static_trust = true  # no key service in these tests

[session]
mode = "client"
connect = ["{router}"]

[ros]
domain_id = {domain}
node_name = "skyseal_gateway_restart_test"

[gateway]
metrics_period_s = 0
alerts = false

[[route]]
name = "setpoint"
direction = "inbound"
keyexpr = "fleet/${{name}}/cmd/trajectory_setpoint"
topic = "/fmu/in/trajectory_setpoint"
type = "px4_msgs/msg/TrajectorySetpoint"
senders = ["gcs1"]
match_readers = 2  # the sim and the test's recorder: each must get every setpoint

[route.safety]
geofence_min = [-10, -10, -20]
geofence_max = [10, 10, 0]
max_speed = 5

[[route]]
name = "command"
direction = "inbound"
keyexpr = "fleet/${{name}}/cmd/vehicle_command"
topic = "/fmu/in/vehicle_command"
type = "px4_msgs/msg/VehicleCommand"
roles = ["gcs"]

[route.allowed_commands]
gcs = ["COMPONENT_ARM_DISARM", "DO_SET_MODE"]
"""

WARM_ROUTER = """\
import signal, sys
import skyseal.cli._router, skyseal.transport, zenoh  # everything the router command loads
from skyseal.cli import main
signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGUSR1})
print("warm", flush=True)
signal.sigwait({signal.SIGUSR1})
raise SystemExit(main(["router", "--listen", sys.argv[1]]))
"""
"""A router process with its imports done, that binds when told (SIGUSR1)."""


def wait_line(proc: _Proc, ready: str) -> None:
    """Until ``proc``'s log has a line matching ``ready`` (it must stay alive)."""
    pattern = re.compile(ready, re.MULTILINE)
    assert wait_for(lambda: pattern.search(proc.text()) is not None
                    or proc.popen.poll() is not None, timeout=DEADLINE_S)
    assert pattern.search(proc.text()), proc.text()[-2000:]


@dataclass
class Ground:
    """gcs1 over the router: numbered setpoints at 50 Hz on a thread, commands on demand."""

    node: SecureNode
    sp: SecurePublisher
    cmd: SecurePublisher
    sent: list[tuple[int, float]] = field(default_factory=list)  # (number, monotonic time)
    stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="ground-stream", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        start = time.monotonic()
        i = 0
        while not self.stop.is_set():
            with contextlib.suppress(Exception):  # the router is away: a drop, as on a radio
                self.sp.put(setpoint_cdr(position=[1.0, -1.0, -2.0], yaw=i / 1000))
            self.sent.append((i, time.monotonic()))
            i += 1
            self.stop.wait(max(0.0, start + i / 50 - time.monotonic()))

    def numbers_after(self, t: float) -> set[int]:
        return {i for i, at in list(self.sent) if at > t}

    def close(self) -> None:
        self.stop.set()
        if self._thread is not None:
            self._thread.join(5.0)


@dataclass
class Drone:
    """The processes, the recorder and the ground station of one test."""

    setup: Setup
    tmp: Path
    router_ep: str
    procs: dict[str, _Proc] = field(default_factory=dict)
    recorder: Px4Side | None = None
    ground: Ground | None = None
    stack: contextlib.ExitStack = field(default_factory=contextlib.ExitStack)

    def start(self, name: str, argv: list[str], ready: str) -> _Proc:
        log = self.tmp / f"{name}.log"
        proc = _Proc.start(name, argv, ready, log=log, env=gateway_env(),
                           deadline=time.monotonic() + DEADLINE_S)
        self.procs[name] = proc
        return proc

    def gateway(self, name: str = "gateway") -> _Proc:
        return self.start(name, [*PY, "gateway", "--config", str(self.tmp / "gateway.toml")],
                          "ready, 2 routes")

    def logs(self) -> str:
        return "\n".join(f"--- {n}\n{p.text()[-1500:]}" for n, p in self.procs.items())

    def heartbeat_stamps(self) -> list[int]:
        assert self.recorder is not None
        return sorted(int(m.timestamp) for _, m in self.recorder.messages(HB_TOPIC))

    def setpoints_after(self, t: float) -> list[int]:
        assert self.recorder is not None
        return [round(m.yaw * 1000) for at, m in self.recorder.messages(SP_TOPIC) if at > t]


def stopped_totals(stderr: str) -> dict[str, int]:
    """The decision totals of ``skyseal gateway: stopped (accepted 12, held 3, ...)``."""
    m = re.search(r"skyseal gateway: stopped \(([^)]*)\)", stderr)
    assert m is not None, stderr[-2000:]
    if m.group(1) == "nothing":
        return {}
    return {k: int(v) for k, v in (p.rsplit(" ", 1) for p in m.group(1).split(", "))}


@pytest.fixture
def drone(fleet: Setup, tmp_path: Path) -> Iterator[Drone]:  # noqa: F811 - the fixture
    router_ep = f"tcp/127.0.0.1:{fleet.port}"
    (tmp_path / "gateway.toml").write_text(GATEWAY_TOML.format(
        keystore=fleet.keystore, passphrase=tmp_path / "uav1.pass", router=router_ep,
        domain=fleet.domain), encoding="utf-8")
    d = Drone(fleet, tmp_path, router_ep)
    try:
        d.start("router", [*PY, "router", "--listen", router_ep], "listening on")
        d.start("sim", [*PY, "sim", "--domain-id", str(fleet.domain),
                        "--offboard-loss-timeout", COM_OF_LOSS_T], "running")
        d.gateway()
        ctx = ros_context(fleet.domain)
        d.stack.callback(ctx.try_shutdown)
        rec = Px4Side(ctx)
        d.stack.callback(rec.close)
        rec.listen(SP_TOPIC, SETPOINT)
        rec.listen(HB_TOPIC, OFFBOARD)
        rec.start()
        d.recorder = rec
        ks = Keystore(fleet.keystore)
        session = d.stack.enter_context(Session(SessionConfig(
            mode="client", connect=(router_ep,))))
        node = d.stack.enter_context(SecureNode(
            session, ks.load_node("gcs1"), ks.trust(), ks.authorizer(), policies=ks.policies(),
            options=NodeOptions(alerts=False, metrics_period=0, static_trust=True)))
        ground = Ground(node, node.publisher(SP_KEY,
                                             content_type=message_type(SETPOINT).content_type),
                        node.publisher(CMD_KEY, content_type=message_type(COMMAND).content_type,
                                       block=True))
        d.stack.callback(ground.close)
        ground.start()
        d.ground = ground
        assert wait_for(lambda: d.setpoints_after(0.0), timeout=DEADLINE_S), d.logs()
        yield d
    finally:
        d.stack.close()
        for p in reversed(list(d.procs.values())):
            p.stop()


def test_gateway_kill_9_and_restart_loses_nothing_it_accepted(drone: Drone) -> None:
    assert drone.ground is not None
    captured: list[bytes] = []
    tap = drone.stack.enter_context(Session(SessionConfig(mode="client",
                                                          connect=(drone.router_ep,))))
    tap.subscribe(SP_KEY, lambda _k, data: captured.append(data))
    assert wait_for(lambda: len(captured) >= 200), "no envelopes captured"
    old = drone.procs["gateway"]
    old.popen.send_signal(signal.SIGKILL)
    old.popen.wait(timeout=30)
    killed = time.monotonic()
    replays = list(captured[:200])  # sealed for uav1, accepted by the old gateway
    new = drone.gateway("gateway2")
    ready = time.monotonic()
    # the stream goes on through the restart; then the pre-restart captures, replayed
    assert wait_for(lambda: len(drone.setpoints_after(ready)) >= 100, timeout=DEADLINE_S), \
        drone.logs()
    raw = tap.publisher(SP_KEY)
    for data in replays:
        raw.put(data)
        time.sleep(0.002)
    time.sleep(1.0)
    drone.ground.close()
    time.sleep(0.5)  # the last setpoints reach the recorder
    new.popen.send_signal(signal.SIGTERM)
    new.popen.wait(timeout=30)
    totals = stopped_totals(new.text())
    after = drone.setpoints_after(killed)
    before = {i for i, at in drone.ground.sent if at < killed}  # every replay is one of these
    assert totals.get("held", 0) > 0, totals  # it waited for PX4's reader to match it
    # none lost to DDS discovery: /fmu/in is best effort, so allow the one sample a
    # loaded 2-core machine can lose anywhere in the stream (a lost discovery burst is
    # tens to a hundred, the failure this guards against)
    assert 0 <= totals["accepted"] - len(after) <= 1, (totals, len(after))
    assert len(set(after)) == len(after)
    assert not set(after) & before, "a pre-restart setpoint (a replay) was forwarded"


def test_router_kill_9_and_restart_keeps_the_vehicle_in_offboard(drone: Drone) -> None:
    assert drone.ground is not None
    ground = drone.ground
    sim = drone.procs["sim"]

    def state_lines() -> list[str]:
        return [ln for ln in sim.text().splitlines() if ln.startswith("skyseal sim: t=")]

    def flying() -> bool:
        lines = state_lines()
        return bool(lines) and " armed OFFBOARD " in lines[-1]

    # offboard, then arm (PX4 wants the heartbeat first), re-sent each second until done
    end = time.monotonic() + DEADLINE_S
    while not flying() and time.monotonic() < end:
        for command, p1, p2 in ((176, 1.0, 6.0), (400, 1.0, 0.0)):
            ground.cmd.put(command_cdr(command, marker=p1, param2=p2))
        wait_for(flying, timeout=1.0)
    assert flying(), drone.logs()
    flying_lines = len(state_lines())
    time.sleep(1.0)
    warm = drone.start("router2", [sys.executable, "-c", WARM_ROUTER, drone.router_ep],
                       "^warm")
    old = drone.procs["router"]
    old.popen.send_signal(signal.SIGKILL)
    old.popen.wait(timeout=30)
    killed_us = time.time_ns() // 1000
    warm.popen.send_signal(signal.SIGUSR1)  # the supervisor starts the replacement
    wait_line(warm, "listening on")
    # delivery resumes: setpoints put after the restart reach PX4's topic
    restarted = time.monotonic()
    assert wait_for(lambda: set(drone.setpoints_after(restarted))
                    & ground.numbers_after(restarted), timeout=DEADLINE_S), drone.logs()
    time.sleep(2.0)
    alive = {n: p.popen.poll() is None for n, p in drone.procs.items() if n != "router"}
    ground.close()
    # the heartbeats from 1 s before the kill on, by their own timestamps (the gateway's
    # ROS clock, µs): the outage is the largest gap between two of them
    window = [t for t in drone.heartbeat_stamps() if t >= killed_us - 1_000_000]
    gaps = [b - a for a, b in itertools.pairwise(window)]
    assert window, "no heartbeat around the restart"
    assert window[-1] > killed_us, "no heartbeat after the restart"
    assert alive == {"sim": True, "gateway": True, "router2": True}, drone.logs()
    assert not any("FAILSAFE" in ln for ln in state_lines()), state_lines()
    assert state_lines()[flying_lines - 1:] == state_lines()[-1:]  # no change of state since
    assert flying()
    assert max(gaps) < COM_OF_LOSS_T_US, max(gaps)
