"""The gateway's per-setpoint fast path (``Gateway._hot_setpoint``) against its general path.

Two gateways built from one configuration take the same verified messages, one
with the fast path and one without: every decision count, every byte published
to ROS, every heartbeat feed and every record the match gate keeps must be the
same. The clocks the handler reads are fixed per message, so both judge the
same instants.
"""

from __future__ import annotations

import math
import random
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import pytest
from test_gateway_support import (
    GRANTS,
    SETPOINT,
    domain_id,
    listener,
    ros_context,
    ros_env,
    setpoint_cdr,
)

import skyseal.bridge_ros2._gateway as gateway_module
from skyseal.bridge_ros2 import Gateway, GatewayConfig, message_type
from skyseal.bridge_ros2._matchgate import MatchGate
from skyseal.bridge_ros2._safety import SenderBuckets
from skyseal.keyring import Fleet
from skyseal.transport import Message, NodeOptions, SecureNode, Session

pytestmark = pytest.mark.ros

UAV = "uav1"
KEY = f"fleet/{UAV}/cmd/trajectory_setpoint"
CONFIG = f"""
[ros]
domain_id = 1

[gateway]
metrics_period_s = 0

[[route]]
name = "setpoint"
direction = "inbound"
keyexpr = "fleet/${{name}}/cmd/trajectory_setpoint"
topic = "/skyseal_test_hot/trajectory_setpoint"
type = "{SETPOINT}"
senders = ["gcs1", "gcs2"]
roles = ["gcs"]
rate_limit_hz = 40
rate_limit_burst = 3
match_settle_ms = 0
match_hold_ms = 0
[route.safety]
geofence_min = [-10, -10, -20]
geofence_max = [10, 10, 0]
max_speed = 3.0
max_implied_speed = 8.0
max_yawspeed = 1.0
max_age_ms = 300
action = "ACTION"
"""
_STAMP = struct.Struct("<Q")


class Recorder:
    """Stands in for the route's rclpy publisher and the heartbeat: what they were given."""

    def __init__(self) -> None:
        self.published: list[bytes] = []
        self.fed: list[object] = []

    def publish(self, data: object) -> None:
        # the CDR bytes, or (the general path, after rclpy's decoder) the message itself
        self.published.append(data if isinstance(data, bytes)
                              else message_type(SETPOINT).serialize(data))

    def feed(self, flags: object) -> None:
        self.fed.append(flags)


@dataclass
class Pair:
    hot: Gateway
    cold: Gateway
    # µs: the wall clock (freshness), the monotonic one (arrivals), ROS time (PX4 stamps)
    now: dict[str, int] = field(default_factory=lambda: {
        "wall": 1_800_000_000_000_000, "mono": 1_000_000_000, "ros": 1_800_000_000_000_000})
    rec: dict[str, Recorder] = field(default_factory=dict)


@pytest.fixture(params=["reject", "clamp"])
def pair(request: pytest.FixtureRequest, tmp_path: Any,
         monkeypatch: pytest.MonkeyPatch) -> Iterator[Pair]:
    fleet = Fleet.create(name="hot-test")
    uav = fleet.enroll(UAV, role="uav")
    fleet.set_policy(GRANTS)
    config = GatewayConfig.from_text(CONFIG.replace("ACTION", request.param), source="hot.toml")
    ros_env(monkeypatch, str(tmp_path / "ros_log"))
    sessions: list[Session] = []
    closers: list[Any] = []
    ctx = ros_context(domain_id())
    try:
        gateways = []
        for _ in range(2):
            session, _endpoint = listener(sessions)
            node = SecureNode(session, uav, fleet.trust, fleet.authorizer,
                              policies=fleet.policies,
                              options=NodeOptions(alerts=False, metrics_period=0,
                                                  static_trust=True))
            closers.append(node.close)
            gw = Gateway(node, config, context=ctx)
            closers.append(gw.close)
            gateways.append(gw)
        p = Pair(hot=gateways[0], cold=gateways[1])
        for name, gw in (("hot", p.hot), ("cold", p.cold)):
            rec = p.rec[name] = Recorder()
            ib = gw._inbound[0]
            ib.publisher = rec
            ib.heartbeat = rec  # type: ignore[assignment]  # a recorder in the heartbeat's place
            gw._clock = lambda: p.now["wall"]
            gw._ros_now_us = lambda: p.now["ros"]  # type: ignore[method-assign]  # a fixed clock
            gw._poll_gates = lambda: None  # type: ignore[method-assign]  # no ticker's release
            # each sender's bucket on the same fixed clock
            ib.bucket = SenderBuckets(40, 3, clock=lambda: p.now["mono"] / 1e6)
        assert p.hot._inbound[0].hot
        p.cold._inbound[0].hot = False
        mono = SimpleNamespace(**{k: getattr(time, k) for k in dir(time) if not k.startswith("_")})
        mono.monotonic_ns = lambda: p.now["mono"] * 1000
        monkeypatch.setattr(gateway_module, "time", mono)
        yield p
    finally:
        for close in reversed(closers):
            close()
        for s in reversed(sessions):
            s.close()
        ctx.try_shutdown()


def _fields(rng: random.Random, pos: list[float]) -> dict[str, Any]:
    nan = math.nan
    return {
        "position": [p if rng.random() < 0.95 else nan for p in pos],
        "velocity": [rng.uniform(-2.5, 2.5) if rng.random() < 0.6 else nan for _ in range(3)],
        "acceleration": [rng.uniform(-1.0, 1.0) if rng.random() < 0.3 else nan
                         for _ in range(3)],
        "yaw": rng.uniform(-3.0, 3.0),
        "yawspeed": rng.uniform(-1.2, 1.2) if rng.random() < 0.5 else nan,
    }


def _message(rng: random.Random, p: Pair, pos: list[float]) -> Message:
    payload = setpoint_cdr(**_fields(rng, pos))
    roll = rng.random()
    if roll < 0.08:  # the sender filled the timestamp in: in range or not
        stamp = p.now["ros"] + rng.choice([-1_000, 2_000_000, -9_000_000])
        payload = payload[:4] + _STAMP.pack(stamp) + payload[12:]
    elif roll < 0.12:
        payload = payload + b"\0\0\0\0"  # another CDR length: rclpy's decoder decides
    elif roll < 0.14:
        payload = b"\x00\x00" + payload[2:]  # big-endian header: not the fast layout
    sender, role = rng.choice([("gcs1", "gcs")] * 8 + [("gcs2", "gcs"), ("gcs9", "gcs"),
                                                       ("gcs1", "uav")])
    age = rng.choice([0, 0, 0, 5_000, 400_000])  # 400 ms: stale for the route
    return Message(payload=payload, keyexpr=KEY, sender=sender, role=role,
                   sender_id=sender.encode().ljust(16, b"\0"), seq=1, epoch=1,
                   timestamp_us=p.now["wall"] - age, content_type="", suite="ed25519")


def _state(gw: Gateway) -> tuple[object, ...]:
    ib = gw._inbound[0]
    gate = ib.gate
    assert ib.setpoints is not None
    # repr: NaN components compare equal as text, not as floats
    return (gw._counters.snapshot(), repr(ib.setpoints._last),
            None if gate is None else (gate.holding, gate.held_total))


@pytest.mark.parametrize("gated", [False, True], ids=["at_once", "match_gate"])
def test_the_fast_path_decides_publishes_and_feeds_as_the_general_path(
        pair: Pair, gated: bool) -> None:
    rng = random.Random(7 + gated)  # noqa: S311 - a seeded test sequence, not a secret
    matched = {"now": False}
    if gated:  # a reader that comes and goes, on the gate's own clock (seconds)
        for gw in (pair.hot, pair.cold):
            gw._inbound[0].gate = MatchGate(lambda: matched["now"], hold_s=0.05,
                                            settle_s=0.03, latest_only=True,
                                            clock=lambda: pair.now["mono"] / 1e6)
    took = {"fast": 0}
    real = pair.hot._hot_setpoint

    def counting(ib_: Any, m_: Message) -> bool:
        handled = real(ib_, m_)
        took["fast"] += handled
        return handled

    pair.hot._hot_setpoint = counting  # type: ignore[method-assign,assignment]  # counts, then calls
    hot_ib, cold_ib = pair.hot._inbound[0], pair.cold._inbound[0]
    pos = [0.0, 0.0, -5.0]
    for i in range(1500):
        step = rng.choice([20_000, 20_000, 20_000, 2_000, 150_000])
        for k in pair.now:
            pair.now[k] += step
        if gated and i % 60 == 0:
            matched["now"] = not matched["now"]
        pos = [min(9.5, max(-9.5, pos[0] + rng.gauss(0, 0.1))),
               min(9.5, max(-9.5, pos[1] + rng.gauss(0, 0.1))),
               min(-0.5, max(-19.5, pos[2] + rng.gauss(0, 0.05)))]
        if rng.random() < 0.05:
            pos[0] += rng.choice([-12.0, 2.0, 12.0])  # out of the box, or a jump
        m = _message(rng, pair, pos)
        before = len(pair.rec["hot"].published)
        pair.hot._on_message(hot_ib, m)
        pair.cold._on_message(cold_ib, m)
        assert _state(pair.hot) == _state(pair.cold), (i, m)
        assert pair.rec["hot"].published == pair.rec["cold"].published, i
        assert pair.rec["hot"].fed == pair.rec["cold"].fed, i
        assert len(pair.rec["hot"].published) - before <= 1
    fast = took["fast"]
    totals = pair.hot._counters.snapshot()[1]
    assert totals["accepted"] > 150  # the fast path's own outcome, many times over
    assert fast > 300
    assert sum(totals.values()) - totals["accepted"] > 100  # and the others, decided alike
