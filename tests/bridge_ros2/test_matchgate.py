"""MatchGate: an inbound ROS route publishes only once its writer has a settled reader.

Pure: a fake clock and a ``matched`` flag stand in for rclpy's
``get_subscription_count()``; ``send`` records what would be published.
"""

from __future__ import annotations

import pytest

from skyseal.bridge_ros2 import GatewayConfig, GatewayConfigError, Route
from skyseal.bridge_ros2._matchgate import MatchGate
from skyseal.bridge_ros2._safety import Decision


class Rig:
    def __init__(self, *, hold_s: float = 0.5, settle_s: float = 0.5, capacity: int = 256
                 ) -> None:
        self.now = 100.0
        self.matched = False
        self.sent: list[int] = []
        self.gate = MatchGate(lambda: self.matched, hold_s=hold_s, settle_s=settle_s,
                              capacity=capacity, clock=lambda: self.now)

    def send(self, i: int, decision: str = Decision.ACCEPTED) -> list[str | None]:
        def publish() -> str | None:
            self.sent.append(i)
            return decision
        return self.gate.submit(publish)


def test_nothing_is_published_before_a_reader_and_everything_is_held() -> None:
    r = Rig()
    assert [r.send(i) for i in range(3)] == [[Decision.HELD]] * 3
    assert r.sent == []
    assert r.gate.holding == 3
    assert r.gate.held_total == 3
    assert not r.gate.open


def test_a_reader_must_settle_then_the_held_go_first_in_order() -> None:
    r = Rig()
    r.send(0)
    r.now += 0.1
    r.send(1, Decision.CLAMPED)
    r.matched = True
    # matched just now: not settled (Fast DDS loses samples here)
    assert r.send(2) == [Decision.HELD]
    r.now += 0.2
    assert r.send(3) == [Decision.HELD]
    r.now += 0.31  # matched for 0.51 s; entry 0 waited 0.61 s (> hold), 1 0.51, 2 0.51
    assert r.send(4) == [Decision.NOT_MATCHED, Decision.NOT_MATCHED, Decision.NOT_MATCHED,
                         Decision.ACCEPTED, Decision.ACCEPTED]
    assert r.sent == [3, 4]
    assert r.gate.holding == 0
    assert r.send(5) == [Decision.ACCEPTED]  # open now: straight through
    assert r.sent == [3, 4, 5]


def test_the_ticker_releases_or_expires_without_new_messages() -> None:
    r = Rig()
    r.send(0)
    r.now += 0.6
    assert r.gate.poll() == [Decision.NOT_MATCHED]  # nobody matched within hold_s
    r.send(1)
    r.matched = True
    assert r.gate.poll() == []  # matched now, settling
    r.now += 0.5
    assert r.gate.poll() == [Decision.ACCEPTED]
    assert r.sent == [1]


def test_a_reader_that_goes_away_closes_the_gate_again() -> None:
    r = Rig(settle_s=0.25)
    r.matched = True
    assert r.send(0) == [Decision.HELD]  # the first sight of the reader starts the settle clock
    r.now += 0.25
    assert r.send(1) == [Decision.ACCEPTED, Decision.ACCEPTED]
    r.matched = False  # the vehicle's participant went away
    assert r.send(2) == [Decision.HELD]
    r.matched = True
    assert r.gate.poll() == []  # seen again: settling from the start
    r.now += 0.125
    assert r.send(3) == [Decision.HELD]
    r.now += 0.125
    assert r.send(4) == [Decision.ACCEPTED, Decision.ACCEPTED, Decision.ACCEPTED]
    assert r.sent == [0, 1, 2, 3, 4]


def test_the_hold_is_bounded_oldest_first() -> None:
    r = Rig(capacity=2, settle_s=0.4)
    assert r.send(0) == [Decision.HELD]
    assert r.send(1) == [Decision.HELD]
    assert r.send(2) == [Decision.NOT_MATCHED, Decision.HELD]
    r.matched = True
    assert r.gate.poll() == []  # seen matched (the ticker looks every 0.2 s), settling
    r.now += 0.45
    assert r.send(3) == [Decision.ACCEPTED, Decision.ACCEPTED, Decision.ACCEPTED]
    assert r.sent == [1, 2, 3]


def test_closing_sends_count_nothing_and_drop_all_forgets() -> None:
    r = Rig(settle_s=0.0)
    r.send(0)
    assert r.gate.drop_all() == 1
    r.matched = True
    assert r.gate.submit(lambda: None) == [None]  # the gateway was closing
    assert r.sent == []


def test_without_settle_a_matched_reader_is_enough() -> None:
    r = Rig(settle_s=0.0)
    r.matched = True
    assert r.send(0) == [Decision.ACCEPTED]


@pytest.mark.parametrize("kw", [{"hold_s": -1.0}, {"settle_s": -0.1}, {"capacity": 0}])
def test_bad_arguments(kw: dict[str, float]) -> None:
    args = {"hold_s": 0.5, "settle_s": 0.5, "capacity": 4, **kw}
    with pytest.raises(ValueError, match="hold_s"):
        MatchGate(lambda: True, **args)  # type: ignore[arg-type]  # floats and an int


def test_latest_only_holds_the_newest_and_a_new_one_supersedes_it() -> None:
    """Setpoints: each supersedes the last, and a KEEP_LAST 1 reader would keep only
    the last of a burst anyway."""
    r = Rig(settle_s=0.25)
    r.gate = MatchGate(lambda: r.matched, hold_s=0.5, settle_s=0.25, latest_only=True,
                       clock=lambda: r.now)
    assert r.send(0) == [Decision.HELD]
    assert r.send(1) == [Decision.NOT_MATCHED, Decision.HELD]  # 0 superseded by 1
    r.matched = True
    assert r.gate.poll() == []
    r.now += 0.25
    # 1 superseded by 2: never a burst
    assert r.send(2) == [Decision.NOT_MATCHED, Decision.ACCEPTED]
    assert r.sent == [2]
    assert r.send(3) == [Decision.ACCEPTED]
    r.matched = False
    assert r.send(4) == [Decision.HELD]
    r.matched = True
    assert r.gate.poll() == []
    r.now += 0.25
    assert r.gate.poll() == [Decision.ACCEPTED]  # no newer one came: the held one goes out
    assert r.sent[-1] == 4


# --- the route keys --------------------------------------------------------------------

ROUTE = """
[[route]]
direction = "inbound"
keyexpr = "fleet/${name}/cmd/trajectory_setpoint"
topic = "/fmu/in/trajectory_setpoint"
type = "px4_msgs/msg/TrajectorySetpoint"
roles = ["gcs"]
EXTRA
[route.safety]
geofence_min = [-10, -10, -20]
geofence_max = [10, 10, 0]
max_speed = 5
"""


def route(extra: str = "") -> Route:
    (r,) = GatewayConfig.from_text(ROUTE.replace("EXTRA", extra), source="gw.toml").routes
    return r


def test_route_keys_and_defaults() -> None:
    r = route()
    assert (r.match_settle_ms, r.match_hold_ms, r.match_readers) == (500.0, 500.0, 1)
    r = route("match_settle_ms = 0\nmatch_hold_ms = 250\nmatch_readers = 2")
    assert (r.match_settle_ms, r.match_hold_ms, r.match_readers) == (0.0, 250.0, 2)


@pytest.mark.parametrize(("extra", "message"), [
    ("match_settle_ms = -1", "match_settle_ms must be between 0 and 60000"),
    ("match_hold_ms = 1e9", "match_hold_ms must be between 0 and 60000"),
    ("match_readers = 0", "match_readers must be an integer in 1..1000"),
    ("match_readers = 1.5", "must be an integer"),
    ("match_hold_ms = \"soon\"", "must be a number"),
])
def test_route_keys_are_checked_on_their_line(extra: str, message: str) -> None:
    with pytest.raises(GatewayConfigError, match=message) as info:
        route(extra)
    assert "gw.toml:8:" in str(info.value)  # the line of the key


def test_an_open_gate_asks_for_the_reader_count_at_most_every_recheck() -> None:
    """The reader count costs an rclpy call: an open gate asks at most every
    ``recheck_s``; a reader that goes away closes it within that, and a closed gate
    asks on every message (a reader that appears starts its settle time at once)."""
    now = [100.0]
    asked = [0]
    reader = [True]

    def matched() -> bool:
        asked[0] += 1
        return reader[0]

    gate = MatchGate(matched, hold_s=0.5, settle_s=0.0, latest_only=True, recheck_s=0.1,
                     clock=lambda: now[0])
    sent: list[int] = []

    def send(i: int) -> list[Decision | None]:
        def publish() -> Decision:
            sent.append(i)
            return Decision.ACCEPTED
        return gate.submit(publish)

    for i in range(5):  # 50 Hz for 80 ms: one question
        assert send(i) == [Decision.ACCEPTED]
        now[0] += 0.02
    assert asked[0] == 1
    now[0] += 0.02  # 100 ms since it was asked
    assert send(5) == [Decision.ACCEPTED]
    assert asked[0] == 2
    reader[0] = False  # PX4 restarts: within recheck_s the gate still sends
    now[0] += 0.05
    assert send(6) == [Decision.ACCEPTED]
    now[0] += 0.06
    assert send(7) == [Decision.HELD]  # then it closes
    assert send(8) == [Decision.NOT_MATCHED, Decision.HELD]  # asked again: still none
    assert asked[0] == 4
    assert sent == [0, 1, 2, 3, 4, 5, 6]


def test_recheck_zero_asks_on_every_message() -> None:
    asked = [0]

    def matched() -> bool:
        asked[0] += 1
        return True

    gate = MatchGate(matched, hold_s=0.5, settle_s=0.0, clock=lambda: 100.0)
    for _ in range(4):
        gate.submit(lambda: Decision.ACCEPTED)
    assert asked[0] == 4
    with pytest.raises(ValueError, match="recheck_s"):
        MatchGate(matched, hold_s=0.5, settle_s=0.0, recheck_s=-1.0)
