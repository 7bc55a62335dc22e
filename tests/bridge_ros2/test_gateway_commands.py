"""VehicleCommand routes to a MAVLink sink: one bounded worker per sink, drops counted.

``send_command`` waits for the autopilot's acknowledgement; the gateway hands
commands to one worker thread per sink through a queue of
:data:`~skyseal.bridge_ros2._gateway.COMMAND_QUEUE` commands. A command that
finds it full is dropped and counted ``queue_full``; no thread is started per
command.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from test_gateway_support import (
    COMMAND,
    GRANTS,
    command_cdr,
    connector,
    domain_id,
    keep_sending,
    listener,
    ros_context,
    ros_env,
    wait_for,
)

from skyseal.bridge_ros2 import Decision, Gateway, GatewayConfig, Route, message_type
from skyseal.bridge_ros2._gateway import COMMAND_QUEUE, _Command, _CommandWorker
from skyseal.keyring import Fleet
from skyseal.transport import NodeOptions, SecureNode, SecurePublisher, Session

ARM = 400

CONFIG = f"""
[gateway]
metrics_period_s = 0
alerts = false

[[route]]
name = "cmd"
kind = "mavlink"
direction = "inbound"
keyexpr = "fleet/${{name}}/cmd/vehicle_command"
type = "{COMMAND}"
url = "udpout:127.0.0.1:9"
insecure = true
roles = ["gcs"]
[route.allowed_commands]
gcs = [{ARM}]
"""


@dataclass
class BlockingSink:
    """A MAVLink sink whose acknowledgement waits until the test releases it."""

    release: threading.Event = field(default_factory=threading.Event)
    entered: threading.Event = field(default_factory=threading.Event)
    sent: list[tuple[int, tuple[float, ...]]] = field(default_factory=list)
    fail: bool = False
    closed: bool = False

    def send_setpoint(self, **_: Any) -> bool:
        return True

    def send_command(self, command: int, params: Sequence[float] = ()) -> object:
        self.entered.set()
        assert self.release.wait(30)
        self.sent.append((command, tuple(params)))
        if self.fail:
            raise TimeoutError("no COMMAND_ACK")
        return "ACCEPTED"

    def close(self) -> None:
        self.closed = True
        self.release.set()


def command_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("skyseal-gw-cmd")]


# --- the worker alone -------------------------------------------------------------------


def test_worker_queue_is_bounded_and_drops_are_counted() -> None:
    sink = BlockingSink()
    counted: list[tuple[str, Decision]] = []
    threads = threading.active_count()
    worker = _CommandWorker(sink, name="skyseal-gw-cmd-test",
                            count=lambda r, d: counted.append((r, d)), capacity=3)
    try:
        assert worker.submit(_Command("r", ARM, (1.0,)))
        assert sink.entered.wait(10)  # the first is being sent: it left the queue
        assert [worker.submit(_Command("r", ARM, (float(i),))) for i in range(2, 7)] == [
            True, True, True, False, False]
        assert worker.dropped == 2
        assert threading.active_count() == threads + 1  # one worker, whatever was submitted
        sink.release.set()
        assert wait_for(lambda: len(sink.sent) == 4)
        assert [p[0] for _, p in sink.sent] == [1.0, 2.0, 3.0, 4.0]  # in order
        assert counted == []  # all acknowledged
        sink.fail = True
        assert worker.submit(_Command("r", ARM, (9.0,)))
        assert wait_for(lambda: counted == [("r", Decision.NOT_SENT)])
    finally:
        worker.close(5)
    assert not worker.submit(_Command("r", ARM, ()))  # closed: refused, not queued
    assert threading.active_count() == threads


def test_worker_capacity_must_be_positive() -> None:
    with pytest.raises(ValueError, match="capacity"):
        _CommandWorker(BlockingSink(), name="x", count=lambda r, d: None, capacity=0)


# --- through a gateway ------------------------------------------------------------------


@dataclass
class Rig:
    gateway: Gateway
    sink: BlockingSink
    pub: SecurePublisher


@pytest.fixture
def rig(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Rig]:
    ros_env(monkeypatch, str(tmp_path / "ros_log"))
    fleet = Fleet.create(name="commands-test")
    gcs, uav = fleet.enroll("gcs1", role="gcs"), fleet.enroll("uav1", role="uav")
    fleet.set_policy(GRANTS)
    ctx = ros_context(domain_id())
    sessions: list[Session] = []
    closers: list[Any] = []
    sink = BlockingSink()

    def factory(route: Route) -> BlockingSink:
        assert route.name == "cmd"
        return sink

    try:
        drone, endpoint = listener(sessions)
        ground = connector(sessions, endpoint)
        quiet = NodeOptions(alerts=False, metrics_period=0, static_trust=True)
        node = SecureNode(drone, uav, fleet.trust, fleet.authorizer, policies=fleet.policies,
                          options=quiet)
        closers.append(node.close)
        gcs_node = SecureNode(ground, gcs, fleet.trust, fleet.authorizer,
                              policies=fleet.policies, options=quiet)
        closers.append(gcs_node.close)
        gateway = Gateway(node, GatewayConfig.from_text(CONFIG), context=ctx,
                          sink_factory=factory)
        closers.append(gateway.close)
        pub = gcs_node.publisher("fleet/uav1/cmd/vehicle_command",
                                 content_type=message_type(COMMAND).content_type, block=True)
        closers.append(pub.close)
        yield Rig(gateway=gateway, sink=sink, pub=pub)
    finally:
        sink.release.set()
        for close in reversed(closers):
            close()
        for s in reversed(sessions):
            s.close()
        ctx.try_shutdown()


def test_commands_to_a_busy_sink_queue_then_drop_on_one_thread(rig: Rig) -> None:
    gw, sink = rig.gateway, rig.sink
    # until Zenoh has matched the route, commands are lost: send until the sink has one
    assert keep_sending(lambda: rig.pub.put(command_cdr(ARM, marker=0.0)), sink.entered.is_set)
    for i in range(1, COMMAND_QUEUE + 6):  # with the sink busy: more than the queue holds
        rig.pub.put(command_cdr(ARM, marker=float(i)))
    assert wait_for(lambda: gw.count("cmd", "queue_full") >= 5)
    assert gw.count("cmd", "accepted") == 1 + COMMAND_QUEUE  # one in flight, a queue full
    assert gw.snapshot()["totals"]["queue_full"] == gw.count("cmd", "queue_full")
    assert len(command_threads()) == 1  # not one per command
    sink.release.set()
    assert wait_for(lambda: len(sink.sent) == 1 + COMMAND_QUEUE)
    markers = [params[0] for _, params in sink.sent]
    assert markers == sorted(markers)  # in arrival order
    assert gw.count("cmd", "not_sent") == 0


def test_decision_values_are_the_counter_names() -> None:
    old = {"ACCEPTED": "accepted", "CLAMPED": "clamped", "RATE_LIMITED": "rate_limited",
           "WRONG_SENDER": "wrong_sender", "REJECTED_MALFORMED": "rejected_malformed",
           "REJECTED_STALE": "rejected_stale", "REJECTED_GEOFENCE": "rejected_geofence",
           "REJECTED_SPEED": "rejected_speed", "REJECTED_ACCELERATION": "rejected_acceleration",
           "REJECTED_IMPLIED_SPEED": "rejected_implied_speed",
           "REJECTED_RANGE": "rejected_range", "REJECTED_COMMAND": "rejected_command",
           "REJECTED_TARGET": "rejected_target", "REJECTED_FORCED": "rejected_forced",
           "ERROR": "error", "NOT_SENT": "not_sent", "SENT": "sent",
           "NO_RECIPIENTS": "no_recipients", "HELD": "held", "NOT_MATCHED": "not_matched"}
    for name, value in old.items():
        d = Decision[name]
        assert d == value
        assert str(d) == value
        assert f"{d}" == value
        assert hash(d) == hash(value)
    assert Decision.REJECTED_FORCED == "rejected_forced"
    assert Decision("rejected_forced") is Decision.REJECTED_FORCED
    assert {d.name for d in Decision} - set(old) == {"QUEUE_FULL"}  # the one new counter
    assert Decision.QUEUE_FULL == "queue_full"
    assert {d for d in Decision if d.rejected} == {Decision[n] for n in old
                                                   if n.startswith("REJECTED_")}
