"""The content-key cache: bounded, and fair between senders (docs/envelope-v1.md §5)."""

from __future__ import annotations

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from skyseal.crypto import Receiver, Sender, StaticTrust, allow_all
from skyseal.crypto._keycache import KeyCache
from skyseal.crypto._stream import DEFAULT_KEY_CACHE_SIZE
from tests.conftest import FakeClock, Node, make_node

KE = "fleet/uav1/telemetry/odometry"


def test_lru_within_a_sender_and_bounded() -> None:
    c: KeyCache[str] = KeyCache(3)
    for k in (1, 2, 3):
        c.put(b"a", 1, k, f"a{k}")
    assert c.get(b"a", 1, 1) == "a1"  # 1 is now the most recently used
    c.put(b"a", 1, 4, "a4")
    assert len(c) == 3
    assert c.get(b"a", 1, 2) is None  # the least recently used went
    assert [c.get(b"a", 1, k) for k in (1, 3, 4)] == ["a1", "a3", "a4"]


def test_a_sender_that_holds_the_most_evicts_its_own() -> None:
    c: KeyCache[int] = KeyCache(6)
    for s in (b"a", b"b"):
        c.put(s, 1, 1, 0)
    for epoch in range(2, 1000):  # b opens epoch after epoch
        c.put(b"b", epoch, 1, epoch)
        assert c.get(b"a", 1, 1) == 0
    assert (c.held_by(b"a"), c.held_by(b"b"), len(c)) == (1, 5, 6)
    c.put(b"c", 1, 1, 0)  # a newcomer takes from the largest holder, not from a
    assert (c.held_by(b"a"), c.held_by(b"b"), c.held_by(b"c")) == (1, 4, 1)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(size=st.integers(1, 8),
       ops=st.lists(st.tuples(st.sampled_from(b"abcde"), st.integers(0, 12), st.booleans()),
                    max_size=120))
def test_eviction_only_takes_from_a_largest_holder(
        size: int, ops: list[tuple[int, int, bool]]) -> None:
    c: KeyCache[int] = KeyCache(size)
    model: dict[bytes, set[int]] = {}
    for sender_byte, epoch, is_get in ops:
        sender = bytes([sender_byte])
        if is_get:
            assert (c.get(sender, epoch, 1) is not None) == (epoch in model.get(sender, set()))
            continue
        before = {s: len(keys) for s, keys in model.items()}
        new_key = epoch not in model.get(sender, set())
        c.put(sender, epoch, 1, epoch)
        model.setdefault(sender, set()).add(epoch)
        after = {s: c.held_by(s) for s in model}
        lost = [s for s in model if after[s] < before.get(s, 0) + (s == sender and new_key)]
        assert len(lost) <= 1
        for s in lost:
            # the evicted sender held at least as many keys as anyone else
            assert before.get(s, 0) >= max(before.values())
            model[s] = {e for e in model[s] if c.get(s, e, 1) is not None}
        assert len(c) == sum(after.values()) <= size
        model = {s: keys for s, keys in model.items() if keys}


def _fleet(n: int, clock: FakeClock, uav: Node, *, key_cache_size: int | None
           ) -> tuple[list[Sender], Receiver]:
    nodes = [make_node(f"n{i}", "uav") for i in range(n)]
    kw = {} if key_cache_size is None else {"key_cache_size": key_cache_size}
    rcv = Receiver(trust=StaticTrust(x.peer() for x in nodes), authorize=allow_all, clock=clock,
                   decryption_key=uav.decryption, started_at_us=clock(), **kw)
    senders = [Sender(x.signing, clock=clock, recipients=[uav.decryption.public()])
               for x in nodes]
    return senders, rcv


def _round(senders: list[Sender], rcv: Receiver, *, include_key: bool) -> None:
    for s in senders:
        env = s.seal(b"odom", keyexpr=KE, include_key=include_key)
        assert rcv.open(env, keyexpr=KE).payload == b"odom"


def test_300_streams_unwrap_once_each() -> None:
    """The issue's cliff: 300 streams did one HPKE unwrap per message with 256 keys."""
    clock, uav = FakeClock(), make_node("uav1", "uav")
    for size in (512, None):  # an explicit size, and the default
        senders, rcv = _fleet(300, clock, uav, key_cache_size=size)
        for _ in range(3):  # every message carries its key block: a miss would unwrap it
            _round(senders, rcv, include_key=True)
        _round(senders, rcv, include_key=False)  # and none is UNKNOWN_KEY without one
        assert rcv.unwraps == 300
    assert DEFAULT_KEY_CACHE_SIZE >= 300


def test_an_insider_cycling_keys_does_not_evict_other_senders() -> None:
    clock, uav = FakeClock(), make_node("uav1", "uav")
    senders, rcv = _fleet(6, clock, uav, key_cache_size=16)
    _round(senders, rcv, include_key=True)
    assert rcv.unwraps == 6
    insider = make_node("insider", "uav")
    rcv._trust.add(insider.peer())  # type: ignore[attr-defined]  # StaticTrust, built above
    for i in range(200):  # epoch after epoch, and key after key inside an epoch
        s = Sender(insider.signing, clock=clock, recipients=[uav.decryption.public()])
        for _ in range(1 + i % 3):
            clock.now += 1  # past the floor of the epochs the replay guard let go
            rcv.open(s.seal(b"spam", keyexpr=KE), keyexpr=KE)
            s.rotate()
    insider_unwraps = rcv.unwraps - 6
    assert insider_unwraps == sum(1 + i % 3 for i in range(200))
    # everyone else's keys are all still there: no unwrap, and no UNKNOWN_KEY
    _round(senders, rcv, include_key=False)
    _round(senders, rcv, include_key=True)
    assert rcv.unwraps == 6 + insider_unwraps
