"""The secure transport's pure parts, without Zenoh: holding, fan-out, alerts, metrics
(and one check, on a single local session, that node options reach the receiver)."""

from __future__ import annotations

import json
import threading
import time
from typing import TYPE_CHECKING

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skyseal.crypto import Opened as _Opened
from skyseal.crypto import Peer, Reason, SigningKey, Suite, suite_by_name
from skyseal.transport import (
    COUNTERS,
    Metrics,
    NodeOptions,
    SteadyClock,
    TransportConfigError,
    alerts_keyexpr,
    key_keyexpr,
    metrics_keyexpr,
)
from skyseal.transport._core import sender_id_of as _sender_id_of
from skyseal.transport._fanout import FanOut
from skyseal.transport._hold import Held, HoldBook
from skyseal.transport._metrics import Alert, AlertBuffer

if TYPE_CHECKING:
    from conftest import Members, Net, Nodes


class Tick:
    """A monotonic clock that moves only when told to (seconds)."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def held(keyexpr: str = "k", since: float = 100.0, reason: Reason = Reason.UNKNOWN_KEY,
         sub: int = 1) -> Held:
    return Held(sub, keyexpr, b"data", since, reason)


def opened(seq: int = 1, ctype: str = "", suite: Suite | None = None) -> _Opened:
    peer = Peer(name="gcs1", role="gcs", verify_key=SigningKey.generate().public())
    return _Opened(payload=b"p", sender=peer, keyexpr="k", content_type=ctype,
                   suite=suite or suite_by_name("ed25519"), epoch=1, seq=seq, timestamp_us=1)


# --- header parsing and key expressions ----------------------------------------------


def test_sender_id_is_read_only_from_a_v1_header() -> None:
    sid = bytes(range(16))
    header = b"SKSL\x01\x01\x01\x00" + sid + bytes(50)
    assert _sender_id_of(header) == sid
    assert _sender_id_of(b"SKSL\x02" + header[5:]) is None  # another version
    assert _sender_id_of(b"XKSL" + header[4:]) is None
    assert _sender_id_of(header[:23]) is None
    assert _sender_id_of(b"") is None


@given(st.binary(max_size=100))
def test_sender_id_parse_never_raises(data: bytes) -> None:
    sid = _sender_id_of(data)
    assert sid is None or len(sid) == 16


def test_skyseal_key_expressions() -> None:
    assert key_keyexpr(b"\x01" * 16, "fleet/uav1/cmd/land") == (
        "@skyseal/key/" + "01" * 16 + "/fleet/uav1/cmd/land")
    assert alerts_keyexpr("uav1") == "@skyseal/alerts/uav1"
    assert metrics_keyexpr("uav1") == "@skyseal/metrics/uav1"


# --- hold book -----------------------------------------------------------------------


def test_key_slot_queries_at_most_every_interval_and_expires() -> None:
    clock = Tick()
    book = HoldBook(ttl=1.0, query_interval=0.25, clock=clock)
    assert book.hold_for_key(b"s", held()) == (True, True)
    assert book.hold_for_key(b"s", held()) == (True, False)
    assert book.requery() == []
    clock.t += 0.3
    assert book.requery() == [(b"s", "k")]
    assert book.hold_for_key(b"s", held(since=clock.t)) == (True, False)
    assert book.waiting_for_key(b"s", "k")
    clock.t += 0.8
    gone = book.expired()
    assert len(gone) == 2
    assert len(book) == 1
    clock.t += 0.3
    assert len(book.expired()) == 1
    assert not book.waiting_for_key(b"s", "k")


def test_emptied_key_slot_does_not_bypass_the_query_interval() -> None:
    clock = Tick()
    book = HoldBook(query_interval=0.25, clock=clock)
    assert book.hold_for_key(b"s", held()) == (True, True)
    assert len(book.take_key(b"s", "k")) == 1
    assert book.hold_for_key(b"s", held()) == (True, False)  # asked 0 s ago
    clock.t += 0.25
    assert book.requery() == [(b"s", "k")]


def test_key_slots_and_samples_are_bounded() -> None:
    book = HoldBook(per_slot=2, max_key_slots=2, clock=Tick())
    assert book.hold_for_key(b"a", held())[0]
    assert book.hold_for_key(b"a", held())[0]
    assert book.hold_for_key(b"a", held()) == (False, False)
    assert book.hold_for_key(b"b", held())[0]
    assert book.hold_for_key(b"c", held()) == (False, False)
    assert [h.keyexpr for h in book.take_key(b"a", "k")] == ["k", "k"]
    assert book.take_key(b"a", "k") == []


def test_sender_look_up_once_per_interval_per_id() -> None:
    clock = Tick()
    book = HoldBook(sender_interval=1.0, clock=clock)
    item = held(reason=Reason.UNKNOWN_SENDER)
    assert book.hold_for_sender(b"x", item) == (True, True)
    assert book.hold_for_sender(b"x", item) == (True, False)  # pending: held, no new call
    assert len(book.take_sender(b"x")) == 2
    assert book.hold_for_sender(b"x", item) == (False, False)  # the answer was just no
    clock.t += 1.0
    assert book.hold_for_sender(b"x", item) == (True, True)


def test_sender_look_ups_are_bounded_for_random_ids() -> None:
    clock = Tick()
    book = HoldBook(max_sender_slots=8, hook_rate=10.0, clock=clock)
    item = held(reason=Reason.UNKNOWN_SENDER)
    calls = [book.hold_for_sender(bytes([i]) * 16, item)[1] for i in range(100)]
    assert sum(calls) == 8  # the pending bound
    for i in range(100):
        book.take_sender(bytes([i]) * 16)
    calls = [book.hold_for_sender(bytes([i]) * 16 + b"!", item)[1] for i in range(100)]
    assert sum(calls) == 2  # the remaining global budget of this second
    for i in range(100):
        book.take_sender(bytes([i]) * 16 + b"!")
    clock.t += 0.5
    calls = [book.hold_for_sender(bytes([i]) * 17, item)[1] for i in range(100)]
    assert sum(calls) == 5  # 10 per second


def test_sender_slot_outlives_its_expired_samples() -> None:
    clock = Tick()
    book = HoldBook(ttl=1.0, max_sender_slots=1, clock=clock)
    assert book.hold_for_sender(b"x", held(reason=Reason.UNKNOWN_SENDER))[1]
    clock.t += 2.0
    assert len(book.expired()) == 1
    # the look-up is still running: the slot still counts against the bound
    assert book.hold_for_sender(b"y", held(reason=Reason.UNKNOWN_SENDER)) == (False, False)
    assert book.take_sender(b"x") == []


def test_streams_name_every_held_sample() -> None:
    book = HoldBook(ttl=1.0, clock=lambda: 100.0)
    assert book.streams() == []
    book.hold_for_key(b"s" * 16, held("a/b"))
    book.hold_for_key(b"s" * 16, held("a/b"))
    book.hold_for_sender(b"t" * 16, Held(7, "a/c", b"x", 100.0, Reason.UNKNOWN_SENDER))
    assert sorted(book.streams()) == [(1, b"s" * 16, "a/b"), (1, b"s" * 16, "a/b"),
                                      (7, b"t" * 16, "a/c")]
    book.take_key(b"s" * 16, "a/b")
    assert book.streams() == [(7, b"t" * 16, "a/c")]


def test_next_deadline() -> None:
    clock = Tick()
    book = HoldBook(ttl=1.0, query_interval=0.25, clock=clock)
    assert book.next_deadline() is None
    book.hold_for_key(b"s", held(since=clock.t))
    assert book.next_deadline() == pytest.approx(clock.t + 0.25)
    book.hold_for_sender(b"x", held(since=clock.t - 0.9, reason=Reason.UNKNOWN_SENDER))
    assert book.next_deadline() == pytest.approx(clock.t + 0.1)


@settings(max_examples=50, deadline=None)  # bounds, not timing
@given(st.lists(st.tuples(st.integers(0, 20), st.booleans(), st.floats(0, 0.5)), max_size=200))
def test_hold_book_never_exceeds_its_bounds(ops: list[tuple[int, bool, float]]) -> None:
    clock = Tick()
    book = HoldBook(per_slot=4, max_key_slots=3, max_sender_slots=2, clock=clock)
    for who, for_key, dt in ops:
        clock.t += dt
        sid = bytes([who]) * 16
        if for_key:
            book.hold_for_key(sid, held(since=clock.t))
        else:
            book.hold_for_sender(sid, held(since=clock.t, reason=Reason.UNKNOWN_SENDER))
        book.expired()
        assert len(book) <= 3 * 4 + 2 * 4


# --- fan-out ---------------------------------------------------------------------------


def test_fan_out_delivers_each_pending_copy_once_then_calls_the_rest_replays() -> None:
    clock = Tick()
    fan = FanOut(ttl=2.5, clock=clock)
    o = opened()
    assert fan.claim(b"d", 1) == (False, None)
    fan.add(b"d", o, {2, 3})
    assert fan.claim(b"d", 1) == (True, None)  # had it already: a replay
    assert fan.claim(b"d", 2) == (True, o)
    assert fan.claim(b"d", 2) == (True, None)
    assert fan.claim(b"d", 4) == (True, None)  # declared later: a replay too
    assert fan.claim(b"d", 3) == (True, o)
    assert len(fan) == 0  # all copies out: the receiver's replay window takes over
    assert fan.claim(b"d", 3) == (False, None)


def test_fan_out_entries_expire_and_are_bounded() -> None:
    clock = Tick()
    fan = FanOut(ttl=1.0, max_entries=2, clock=clock)
    fan.add(b"a", opened(), {2})
    fan.add(b"b", opened(), {2})
    fan.add(b"c", opened(), {2})
    assert fan.claim(b"a", 2) == (False, None)
    clock.t += 1.5
    assert fan.claim(b"b", 2) == (False, None)
    fan.add(b"x", opened(), set())
    assert len(fan) == 0


# --- alerts and metrics ------------------------------------------------------------------


def test_alert_buffer_aggregates_and_rate_limits() -> None:
    clock = Tick()
    buf = AlertBuffer(rate=5.0, burst=5, max_keys=64, clock=clock)
    for i in range(10):
        for _ in range(3):
            buf.add("malformed", f"k{i}", fold="k/**")
    first = buf.take()
    assert [a.count for a in first] == [3] * 5
    assert len(buf) == 5
    assert buf.take() == []
    clock.t += 0.4
    assert len(buf.take()) == 2
    clock.t += 10
    assert len(buf.take()) == 3
    assert buf.take() == []


def test_alert_buffer_folds_when_full() -> None:
    buf = AlertBuffer(max_keys=2, clock=Tick())
    for i in range(10):
        buf.add("replayed", f"k{i}", fold="k/**")
    assert len(buf) == 3
    alerts = buf.take()
    assert Alert("replayed", "k/**", 8) in alerts
    assert alerts[0].to_json_dict() == {"reason": "replayed", "keyexpr": "k0", "count": 1}


@settings(deadline=None)  # counts, not timing: a loaded CI machine must not fail it
@given(st.lists(st.tuples(st.sampled_from(list(Reason)), st.integers(0, 200)), max_size=300))
def test_alert_counts_are_conserved(events: list[tuple[Reason, int]]) -> None:
    clock = Tick()
    buf = AlertBuffer(max_keys=16, clock=clock)
    for reason, key in events:
        buf.add(reason.value, f"k{key}", fold="**")
    total = 0
    for _ in range(400):
        clock.t += 1.0
        total += sum(a.count for a in buf.take())
    assert total == len(events)
    assert len(buf) == 0


def test_metrics_snapshot_is_complete_json_and_thread_safe() -> None:
    m = Metrics()
    snap = m.snapshot()
    assert set(snap) == {*COUNTERS, "rejected"}
    assert set(snap["rejected"]) == {r.value for r in Reason}
    json.dumps(snap)

    def work() -> None:
        for _ in range(2000):
            m.add("accepted")
            m.reject(Reason.REPLAYED)

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert m.get("accepted") == 8000
    assert m.rejected(Reason.REPLAYED) == 8000
    with pytest.raises(KeyError):
        m.add("no_such_counter")


def test_node_options() -> None:
    assert NodeOptions.from_dict({"metrics_period": 0, "alerts": False}).metrics_period == 0
    for bad in ({"hold_seconds": 0}, {"queue_size": 0}, {"metrics_period": -1},
                {"alerts": "yes"}, {"max_age_seconds": True}, {"nope": 1},
                {"key_cache_size": 0}, {"key_cache_size": True}, {"key_cache_size": 2.5}):
        with pytest.raises(TransportConfigError):
            NodeOptions.from_dict(bad)
    assert NodeOptions().key_cache_size == 1024
    assert NodeOptions.from_dict({"key_cache_size": 4096}).key_cache_size == 4096


def test_new_node_options_are_checked() -> None:
    opts = NodeOptions.from_dict({"max_payload": 4096, "unverified_rate": 50,
                                  "unverified_queue": 16,
                                  "realtime_keyexprs": ["fleet/*/cmd/**", "ops/**"]})
    assert (opts.max_payload, opts.unverified_rate, opts.unverified_queue) == (4096, 50, 16)
    assert opts.realtime_keyexprs == ("fleet/*/cmd/**", "ops/**")  # a TOML list is fine
    for bad in ({"max_payload": -1}, {"max_payload": 2**31}, {"max_payload": True},
                {"unverified_rate": 0}, {"unverified_queue": 0},
                {"realtime_keyexprs": "fleet/**"}, {"realtime_keyexprs": ["a/$*"]}):
        with pytest.raises(TransportConfigError):
            NodeOptions.from_dict(bad)


def test_publishers_on_command_keys_default_to_real_time(members: Members, net: Net,
                                                          nodes: Nodes) -> None:
    session, _ = net.listener()
    gcs = nodes.node(session, members.gcs, options=NodeOptions(alerts=False,
                                                               metrics_period=0))
    assert gcs.publisher("fleet/uav1/cmd/trajectory_setpoint").priority == "real_time"
    uav = nodes.node(session, members.uav, options=NodeOptions(alerts=False,
                                                               metrics_period=0))
    tele = uav.publisher("fleet/uav1/telemetry/odom")
    assert (tele.priority, tele.express) == ("data", True)
    slow = uav.publisher("fleet/uav1/telemetry/log", priority="background", express=False)
    assert (slow.priority, slow.express) == ("background", False)
    with pytest.raises(TransportConfigError, match="priority"):
        uav.publisher("fleet/uav1/telemetry/x", priority="urgent")


def test_key_cache_size_reaches_the_receiver(members: Members, net: Net, nodes: Nodes) -> None:
    session, _ = net.listener()
    node = nodes.node(session, members.uav, options=NodeOptions(
        key_cache_size=7, alerts=False, metrics_period=0))
    assert node._core.receiver._key_cache.size == 7


# --- the node's clock ------------------------------------------------------------------


def test_steady_clock_does_not_follow_wall_clock_steps(monkeypatch: pytest.MonkeyPatch) -> None:
    """A spoofed GNSS time (or an operator's ``date``) steps the wall clock forward and
    back: the node's clock, and so its freshness windows, do not move with it."""
    wall = [1_800_000_000 * 10**9]
    mono = [5 * 10**9]
    monkeypatch.setattr(time, "time_ns", lambda: wall[0])
    monkeypatch.setattr(time, "monotonic_ns", lambda: mono[0])
    clock = SteadyClock()
    assert clock() == 1_800_000_000 * 10**6
    mono[0] += 1_500_000  # 1.5 ms pass
    wall[0] += 1_500_000 + 5 * 10**9  # ... and the wall clock steps 5 s ahead
    assert clock() == 1_800_000_000 * 10**6 + 1_500
    assert clock.step_us() == 5_000_000
    wall[0] -= 10 * 10**9  # then 5 s behind
    assert clock() == 1_800_000_000 * 10**6 + 1_500
    assert clock.step_us() == -5_000_000
