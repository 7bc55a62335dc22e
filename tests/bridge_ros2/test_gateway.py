"""The gateway end to end: ground SecureNodes → real Zenoh → gateway → real ROS 2, and back.

One rig per module (a fleet, two Zenoh sessions on loopback, the gateway on
its own rclpy context, a PX4 stand-in on another) so discovery is paid once.
Each test looks only for marker values it sent itself and waits on counters
and deadlines, not sleeps. "Never reaches /fmu/in" is shown three ways: the
rejection is counted where it is decided, a later legitimate message (the
canary) does arrive, and the attack's marker never does.
"""

from __future__ import annotations

import functools
import json
import math
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from test_gateway_support import (
    COMMAND,
    DEADLINE_S,
    GRANTS,
    NAN,
    ODOMETRY,
    SETPOINT,
    STATUS,
    Markers,
    Px4Side,
    command_cdr,
    connector,
    domain_id,
    keep_sending,
    listener,
    ros_context,
    ros_env,
    setpoint_cdr,
    wait_for,
)

from skyseal.bridge_ros2 import (
    Gateway,
    GatewayConfig,
    Route,
    gateway_alerts_keyexpr,
    gateway_metrics_keyexpr,
    message_type,
)
from skyseal.crypto import Reason
from skyseal.keyring import Fleet, NodeIdentity
from skyseal.transport import Message, NodeOptions, Publisher, SecureNode, SecurePublisher, Session

pytestmark = pytest.mark.ros

UAV = "uav1"
SP_KEY = f"fleet/{UAV}/cmd/trajectory_setpoint"
CLAMP_KEY = f"fleet/{UAV}/cmd/trajectory_setpoint_clamped"
SLOW_KEY = f"fleet/{UAV}/cmd/trajectory_setpoint_slow"
CMD_KEY = f"fleet/{UAV}/cmd/vehicle_command"
MAV_KEY = f"fleet/{UAV}/cmd/mavlink_setpoint"
SPARE_KEY = f"fleet/{UAV}/cmd/spare"
ODOM_KEY = f"fleet/{UAV}/telemetry/vehicle_odometry"
STATUS_KEY = f"fleet/{UAV}/telemetry/vehicle_status"
SP_TOPIC = "/fmu/in/trajectory_setpoint"
CMD_TOPIC = "/fmu/in/vehicle_command"
HB_TOPIC = "/fmu/in/offboard_control_mode"
ARM = 400
FLIGHT_TERMINATION = 185
LAG_US = 600_000  # gcs3's clock runs 0.6 s behind: fresh for the node, stale for the route

CONFIG = f"""
[ros]
domain_id = 1                     # replaced: the rig passes its own context

[gateway]
metrics_period_s = 0.3
alert_rate = 50

[[route]]
name = "setpoint"
direction = "inbound"
keyexpr = "fleet/${{name}}/cmd/trajectory_setpoint"
topic = "{SP_TOPIC}"
type = "{SETPOINT}"
senders = ["gcs1", "gcs3"]
roles = ["gcs"]
suites = ["ed25519"]
rate_limit_hz = 1000
[route.safety]
geofence_min = [-10, -10, -20]
geofence_max = [10, 10, 0]
max_speed = 5.0
max_age_ms = 300
action = "reject"

[[route]]
name = "clamped"
direction = "inbound"
keyexpr = "fleet/${{name}}/cmd/trajectory_setpoint_clamped"
topic = "{SP_TOPIC}"
type = "{SETPOINT}"
roles = ["gcs"]
[route.safety]
geofence_min = [-10, -10, -20]
geofence_max = [10, 10, 0]
max_speed = 5.0
action = "clamp"

[[route]]
name = "slow"
direction = "inbound"
keyexpr = "fleet/${{name}}/cmd/trajectory_setpoint_slow"
topic = "{SP_TOPIC}"
type = "{SETPOINT}"
roles = ["gcs"]
rate_limit_hz = 0.5
rate_limit_burst = 1
[route.safety]
geofence_min = [-10, -10, -20]
geofence_max = [10, 10, 0]
max_speed = 5.0

[[route]]
name = "command"
direction = "inbound"
keyexpr = "fleet/${{name}}/cmd/vehicle_command"
topic = "{CMD_TOPIC}"
type = "{COMMAND}"
roles = ["gcs"]
[route.allowed_commands]
gcs = [{ARM}, "DO_SET_MODE"]

[[route]]
name = "mavlink"
kind = "mavlink"
direction = "inbound"
keyexpr = "fleet/${{name}}/cmd/mavlink_setpoint"
type = "{SETPOINT}"
url = "udpout:127.0.0.1:9"
signing_key_file = "mavlink.key"
roles = ["gcs"]
[route.safety]
geofence_min = [-10, -10, -20]
geofence_max = [10, 10, 0]
max_speed = 5.0

[[route]]
name = "odometry"
direction = "outbound"
topic = "/fmu/out/vehicle_odometry"
keyexpr = "fleet/${{name}}/telemetry/vehicle_odometry"
type = "{ODOMETRY}"
qos = "px4_out"

[[route]]
name = "status"
direction = "outbound"
topic = "/fmu/out/vehicle_status_v1"
keyexpr = "fleet/${{name}}/telemetry/vehicle_status"
type = "{STATUS}"
qos = "px4_out"
rate_limit_hz = 5
"""


class FakeSink:
    """Stands in for skyseal.flight's MavlinkSetpointSink (same two methods)."""

    def __init__(self, route: Route) -> None:
        self.route = route
        self.sent: list[dict[str, Any]] = []
        self.closed = False

    def send_setpoint(self, *, position: tuple[float, float, float],
                      velocity: tuple[float, float, float],
                      acceleration: tuple[float, float, float], yaw: float, yawspeed: float,
                      timestamp_us: int | None) -> bool:
        self.sent.append({"position": position, "velocity": velocity,
                          "acceleration": acceleration, "yaw": yaw, "yawspeed": yawspeed,
                          "timestamp_us": timestamp_us})
        return True

    def close(self) -> None:
        self.closed = True


@dataclass
class Rig:
    fleet: Fleet
    ids: dict[str, NodeIdentity]
    ground: Session
    drone: Session
    gateway: Gateway
    px4: Px4Side
    nodes: dict[str, SecureNode]
    sinks: list[FakeSink]
    started: float
    marker: Markers = field(default_factory=Markers)
    pubs: dict[tuple[str, str], SecurePublisher] = field(default_factory=dict)
    raw: dict[str, Publisher] = field(default_factory=dict)

    def pub(self, who: str, key: str, type_name: str = SETPOINT) -> SecurePublisher:
        """``who``'s publisher on ``key`` for ``type_name`` (one stream per key and node)."""
        ctype = message_type(type_name).content_type
        pub = self.pubs.get((who, key))
        if pub is not None and pub.content_type != ctype:
            pub.close()
            pub = None
        if pub is None:
            pub = self.pubs[(who, key)] = self.nodes[who].publisher(key, content_type=ctype,
                                                                     block=True)
        return pub

    def inject(self, key: str, data: bytes) -> None:
        """What an attacker on the link sends: raw bytes on a key."""
        pub = self.raw.get(key)
        if pub is None:
            pub = self.raw[key] = self.ground.publisher(key, block=True)
        pub.put(data)

    @property
    def uav(self) -> SecureNode:
        return self.gateway.node

    def rejected(self, reason: Reason) -> int:
        return self.uav.metrics.rejected(reason)

    def rejected_total(self) -> int:
        return sum(self.uav.metrics.snapshot()["rejected"].values())

    def canary(self, key: str = SP_KEY) -> None:
        """A legitimate setpoint from gcs1 that arrives: everything before it was handled."""
        yaw = self.marker()
        pub = self.pub("gcs1", key)
        assert keep_sending(lambda: pub.put(setpoint_cdr(position=[1, 2, -3], yaw=yaw)),
                            lambda: self.px4.with_yaw(SP_TOPIC, yaw)), "canary lost"


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    tmp = tmp_path_factory.mktemp("gateway")
    fleet = Fleet.create(name="gateway-test")
    ids = {name: fleet.enroll(name, role=role) for name, role in (
        ("gcs1", "gcs"), ("gcs2", "gcs"), ("gcs3", "gcs"), (UAV, "uav"), ("rogue1", "rogue"))}
    fleet.set_policy(GRANTS)
    outsider_fleet = Fleet.create(name="elsewhere")
    outsider = outsider_fleet.enroll("gcs9", role="gcs")
    config = GatewayConfig.from_text(CONFIG, source="rig.toml", base=tmp)
    sessions: list[Session] = []
    nodes: dict[str, SecureNode] = {}
    sinks: list[FakeSink] = []
    closers: list[Any] = []

    def sink(route: Route) -> FakeSink:
        s = FakeSink(route)
        sinks.append(s)
        return s

    with pytest.MonkeyPatch.context() as mp:
        ros_env(mp, str(tmp / "ros_log"))
        domain = domain_id()
        gw_ctx, px4_ctx = ros_context(domain), ros_context(domain)
        started = time.monotonic()
        try:
            drone, endpoint = listener(sessions)
            ground = connector(sessions, endpoint)
            # one in-memory fleet and no key service: every node opts out explicitly
            quiet = NodeOptions(alerts=False, metrics_period=0, static_trust=True)
            uav = SecureNode(drone, ids[UAV], fleet.trust, fleet.authorizer,
                             policies=fleet.policies, options=NodeOptions(static_trust=True))
            closers.append(uav.close)
            for name in ("gcs1", "gcs2", "gcs3", "rogue1"):
                clock = (lambda: time.time_ns() // 1000 - LAG_US) if name == "gcs3" else None
                nodes[name] = SecureNode(ground, ids[name], fleet.trust, fleet.authorizer,
                                         policies=fleet.policies, options=quiet, clock=clock)
                closers.append(nodes[name].close)
            nodes["outsider"] = SecureNode(ground, outsider, outsider_fleet.trust,
                                           outsider_fleet.authorizer, options=quiet)
            closers.append(nodes["outsider"].close)
            px4 = Px4Side(px4_ctx)
            for topic, typ in ((SP_TOPIC, SETPOINT), (CMD_TOPIC, COMMAND),
                               (HB_TOPIC, "px4_msgs/msg/OffboardControlMode")):
                px4.listen(topic, typ)
            px4.start()
            closers.append(px4.close)
            gateway = Gateway(uav, config, context=gw_ctx, sink_factory=sink)
            closers.append(gateway.close)
            r = Rig(fleet=fleet, ids=ids, ground=ground, drone=drone, gateway=gateway, px4=px4,
                    nodes=nodes, sinks=sinks, started=started)
            r.canary()  # Zenoh routes, stream keys and DDS matching are all up
            yield r
            for pub in r.raw.values():
                pub.close()
        finally:
            for close in reversed(closers):
                close()
            for s in reversed(sessions):
                s.close()
            gw_ctx.try_shutdown()
            px4_ctx.try_shutdown()
    assert all(s.closed for s in sinks)


# --- the legitimate path ----------------------------------------------------------------


def test_sealed_setpoint_reaches_px4_topic_with_its_values(rig: Rig) -> None:
    yaw = rig.marker()
    pub = rig.pub("gcs1", SP_KEY)
    accepted = rig.gateway.count("setpoint", "accepted")
    sent = setpoint_cdr(position=[1.5, -2.25, -10.0], velocity=[0.5, NAN, NAN], yaw=yaw)
    assert keep_sending(lambda: pub.put(sent), lambda: rig.px4.with_yaw(SP_TOPIC, yaw))
    got = rig.px4.with_yaw(SP_TOPIC, yaw)[0]
    assert list(got.position) == [1.5, -2.25, -10.0]
    assert got.velocity[0] == 0.5
    assert math.isnan(got.velocity[1])
    assert math.isnan(got.velocity[2])
    assert all(math.isnan(v) for v in got.acceleration)
    assert math.isnan(got.yawspeed)
    now_us = time.time_ns() // 1000
    assert 0 < now_us - int(got.timestamp) < 10_000_000  # stamped by the gateway: it was 0
    assert rig.gateway.count("setpoint", "accepted") > accepted


def test_a_setpoint_with_a_timestamp_keeps_it(rig: Rig) -> None:
    yaw = rig.marker()
    pub = rig.pub("gcs1", SP_KEY)
    stamp = time.time_ns() // 1000 - 1_000_000  # the ground station's clock, 1 s ago
    sent = setpoint_cdr(position=[0, 0, -1], yaw=yaw, timestamp=stamp)
    assert keep_sending(lambda: pub.put(sent), lambda: rig.px4.with_yaw(SP_TOPIC, yaw))
    assert rig.px4.with_yaw(SP_TOPIC, yaw)[0].timestamp == stamp


@pytest.mark.parametrize(("fields", "cdr"), [
    ({"timestamp": 2**64 - 1}, "fast"),     # wraps PX4's age arithmetic
    ({"timestamp": 1}, "fast"),             # 1970, not this gateway's clock
    ({"yawspeed": 3e38}, "fast"),           # finite, absurd
    ({"jerk": [0.0, -1e5, 0.0]}, "fast"),
    ({"timestamp": 2**64 - 1}, "rclpy"),    # the same through rclpy's decoder
    ({"yawspeed": 3e38}, "rclpy"),
], ids=["ts-max", "ts-1970", "yawspeed", "jerk", "ts-max-rclpy", "yawspeed-rclpy"])
def test_absurd_setpoint_fields_are_rejected_range(rig: Rig, fields: dict[str, Any],
                                                  cdr: str) -> None:
    yaw, ok = rig.marker(), rig.marker()
    pub = rig.pub("gcs1", SP_KEY)
    before = rig.gateway.count("setpoint", "rejected_range")
    data = setpoint_cdr(position=[0, 0, -1], yaw=yaw, **fields)
    if cdr == "rclpy":
        data += b"\x00" * 4  # not the 68-byte layout: rclpy decodes it
    pub.put(data)
    assert wait_for(lambda: rig.gateway.count("setpoint", "rejected_range") == before + 1)
    assert keep_sending(lambda: pub.put(setpoint_cdr(position=[0, 0, -1], yaw=ok)),
                        lambda: rig.px4.with_yaw(SP_TOPIC, ok))
    _never_arrived(rig, yaw)


def test_setpoints_in_other_cdr_layouts_go_through_rclpy(rig: Rig) -> None:
    """The gateway reads rclpy's 68-byte layout itself; anything else is rclpy's to judge."""
    yaw = rig.marker()
    pub = rig.pub("gcs1", SP_KEY)
    padded = setpoint_cdr(position=[2.0, 3.0, -4.0], yaw=yaw) + b"\x00" * 4  # rclpy takes it
    assert keep_sending(lambda: pub.put(padded), lambda: rig.px4.with_yaw(SP_TOPIC, yaw))
    assert list(rig.px4.with_yaw(SP_TOPIC, yaw)[0].position) == [2.0, 3.0, -4.0]
    before = rig.gateway.count("setpoint", "rejected_malformed")
    short = setpoint_cdr(position=[2.0, 3.0, -4.0], yaw=rig.marker())[:60]
    pub.put(short)
    assert wait_for(lambda: rig.gateway.count("setpoint", "rejected_malformed") == before + 1)


def test_allowed_command_is_forwarded_as_external(rig: Rig) -> None:
    marker = rig.marker()
    pub = rig.pub("gcs1", CMD_KEY, COMMAND)
    assert keep_sending(lambda: pub.put(command_cdr(ARM, marker=marker, param2=0.0)),
                        lambda: rig.px4.with_param1(CMD_TOPIC, marker))
    got = rig.px4.with_param1(CMD_TOPIC, marker)[0]
    assert got.command == ARM
    assert got.from_external is True
    assert got.timestamp > 0


# --- attacks: none of them reaches /fmu/in -------------------------------------------------


def _never_arrived(rig: Rig, yaw: float) -> None:
    rig.canary()
    assert rig.px4.with_yaw(SP_TOPIC, yaw) == []


def test_unauthorized_insider_is_rejected(rig: Rig) -> None:
    """rogue1 is a fleet member with a valid certificate but no publish grant."""
    yaw = rig.marker()
    before = rig.rejected(Reason.NOT_AUTHORIZED)
    pub = rig.pub("rogue1", SP_KEY)
    for _ in range(3):
        pub.put(setpoint_cdr(position=[1, 1, -1], yaw=yaw))
    assert wait_for(lambda: rig.rejected(Reason.NOT_AUTHORIZED) >= before + 3)
    _never_arrived(rig, yaw)


def test_outsider_is_rejected(rig: Rig) -> None:
    """A node of another authority, encrypting for the UAV's real key."""
    yaw = rig.marker()
    before = rig.rejected(Reason.UNKNOWN_SENDER)
    uav_key = rig.ids[UAV].decryption_key.public()
    pub = rig.nodes["outsider"].publisher(SP_KEY, content_type=message_type(SETPOINT)
                                          .content_type, recipients=[uav_key], block=True)
    try:
        for _ in range(3):
            pub.put(setpoint_cdr(position=[1, 1, -1], yaw=yaw))
        assert wait_for(lambda: rig.rejected(Reason.UNKNOWN_SENDER) >= before + 3)
    finally:
        pub.close()
    _never_arrived(rig, yaw)


def _capture(rig: Rig, key: str, send: Any, done: Any = lambda: True) -> list[bytes]:
    """The envelopes on ``key`` while ``send`` runs until ``done``, as the link sees them."""
    captured: list[bytes] = []
    tap = rig.ground.subscribe(key, lambda _k, data: captured.append(bytes(data)))
    try:
        assert keep_sending(send, lambda: bool(captured) and done())
    finally:
        tap.close()
    return captured


def test_replayed_envelope_is_rejected(rig: Rig) -> None:
    yaw = rig.marker()
    pub = rig.pub("gcs1", SP_KEY)
    data = setpoint_cdr(position=[2, 2, -2], yaw=yaw)
    accepted = rig.gateway.count("setpoint", "accepted")
    puts: list[int] = []
    captured = _capture(rig, SP_KEY, lambda: puts.append(pub.put(data)),
                        lambda: rig.px4.with_yaw(SP_TOPIC, yaw))
    # every original was opened and forwarded before the attacker replays any
    assert wait_for(lambda: rig.gateway.count("setpoint", "accepted") == accepted + len(puts))
    before = rig.rejected(Reason.REPLAYED)
    for envelope in (captured[0], captured[-1], captured[-1]):
        rig.inject(SP_KEY, envelope)  # the attacker re-sends what it recorded
    assert wait_for(lambda: rig.rejected(Reason.REPLAYED) == before + 3)
    rig.canary()
    assert len(rig.px4.with_yaw(SP_TOPIC, yaw)) <= len(puts)
    assert rig.gateway.count("setpoint", "accepted") > accepted + len(puts)  # the canary only


def test_tampered_envelope_is_rejected(rig: Rig) -> None:
    yaw = rig.marker()
    pub = rig.pub("gcs1", SPARE_KEY)  # nobody routes this key: the tap is the only reader
    captured = _capture(rig, SPARE_KEY, lambda: pub.put(setpoint_cdr(position=[1, 1, -1],
                                                                     yaw=yaw)))
    before = rig.rejected_total()
    for i in (40, len(captured[-1]) // 2, len(captured[-1]) - 1):  # header, body, signature
        envelope = bytearray(captured[-1])
        envelope[i] ^= 0x01
        rig.inject(SP_KEY, bytes(envelope))
    assert wait_for(lambda: rig.rejected_total() >= before + 3)
    _never_arrived(rig, yaw)


def test_envelope_moved_to_another_key_is_rejected(rig: Rig) -> None:
    """A valid gcs1 setpoint sealed for fleet/uav1/cmd/spare, re-put on the setpoint key."""
    yaw = rig.marker()
    pub = rig.pub("gcs1", SPARE_KEY)
    captured = _capture(rig, SPARE_KEY,
                        lambda: pub.put(setpoint_cdr(position=[1, 1, -1], yaw=yaw)))
    before = rig.rejected_total()
    for envelope in captured:
        rig.inject(SP_KEY, envelope)
    assert wait_for(lambda: rig.rejected_total() >= before + len(captured))
    _never_arrived(rig, yaw)


def test_vehicle_command_sealed_onto_the_setpoint_route_is_rejected(rig: Rig) -> None:
    """gcs1 may publish there, but the route takes TrajectorySetpoint only."""
    marker = rig.marker()
    before = rig.rejected(Reason.WRONG_CONTENT_TYPE)
    pub = rig.pub("gcs1", SP_KEY, COMMAND)
    try:
        for _ in range(3):
            pub.put(command_cdr(ARM, marker=marker))
        assert wait_for(lambda: rig.rejected(Reason.WRONG_CONTENT_TYPE) >= before + 3)
    finally:
        pub.close()
        del rig.pubs[("gcs1", SP_KEY)]
    rig.canary()
    assert rig.px4.with_param1(CMD_TOPIC, marker) == []
    assert rig.px4.with_yaw(SP_TOPIC, marker) == []


def test_disallowed_vehicle_command_is_rejected(rig: Rig) -> None:
    marker, ok = rig.marker(), rig.marker()
    pub = rig.pub("gcs1", CMD_KEY, COMMAND)
    before = rig.gateway.count("command", "rejected_command")
    pub.put(command_cdr(FLIGHT_TERMINATION, marker=marker))
    assert wait_for(lambda: rig.gateway.count("command", "rejected_command") == before + 1)
    assert keep_sending(lambda: pub.put(command_cdr(ARM, marker=ok)),
                        lambda: rig.px4.with_param1(CMD_TOPIC, ok))
    assert rig.px4.with_param1(CMD_TOPIC, marker) == []


@pytest.mark.parametrize(("fields", "decision"), [
    ({"param2": 21196.0}, "rejected_forced"),  # PX4's forced disarm: the vehicle falls
    ({"target_system": 99}, "rejected_target"),
    ({"target_system": 0}, "rejected_target"),  # "every system" is not this one's order
    ({"target_component": 0}, "rejected_target"),  # "every component"
    ({"param4": math.inf}, "rejected_malformed"),
    ({"param5": 3e38}, "rejected_range"),
    ({"timestamp": 2**64 - 1}, "rejected_range"),
], ids=["forced", "other-system", "broadcast", "all-components", "inf-param",
        "absurd-param", "absurd-timestamp"])
def test_an_allowed_command_with_forbidden_parameters_is_rejected(
        rig: Rig, fields: dict[str, float], decision: str) -> None:
    marker, ok = rig.marker(), rig.marker()
    pub = rig.pub("gcs1", CMD_KEY, COMMAND)
    before = rig.gateway.count("command", decision)
    pub.put(command_cdr(ARM, marker=marker, **fields))
    assert wait_for(lambda: rig.gateway.count("command", decision) == before + 1)
    assert keep_sending(lambda: pub.put(command_cdr(ARM, marker=ok)),
                        lambda: rig.px4.with_param1(CMD_TOPIC, ok))
    assert rig.px4.with_param1(CMD_TOPIC, marker) == []


def test_sender_not_on_the_route_is_rejected(rig: Rig) -> None:
    """gcs2 has the publish grant, but the route accepts gcs1 and gcs3 only."""
    yaw = rig.marker()
    before = rig.gateway.count("setpoint", "wrong_sender")
    pub = rig.pub("gcs2", SP_KEY)
    for _ in range(3):
        pub.put(setpoint_cdr(position=[1, 1, -1], yaw=yaw))
    assert wait_for(lambda: rig.gateway.count("setpoint", "wrong_sender") >= before + 3)
    _never_arrived(rig, yaw)


# --- safety filter ------------------------------------------------------------------------


def test_geofence_and_speed_reject(rig: Rig) -> None:
    pub = rig.pub("gcs1", SP_KEY)
    cases: dict[str, dict[str, Any]] = {
        "rejected_geofence": {"position": [50.0, 0.0, -5.0]},
        "rejected_speed": {"velocity": [4.0, 4.0, 0.0]},  # norm 5.66 > 5
    }
    for decision, fields in cases.items():
        yaw = rig.marker()
        target = rig.gateway.count("setpoint", decision) + 1
        pub.put(setpoint_cdr(yaw=yaw, **fields))
        assert wait_for(functools.partial(_reached, rig, "setpoint", decision, target))
        _never_arrived(rig, yaw)


def _reached(rig: Rig, route: str, decision: str, target: int) -> bool:
    return rig.gateway.count(route, decision) >= target


def test_stale_setpoint_is_rejected(rig: Rig) -> None:
    """gcs3's envelopes are 0.6 s old: within the node's 2 s, beyond the route's 300 ms."""
    # the node rejects anything stamped before its start plus max_skew (the start guard,
    # envelope-v1 §6): let the rig be old enough
    guard_s = NodeOptions().max_skew_seconds
    assert wait_for(lambda: time.monotonic() - rig.started > LAG_US / 1e6 + guard_s + 0.2,
                    timeout=LAG_US / 1e6 + guard_s + 5.0)
    yaw = rig.marker()
    before = rig.gateway.count("setpoint", "rejected_stale")
    rig.pub("gcs3", SP_KEY).put(setpoint_cdr(position=[1, 1, -1], yaw=yaw))
    assert wait_for(lambda: rig.gateway.count("setpoint", "rejected_stale") == before + 1)
    _never_arrived(rig, yaw)


def test_clamp_route_pulls_setpoints_into_the_limits(rig: Rig) -> None:
    yaw = rig.marker()
    pub = rig.pub("gcs1", CLAMP_KEY)
    sent = setpoint_cdr(position=[50.0, -50.0, -5.0], velocity=[6.0, 8.0, NAN], yaw=yaw)
    assert keep_sending(lambda: pub.put(sent), lambda: rig.px4.with_yaw(SP_TOPIC, yaw))
    got = rig.px4.with_yaw(SP_TOPIC, yaw)[0]
    assert list(got.position) == [10.0, -10.0, -5.0]
    assert got.velocity[0] == pytest.approx(3.0)
    assert got.velocity[1] == pytest.approx(4.0)
    assert math.isnan(got.velocity[2])
    assert rig.gateway.count("clamped", "clamped") >= 1


def test_inbound_rate_limit(rig: Rig) -> None:
    """0.5 Hz, burst 1: of five setpoints in a burst, one goes through. Past twice the
    route's rate (1/s, burst 2) a verified stream's samples are dropped before their
    signature check (the node's ``rate_dropped``); the route limits what is left."""
    pub = rig.pub("gcs1", SLOW_KEY)
    yaws = [rig.marker() for _ in range(5)]
    node = rig.gateway.node.metrics
    limited = rig.gateway.count("slow", "rate_limited")
    accepted = rig.gateway.count("slow", "accepted")
    unmatched = rig.gateway.count("slow", "not_matched")
    dropped = node.get("rate_dropped")

    def decided() -> int:  # the one let through may wait for PX4's reader, then be dropped
        return (rig.gateway.count("slow", "rate_limited") + rig.gateway.count("slow", "accepted")
                + rig.gateway.count("slow", "not_matched") + node.get("rate_dropped"))

    for yaw in yaws:
        pub.put(setpoint_cdr(position=[0, 0, -1], yaw=yaw))
    assert wait_for(lambda: decided() == limited + accepted + unmatched + dropped + 5), (
        rig.gateway.snapshot()["routes"]["slow"], (limited, accepted, unmatched),
        node.snapshot())
    assert rig.gateway.count("slow", "accepted") - accepted <= 1
    assert (rig.gateway.count("slow", "rate_limited") - limited
            + node.get("rate_dropped") - dropped) >= 4


def test_mavlink_route_goes_to_the_sink_through_the_filter(rig: Rig) -> None:
    (sink,) = rig.sinks
    pub = rig.pub("gcs1", MAV_KEY)
    yaw, far = rig.marker(), rig.marker()
    pub.put(setpoint_cdr(position=[20.0, 0.0, -5.0], yaw=far))  # outside: rejected
    assert keep_sending(lambda: pub.put(setpoint_cdr(position=[3.0, 4.0, -5.0], yaw=yaw)),
                        lambda: any(s["yaw"] == yaw for s in sink.sent))
    got = next(s for s in sink.sent if s["yaw"] == yaw)
    assert got["position"] == (3.0, 4.0, -5.0)
    assert all(math.isnan(v) for v in got["velocity"])
    assert got["timestamp_us"] is None  # 0 in the setpoint: the sink's own clock
    assert not any(s["yaw"] == far for s in sink.sent)
    assert rig.gateway.count("mavlink", "rejected_geofence") == 1


# --- outbound -------------------------------------------------------------------------------


def test_px4_telemetry_reaches_the_ground_verified(rig: Rig) -> None:
    odom_t = message_type(ODOMETRY)
    sub = rig.nodes["gcs1"].subscriber(ODOM_KEY, content_type=odom_t.content_type)
    writer = rig.px4.writer("/fmu/out/vehicle_odometry", ODOMETRY)
    marker = 987_654_321
    msg = odom_t.cls(timestamp=marker, pose_frame=odom_t.cls.POSE_FRAME_NED)
    msg.position = [1.0, 2.0, -3.0]
    msg.q = [1.0, 0.0, 0.0, 0.0]
    got: list[Message] = []

    def poll() -> bool:
        m = sub.try_recv()
        while m is not None:
            if odom_t.deserialize(m.payload).timestamp == marker:
                got.append(m)
            m = sub.try_recv()
        return bool(got)

    try:
        assert keep_sending(lambda: writer.publish(msg), poll)
    finally:
        sub.close()
    m = got[0]
    assert (m.sender, m.role, m.keyexpr) == (UAV, "uav", ODOM_KEY)
    assert m.content_type == odom_t.content_type
    assert m.suite == "ed25519"
    back = odom_t.deserialize(m.payload)
    assert list(back.position) == [1.0, 2.0, -3.0]
    assert list(back.q) == [1.0, 0.0, 0.0, 0.0]


def test_outbound_rate_limit(rig: Rig) -> None:
    status_t = message_type(STATUS)
    sub = rig.nodes["gcs1"].subscriber(STATUS_KEY, content_type=status_t.content_type)
    writer = rig.px4.writer("/fmu/out/vehicle_status_v1", STATUS)
    limited = rig.gateway.count("status", "rate_limited")
    try:
        assert keep_sending(lambda: writer.publish(status_t.cls(timestamp=1)),
                            lambda: sub.try_recv() is not None)
        start = time.monotonic()
        sent = rig.gateway.count("status", "sent")
        deadline = start + 1.0
        while time.monotonic() < deadline:  # 100 Hz for one second
            writer.publish(status_t.cls(timestamp=2))
            time.sleep(0.01)
        elapsed = time.monotonic() - start
        forwarded = rig.gateway.count("status", "sent") - sent
    finally:
        sub.close()
    assert forwarded <= 5 * elapsed + 2
    assert rig.gateway.count("status", "rate_limited") - limited > 20


# --- metrics and alerts -----------------------------------------------------------------------


def test_gateway_metrics_and_alerts_are_published_sealed(rig: Rig) -> None:
    gcs = rig.nodes["gcs1"]
    metrics = gcs.subscriber(gateway_metrics_keyexpr(UAV), content_type="application/json")
    alerts = gcs.subscriber(gateway_alerts_keyexpr(UAV), content_type="application/json")
    try:
        yaw = rig.marker()
        rig.pub("gcs1", SP_KEY).put(setpoint_cdr(position=[99.0, 0.0, -1.0], yaw=yaw))
        seen: list[dict[str, Any]] = []

        def geofence_alert() -> bool:
            m = alerts.try_recv()
            while m is not None:
                seen.append(json.loads(m.payload))
                m = alerts.try_recv()
            return any(a["reason"] == "rejected_geofence" for a in seen)

        assert wait_for(geofence_alert)
        alert = next(a for a in seen if a["reason"] == "rejected_geofence")
        assert alert["keyexpr"] == SP_KEY
        assert set(alert) == {"count", "keyexpr", "reason"}
        m = metrics.recv(timeout=DEADLINE_S)
        assert m.suite == "ed25519"  # sealed for the readers the policy grants, not signed-only
        doc = json.loads(m.payload)
    finally:
        metrics.close()
        alerts.close()
    assert doc["node"] == UAV
    assert set(doc["routes"]) == {r.name for r in rig.gateway.routes}
    assert doc["routes"]["setpoint"]["keyexpr"] == SP_KEY
    assert doc["totals"]["accepted"] >= 1
    assert doc["heartbeat"]["enabled"] is True
    assert "rejected" in doc["transport"]


def test_snapshot_counts_every_decision(rig: Rig) -> None:
    snap = rig.gateway.snapshot()
    inbound = snap["routes"]["setpoint"]
    assert {"accepted", "clamped", "rate_limited", "wrong_sender", "rejected_stale",
            "rejected_geofence", "rejected_speed", "rejected_command",
            "rejected_malformed"} <= set(inbound)
    assert set(snap["routes"]["odometry"]) >= {"sent", "rate_limited", "no_recipients"}
    assert snap["routes"]["mavlink"]["topic"] == "udpout:127.0.0.1:9"


def test_gateway_threads_are_named(rig: Rig) -> None:
    names = {t.name for t in threading.enumerate()}
    assert f"skyseal-gw-heartbeat-{UAV}" in names
    assert f"skyseal-gw-ros-{UAV}" in names
    assert f"skyseal-gw-ticker-{UAV}" in names


def test_only_setpoint_routes_ask_for_the_reader_count_at_intervals(rig: Rig) -> None:
    """A setpoint route's open gate reads the reader count at most every 100 ms (each
    setpoint supersedes the last); a command route asks on every command."""
    gates = {ib.route.type: ib.gate for ib in rig.gateway._inbound if ib.gate is not None}
    assert gates[SETPOINT]._recheck == pytest.approx(0.1)
    assert gates[COMMAND]._recheck == 0.0


def test_rig_config_paths_are_relative_to_the_file(rig: Rig, tmp_path: Path) -> None:
    route = next(r for r in rig.gateway.routes if r.name == "mavlink")
    assert route.signing_key_file is not None
    assert route.signing_key_file.name == "mavlink.key"
    assert route.signing_key_file.is_absolute()

