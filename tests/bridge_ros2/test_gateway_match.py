"""A gateway whose PX4 reader is not there yet: nothing it counts ``accepted`` is lost.

The gateway (its own rclpy context) starts before the PX4 stand-in exists, as
after a restart of either. Setpoints that arrive meanwhile are held
(``held``), those that waited longer than ``match_hold_ms`` are dropped
(``not_matched``), and once the stand-in's reader has matched and settled
the rest go out in order: every setpoint counted ``accepted`` reaches it.
The control runs the same sequence with the wait turned off: setpoints are
counted ``accepted`` and never arrive.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from test_gateway_support import (
    GRANTS,
    SETPOINT,
    Px4Side,
    connector,
    domain_id,
    listener,
    ros_context,
    ros_env,
    setpoint_cdr,
    wait_for,
)

from skyseal.bridge_ros2 import Gateway, GatewayConfig, message_type
from skyseal.keyring import Fleet
from skyseal.transport import NodeOptions, SecureNode, SecurePublisher, Session

pytestmark = pytest.mark.ros

SP_KEY = "fleet/uav1/cmd/trajectory_setpoint"
SP_TOPIC = "/fmu/in/trajectory_setpoint"
HB_TOPIC = "/fmu/in/offboard_control_mode"


def config(match: str) -> str:
    return f"""
[ros]
domain_id = 1

[gateway]
metrics_period_s = 0
alerts = false

[[route]]
name = "setpoint"
direction = "inbound"
keyexpr = "fleet/${{name}}/cmd/trajectory_setpoint"
topic = "{SP_TOPIC}"
type = "{SETPOINT}"
senders = ["gcs1"]
{match}
[route.safety]
geofence_min = [-10, -10, -20]
geofence_max = [10, 10, 0]
max_speed = 5.0
"""


@dataclass
class Stream:
    """gcs1 putting numbered setpoints (yaw = its number / 1000, a valid yaw) at 50 Hz on
    a thread."""

    pub: SecurePublisher
    sent: int = 0
    stop: threading.Event = field(default_factory=threading.Event)

    def run(self) -> None:
        start = time.monotonic()
        while not self.stop.is_set():
            self.pub.put(setpoint_cdr(position=[1.0, -1.0, -2.0], yaw=self.sent / 1000))
            self.sent += 1
            self.stop.wait(max(0.0, start + self.sent / 50 - time.monotonic()))


@dataclass
class Run:
    counts: dict[str, int]  # the route's decisions, and "verified": what the node delivered
    received: list[int]
    heartbeats: int


@contextlib.contextmanager
def _gateway(tmp: Path, match: str) -> Iterator[tuple[Gateway, SecureNode, int]]:
    fleet = Fleet.create(name="match-test")
    ids = {n: fleet.enroll(n, role=r) for n, r in (("gcs1", "gcs"), ("uav1", "uav"))}
    fleet.set_policy(GRANTS)
    sessions: list[Session] = []
    domain = domain_id()
    gw_ctx = ros_context(domain)
    quiet = NodeOptions(alerts=False, metrics_period=0, static_trust=True)
    with contextlib.ExitStack() as stack:
        stack.callback(gw_ctx.try_shutdown)
        stack.callback(lambda: [s.close() for s in reversed(sessions)])
        drone, endpoint = listener(sessions)
        ground = connector(sessions, endpoint)
        uav = stack.enter_context(SecureNode(drone, ids["uav1"], fleet.trust, fleet.authorizer,
                                             policies=fleet.policies, options=quiet))
        gcs = stack.enter_context(SecureNode(ground, ids["gcs1"], fleet.trust,
                                             fleet.authorizer, policies=fleet.policies,
                                             options=quiet))
        cfg = GatewayConfig.from_text(config(match), source="match.toml", base=tmp)
        gateway = stack.enter_context(Gateway(uav, cfg, context=gw_ctx))
        yield gateway, gcs, domain


def fly(tmp: Path, match: str, *, reader_after_s: float) -> Run:
    """Stream setpoints; the PX4 stand-in appears ``reader_after_s`` after the gateway
    has verified the first one; stop once the stand-in has 50."""
    with _gateway(tmp, match) as (gateway, gcs, domain), contextlib.ExitStack() as px4s:
        pub = gcs.publisher(SP_KEY, content_type=message_type(SETPOINT).content_type,
                            block=True)
        stream = Stream(pub)
        t = threading.Thread(target=stream.run, daemon=True)
        t.start()
        try:
            assert wait_for(lambda: gateway.node.metrics.get("accepted") > 0)
            time.sleep(reader_after_s)
            px4_ctx = ros_context(domain)
            px4s.callback(px4_ctx.try_shutdown)
            px4 = Px4Side(px4_ctx)
            px4s.callback(px4.close)
            px4.listen(SP_TOPIC, SETPOINT)
            px4.listen(HB_TOPIC, "px4_msgs/msg/OffboardControlMode")
            px4.start()
            assert wait_for(lambda: len(px4.messages(SP_TOPIC)) >= 50, timeout=20.0)
        finally:
            stream.stop.set()
            t.join(5.0)

        def ended() -> bool:  # every verified setpoint has its final decision
            final = sum(gateway.count("setpoint", d) for d in ("accepted", "not_matched"))
            return final == gateway.node.metrics.get("accepted")

        assert wait_for(ended, timeout=5.0)
        time.sleep(0.3)  # the last publishes reach the stand-in
        counts = {k: v for k, v in gateway.snapshot()["routes"]["setpoint"].items()
                  if isinstance(v, int)}
        counts["verified"] = gateway.node.metrics.get("accepted")
        received = [round(m.yaw * 1000) for _, m in px4.messages(SP_TOPIC)]
        heartbeats = len(px4.messages(HB_TOPIC))
    return Run(counts=counts, received=received, heartbeats=heartbeats)


@pytest.fixture
def ros(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    ros_env(monkeypatch, str(tmp_path / "ros_log"))
    return tmp_path


def test_nothing_accepted_is_lost_while_the_reader_appears(ros: Path) -> None:
    run = fly(ros, "", reader_after_s=1.0)  # the defaults: settle 500 ms, hold 500 ms
    c = run.counts
    assert c["held"] > 0, c  # the stream waited for the reader
    assert c["not_matched"] > 0, c  # those that waited over 500 ms were dropped, counted
    assert c["accepted"] + c["not_matched"] == c["verified"], c  # each ended once
    assert c["accepted"] == len(run.received), (c, len(run.received))  # none lost to DDS
    assert run.received == sorted(run.received), "released out of order"
    assert len(set(run.received)) == len(run.received)
    assert run.heartbeats > 0  # released setpoints feed the offboard heartbeat


def test_control_without_the_wait_setpoints_accepted_are_lost(ros: Path) -> None:
    run = fly(ros, "match_settle_ms = 0\nmatch_hold_ms = 0", reader_after_s=1.0)
    c = run.counts
    assert c["held"] == 0, c
    assert c["accepted"] == c["verified"], c
    assert c["accepted"] - len(run.received) >= 40, (c, len(run.received))  # 1 s at 50 Hz
