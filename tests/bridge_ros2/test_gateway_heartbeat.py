"""The offboard heartbeat starts with verified setpoints and stops within 100 ms after them.

Timing bounds, and why they hold on a loaded two-core machine:

- *Gateway side*: the heartbeat thread checks "last setpoint at most
  ``timeout`` ago" immediately before each publish, so the decision to send
  the last ``OffboardControlMode`` is made no later than ``timeout`` after the
  last forwarded setpoint. The message is stamped (gateway ROS clock) a few
  statements later; the setpoints are sent with ``timestamp = 0`` so the
  gateway stamps them with the same clock. Margin: 20 ms, for the heartbeat
  thread being preempted between the check and the stamp (a CFS time slice on
  a busy two-core machine is a few ms; we allow several).
- *Receiver side* (what PX4 would see): the same gap measured at the PX4
  stand-in adds DDS delivery and the stand-in's executor wake-ups, which a
  loaded scheduler delays by tens of milliseconds per sample. Margin: 100 ms
  on top of the 100 ms timeout; PX4's own offboard-loss timeout
  (COM_OF_LOSS_T, 1 s by default) is far above either.
- *Rate while active*: 20 Hz configured; we require at least 10 Hz on average,
  no gap above 150 ms between the gateway's stamps (a 50 ms period plus a
  missed wake-up) and none above 250 ms at the receiver.
"""

from __future__ import annotations

import itertools
import math
import threading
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
    listener,
    ros_context,
    ros_env,
    setpoint_cdr,
    wait_for,
)

from skyseal.bridge_ros2 import Gateway, GatewayConfig, message_type
from skyseal.bridge_ros2._heartbeat import ControlFlags, OffboardHeartbeat
from skyseal.keyring import Fleet
from skyseal.transport import NodeOptions, SecureNode, SecurePublisher, Session

pytestmark = pytest.mark.ros

SP_TOPIC = "/fmu/in/trajectory_setpoint"
HB_TOPIC = "/fmu/in/offboard_control_mode"
TIMEOUT_S = 0.100
STAMP_MARGIN_S = 0.020
DELIVERY_MARGIN_S = 0.100
MAX_GAP_S = 0.150
MAX_RX_GAP_S = 0.250
POSITION = ControlFlags(position=True)
VELOCITY = ControlFlags(velocity=True)


# --- the heartbeat alone (no ROS) -------------------------------------------------------


class Beats:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.beats: list[tuple[float, ControlFlags]] = []

    def __call__(self, flags: ControlFlags) -> None:
        with self.lock:
            self.beats.append((time.monotonic(), flags))

    def all(self) -> list[tuple[float, ControlFlags]]:
        with self.lock:
            return list(self.beats)


def stream(hb: OffboardHeartbeat, flags: ControlFlags, seconds: float,
           period: float = 0.02) -> float:
    """Feed ``flags`` every ``period`` for ``seconds``; returns the time of the last feed."""
    end = time.monotonic() + seconds
    last = time.monotonic()
    while time.monotonic() < end:
        hb.feed(flags)
        last = time.monotonic()
        time.sleep(period)
    return last


def test_no_heartbeat_without_setpoints() -> None:
    beats = Beats()
    with OffboardHeartbeat(beats, rate_hz=20, timeout_s=TIMEOUT_S, name="t") as hb:
        assert not wait_for(beats.all, timeout=0.3)
        assert not hb.active


def test_heartbeat_follows_setpoints_and_stops_after_the_timeout() -> None:
    beats = Beats()
    with OffboardHeartbeat(beats, rate_hz=20, timeout_s=TIMEOUT_S, name="t") as hb:
        start = time.monotonic()
        last_feed = stream(hb, POSITION, 0.5)
        assert wait_for(lambda: not hb.active, timeout=1.0)
        assert not wait_for(lambda: beats.all()[-1][0] > last_feed + TIMEOUT_S, timeout=0.3)
        got = beats.all()
        assert got[0][0] - start < 0.08  # the first one at once (no waiting for a tick)
        assert got[-1][0] - last_feed <= TIMEOUT_S + STAMP_MARGIN_S
        active = [t for t, _ in got if t <= last_feed]
        assert len(active) / (last_feed - start) >= 10
        assert max(b - a for a, b in itertools.pairwise(active)) <= MAX_GAP_S
        assert {f for _, f in got} == {POSITION}
        assert hb.sent == len(got)


def test_changed_flags_are_published_at_once_and_it_restarts() -> None:
    beats = Beats()
    with OffboardHeartbeat(beats, rate_hz=10, timeout_s=0.2, name="t") as hb:
        hb.feed(POSITION)
        assert wait_for(lambda: len(beats.all()) == 1, timeout=1.0)
        switched = time.monotonic()
        hb.feed(VELOCITY)
        assert wait_for(lambda: beats.all()[-1][1] == VELOCITY, timeout=1.0)
        assert beats.all()[-1][0] - switched < 0.08  # not a whole 100 ms period later
        assert wait_for(lambda: not hb.active, timeout=1.0)
        n = len(beats.all())
        hb.feed(POSITION)  # a new stream: at once again
        assert wait_for(lambda: len(beats.all()) == n + 1, timeout=0.08)


def test_publish_errors_are_counted_and_it_keeps_going() -> None:
    calls: list[float] = []

    def failing(flags: ControlFlags) -> None:
        calls.append(time.monotonic())
        raise RuntimeError("publisher gone")

    with OffboardHeartbeat(failing, rate_hz=50, timeout_s=0.1, name="t") as hb:
        stream(hb, POSITION, 0.2)
        assert wait_for(lambda: hb.errors >= 3, timeout=1.0)
        assert hb.sent == 0


def test_close_stops_the_thread_and_later_feeds_do_nothing() -> None:
    beats = Beats()
    hb = OffboardHeartbeat(beats, rate_hz=20, timeout_s=TIMEOUT_S, name="closing")
    hb.feed(POSITION)
    hb.close()
    n = len(beats.all())
    hb.feed(POSITION)
    assert not wait_for(lambda: len(beats.all()) > n, timeout=0.2)
    assert not [t for t in threading.enumerate() if t.name == "skyseal-gw-heartbeat-closing"]


# --- through the gateway, on real ROS 2 ---------------------------------------------------

CONFIG = f"""
[heartbeat]
rate_hz = 20
timeout_ms = {TIMEOUT_S * 1000:.0f}

[gateway]
metrics_period_s = 0

[[route]]
name = "setpoint"
direction = "inbound"
keyexpr = "fleet/${{name}}/cmd/trajectory_setpoint"
topic = "{SP_TOPIC}"
type = "{SETPOINT}"
roles = ["gcs"]
[route.safety]
geofence_min = [-10, -10, -20]
geofence_max = [10, 10, 0]
max_speed = 5.0
"""


@dataclass
class Link:
    gateway: Gateway
    px4: Px4Side
    pub: SecurePublisher


@pytest.fixture
def link(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Link]:
    ros_env(monkeypatch, str(tmp_path / "ros_log"))
    fleet = Fleet.create(name="heartbeat-test")
    gcs, uav = fleet.enroll("gcs1", role="gcs"), fleet.enroll("uav1", role="uav")
    fleet.set_policy(GRANTS)
    domain = domain_id()
    gw_ctx, px4_ctx = ros_context(domain), ros_context(domain)
    sessions: list[Session] = []
    closers = []
    try:
        drone, endpoint = listener(sessions)
        ground = connector(sessions, endpoint)
        # one in-memory fleet and no key service: the nodes opt out explicitly
        quiet = NodeOptions(alerts=False, metrics_period=0, static_trust=True)
        node = SecureNode(drone, uav, fleet.trust, fleet.authorizer, policies=fleet.policies,
                          options=quiet)
        closers.append(node.close)
        ground_node = SecureNode(ground, gcs, fleet.trust, fleet.authorizer,
                                 policies=fleet.policies, options=quiet)
        closers.append(ground_node.close)
        px4 = Px4Side(px4_ctx)
        px4.listen(SP_TOPIC, SETPOINT)
        px4.listen(HB_TOPIC, OFFBOARD)
        px4.start()
        closers.append(px4.close)
        gateway = Gateway(node, GatewayConfig.from_text(CONFIG), context=gw_ctx)
        closers.append(gateway.close)
        pub = ground_node.publisher("fleet/uav1/cmd/trajectory_setpoint",
                                    content_type=message_type(SETPOINT).content_type,
                                    block=True)
        yield Link(gateway=gateway, px4=px4, pub=pub)
    finally:
        for close in reversed(closers):
            close()
        for s in reversed(sessions):
            s.close()
        gw_ctx.try_shutdown()
        px4_ctx.try_shutdown()


def test_heartbeat_starts_with_setpoints_and_stops_within_100_ms(link: Link) -> None:
    px4 = link.px4
    # the DDS match and Zenoh route come up while we prove no heartbeat is sent on its own
    assert not wait_for(lambda: px4.messages(HB_TOPIC), timeout=0.5)
    assert not link.gateway.heartbeat_active

    position = setpoint_cdr(position=[1.0, 2.0, -3.0], yaw=0.5)
    assert keep_sending(lambda: link.pub.put(position), lambda: px4.messages(SP_TOPIC))
    assert wait_for(lambda: px4.messages(HB_TOPIC))
    first_hb = px4.messages(HB_TOPIC)[0][1]
    assert (first_hb.position, first_hb.velocity) == (True, False)

    # a steady 50 Hz stream for one second
    streamed_from = time.monotonic()
    end = streamed_from + 1.0
    while time.monotonic() < end:
        link.pub.put(position)
        time.sleep(0.02)
    # then velocity-only setpoints: the flags follow the controlled fields
    velocity = setpoint_cdr(velocity=[1.0, 0.0, 0.0], yaw=0.25)
    end = time.monotonic() + 0.3
    while time.monotonic() < end:
        link.pub.put(velocity)
        time.sleep(0.02)
    stopped_at = time.monotonic()
    assert link.gateway.heartbeat_active

    # stopped: wait until it goes quiet, then that it stays quiet
    assert wait_for(lambda: not link.gateway.heartbeat_active, timeout=1.0)
    assert wait_for(lambda: px4.messages(HB_TOPIC)[-1][1].velocity, timeout=1.0)
    assert not wait_for(lambda: px4.messages(HB_TOPIC)[-1][0] > stopped_at + 0.3,
                        timeout=0.5), "heartbeat went on after the setpoints stopped"

    setpoints = [m for _, m in px4.messages(SP_TOPIC)]
    beats = px4.messages(HB_TOPIC)
    last_sp = max(int(m.timestamp) for m in setpoints)          # gateway's stamp, µs
    last_hb = max(int(m.timestamp) for _, m in beats)           # gateway's stamp, µs
    assert last_hb - last_sp <= (TIMEOUT_S + STAMP_MARGIN_S) * 1e6, (last_hb - last_sp)
    sp_rx = max(t for t, _ in px4.messages(SP_TOPIC))
    hb_rx = max(t for t, _ in beats)
    assert hb_rx - sp_rx <= TIMEOUT_S + DELIVERY_MARGIN_S, hb_rx - sp_rx

    during = [t for t, _ in beats if streamed_from <= t <= stopped_at]
    assert len(during) / (stopped_at - streamed_from) >= 10
    assert max(b - a for a, b in itertools.pairwise(during)) <= MAX_RX_GAP_S
    stamps = [int(m.timestamp) / 1e6 for t, m in beats if streamed_from <= t <= stopped_at]
    assert max(b - a for a, b in itertools.pairwise(stamps)) <= MAX_GAP_S
    last = beats[-1][1]
    assert (last.position, last.velocity, last.acceleration) == (False, True, False)
    assert all(not math.isnan(float(m.timestamp)) for _, m in beats)
    snap = link.gateway.snapshot()["heartbeat"]
    assert snap["sent"] >= len(beats)
    assert snap["active"] is False


def test_rejected_setpoints_do_not_keep_the_heartbeat_alive(link: Link) -> None:
    px4 = link.px4
    good = setpoint_cdr(position=[0.0, 0.0, -1.0], yaw=0.125)
    assert keep_sending(lambda: link.pub.put(good), lambda: px4.messages(HB_TOPIC))
    outside = setpoint_cdr(position=[50.0, 0.0, -1.0], yaw=0.375)
    rejected = link.gateway.count("setpoint", "rejected_geofence")
    sent_at = time.monotonic()
    end = sent_at + 0.5
    while time.monotonic() < end:  # a steady stream, every one outside the fence
        link.pub.put(outside)
        time.sleep(0.02)
    assert link.gateway.count("setpoint", "rejected_geofence") > rejected + 10
    assert not link.gateway.heartbeat_active
    beats = px4.messages(HB_TOPIC)
    assert beats[-1][0] - sent_at <= TIMEOUT_S + DELIVERY_MARGIN_S
