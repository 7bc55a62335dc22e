"""Freshness and replay rules (docs/envelope-v1.md §6)."""

from __future__ import annotations

import pytest

from skyseal.crypto import EnvelopeValueError, Reason, Receiver, Rejected, Sender, allow_all
from skyseal.crypto._replay import ReplayGuard
from tests.conftest import FakeClock, Pair, make_node, make_pair

KE = "fleet/uav1/cmd/setpoint"


def reason(receiver: Receiver, data: bytes) -> Reason:
    with pytest.raises(Rejected) as info:
        receiver.open(data, keyexpr=KE)
    return info.value.reason


def test_immediate_replay(pair: Pair) -> None:
    env = pair.sender.seal(b"arm", keyexpr=KE)
    pair.receiver.open(env, keyexpr=KE)
    assert reason(pair.receiver, env) is Reason.REPLAYED


def test_authentic_sample_over_max_age_is_late_not_stale(clock: FakeClock, pair: Pair) -> None:
    """Spec §6.1: verified, not known to the window, older than max_age: LATE."""
    env = pair.sender.seal(b"arm", keyexpr=KE)
    clock.advance(2.001)
    assert reason(pair.receiver, env) is Reason.LATE
    # recorded in the window: a second copy is a replay and costs no second check
    assert reason(pair.receiver, env) is Reason.REPLAYED
    # it was neither unwrapped nor delivered: the key block it carried is unknown
    assert pair.receiver.unwraps == 0


def test_delayed_replay_of_an_accepted_sample_is_replayed(clock: FakeClock, pair: Pair
                                                          ) -> None:
    env = pair.sender.seal(b"arm", keyexpr=KE)
    pair.receiver.open(env, keyexpr=KE)
    clock.advance(3.0)
    assert reason(pair.receiver, env) is Reason.REPLAYED


def test_over_age_forgery_is_a_bad_signature(clock: FakeClock, pair: Pair) -> None:
    env = pair.sender.seal(b"arm", keyexpr=KE)
    forged = env[:-1] + bytes([env[-1] ^ 1])
    clock.advance(2.5)
    assert reason(pair.receiver, forged) is Reason.BAD_SIGNATURE
    assert reason(pair.receiver, env) is Reason.LATE  # the forgery recorded nothing


def test_late_checks_off_makes_over_age_stale(clock: FakeClock) -> None:
    p = make_pair(clock, late_checks_burst=0)
    env = p.sender.seal(b"arm", keyexpr=KE)
    clock.advance(2.5)
    assert reason(p.receiver, env) is Reason.STALE
    assert reason(p.receiver, env) is Reason.STALE  # nothing recorded


def test_late_budget_per_sender_then_stale(clock: FakeClock) -> None:
    """The per-sender bucket: ``burst`` checks at once, then ``rate`` per second; an
    envelope beyond the budget is STALE unverified (a forgery there too)."""
    p = make_pair(clock, late_checks_burst=4, late_checks_per_second=2.0)
    envs = [p.sender.seal(b"%d" % i, keyexpr=KE) for i in range(8)]
    clock.advance(2.5)
    got = [reason(p.receiver, e) for e in envs[:6]]
    assert got == [Reason.LATE] * 4 + [Reason.STALE] * 2
    forged = envs[6][:-1] + bytes([envs[6][-1] ^ 1])
    assert reason(p.receiver, forged) is Reason.STALE  # no signature spent on it
    clock.advance(0.5)  # one token back (2/s)
    assert reason(p.receiver, envs[6]) is Reason.LATE
    assert reason(p.receiver, envs[7]) is Reason.STALE


def test_one_senders_late_captures_do_not_use_up_anothers_budget(clock: FakeClock) -> None:
    p = make_pair(clock, late_checks_burst=2, late_checks_per_second=0.0)
    other = make_node("gcs2", "gcs")
    p.trust.add(other.peer())
    s2 = Sender(other.signing, clock=clock, recipients=[p.uav.decryption.public()])
    mine = [p.sender.seal(b"a", keyexpr=KE) for _ in range(4)]
    theirs = s2.seal(b"b", keyexpr=KE)
    clock.advance(2.5)
    assert [reason(p.receiver, e) for e in mine] == [Reason.LATE] * 2 + [Reason.STALE] * 2
    assert reason(p.receiver, theirs) is Reason.LATE


def test_late_budget_arguments_are_checked(clock: FakeClock) -> None:
    for kw in ({"late_checks_burst": -1}, {"late_checks_burst": 1.5},
               {"late_checks_per_second": -1.0}, {"late_checks_per_second": float("inf")},
               {"late_checks_burst": True}):
        with pytest.raises(EnvelopeValueError, match="late_checks"):
            make_pair(clock, **kw)


def test_future_timestamp_is_stale_and_stays_spent(clock: FakeClock, pair: Pair) -> None:
    """An authentic envelope from beyond max_skew is STALE, and its replay state is
    committed: once the receiver's clock reaches its timestamp (a sender ahead, or
    the receiver's clock stepped back) a copy is REPLAYED, not a first delivery."""
    clock.advance(0.6)
    env = pair.sender.seal(b"x", keyexpr=KE)
    clock.advance(-0.6)
    assert reason(pair.receiver, env) is Reason.STALE
    clock.advance(0.2)  # now within max_skew (0.5 s)
    assert reason(pair.receiver, env) is Reason.REPLAYED
    # a forgery from the future is never committed: it is a bad signature
    clock.advance(0.6)
    forged = bytearray(pair.sender.seal(b"y", keyexpr=KE))
    forged[-1] ^= 1
    clock.advance(-0.6)
    assert reason(pair.receiver, bytes(forged)) is Reason.BAD_SIGNATURE


def test_replay_after_receiver_restart_is_rejected(clock: FakeClock, pair: Pair) -> None:
    env = pair.sender.seal(b"takeoff", keyexpr=KE)
    pair.receiver.open(env, keyexpr=KE)
    clock.advance(0.1)
    restarted = Receiver(trust=pair.trust, authorize=allow_all, clock=clock,
                         decryption_key=pair.uav.decryption)
    # its replay windows are empty, but the envelope predates its start
    assert reason(restarted, env) is Reason.STALE
    clock.advance(0.51)  # the first max_skew after a start is refused (next test)
    fresh = pair.sender.seal(b"next", keyexpr=KE, include_key=True)
    assert restarted.open(fresh, keyexpr=KE).payload == b"next"


def test_replay_after_restart_from_a_sender_ahead_within_skew(clock: FakeClock,
                                                              pair: Pair) -> None:
    """The review's case: a sender 0.4 s ahead (within max_skew 0.5 s) seals at real
    time t, stamped t + 0.4; the receiver accepts it, restarts at t + 0.1 with empty
    windows, and the capture comes back. Its timestamp is after the restart, so only a
    start that refuses the first max_skew of timestamps stops it."""
    clock.advance(0.4)
    ahead = pair.sender.seal(b"land", keyexpr=KE, include_key=True)
    clock.advance(-0.4)
    assert pair.receiver.open(ahead, keyexpr=KE).payload == b"land"
    clock.advance(0.1)
    restarted = Receiver(trust=pair.trust, authorize=allow_all, clock=clock,
                         decryption_key=pair.uav.decryption)
    assert restarted.started_at_us == clock() + 500_001
    assert reason(restarted, ahead) is Reason.STALE
    clock.advance(0.45)  # the sender, still 0.4 s ahead, is accepted past the start
    clock.advance(0.4)
    later = pair.sender.seal(b"next", keyexpr=KE, include_key=True)
    clock.advance(-0.4)
    assert restarted.open(later, keyexpr=KE).payload == b"next"


def test_reordering_inside_the_window_is_accepted(clock: FakeClock, pair: Pair) -> None:
    envs = [pair.sender.seal(b"%d" % i, keyexpr=KE, include_key=True) for i in range(5)]
    for i in (4, 0, 2, 1, 3):
        assert pair.receiver.open(envs[i], keyexpr=KE).seq == i + 1
    for env in envs:
        assert reason(pair.receiver, env) is Reason.REPLAYED


def test_below_the_window_is_replayed(clock: FakeClock) -> None:
    p = make_pair(clock, replay_window=8)
    old = p.sender.seal(b"old", keyexpr=KE, include_key=True)
    for _ in range(8):
        p.receiver.open(p.sender.seal(b"n", keyexpr=KE, include_key=True), keyexpr=KE)
    assert reason(p.receiver, old) is Reason.REPLAYED  # never seen, but fell out of the window


def test_new_epoch_of_known_sender_is_accepted(clock: FakeClock, pair: Pair) -> None:
    pair.receiver.open(pair.sender.seal(b"a", keyexpr=KE), keyexpr=KE)
    restarted_sender = Sender(pair.gcs.signing, clock=clock,
                              recipients=[pair.uav.decryption.public()])
    assert restarted_sender.epoch != pair.sender.epoch
    env = restarted_sender.seal(b"b", keyexpr=KE)
    assert pair.receiver.open(env, keyexpr=KE).seq == 1
    assert reason(pair.receiver, env) is Reason.REPLAYED


def test_forgery_does_not_advance_the_window(clock: FakeClock, pair: Pair) -> None:
    envs = [pair.sender.seal(b"%d" % i, keyexpr=KE, include_key=True) for i in range(3)]
    forged = envs[2][:-1] + bytes([envs[2][-1] ^ 1])
    assert reason(pair.receiver, forged) is Reason.BAD_SIGNATURE
    assert pair.receiver.open(envs[2], keyexpr=KE).seq == 3
    assert pair.receiver.open(envs[0], keyexpr=KE).seq == 1


def test_guard_window_unit() -> None:
    g = ReplayGuard(window=4)
    s = b"s" * 16
    for seq in (1, 2, 3):
        assert not g.is_replay(s, 7, seq, 100 + seq)
        g.commit(s, 7, seq, 100 + seq)
    assert g.is_replay(s, 7, 2, 500)
    assert not g.is_replay(s, 7, 10, 500)
    g.commit(s, 7, 10, 110)
    assert g.is_replay(s, 7, 6, 500)  # 10 - 6 == 4 == window: out
    assert not g.is_replay(s, 7, 7, 500)


def test_guard_epoch_eviction_sets_a_floor() -> None:
    g = ReplayGuard(window=4, epochs_per_sender=2)
    s = b"s" * 16
    g.commit(s, 1, 1, 1000)
    g.commit(s, 2, 1, 2000)
    g.commit(s, 3, 1, 3000)  # evicts epoch 1, floor becomes 1000
    assert g.is_replay(s, 1, 1, 1000)  # the evicted epoch's replay
    assert g.is_replay(s, 1, 2, 999)
    assert not g.is_replay(s, 1, 2, 1001)  # a later, unseen message of it
    g.commit(s, 1, 2, 1001)  # re-tracked, keeps the floor ...
    assert g.is_replay(s, 1, 1, 1000)  # ... so the old one is still refused
    assert not g.is_replay(b"t" * 16, 1, 1, 5)  # other senders unaffected


def test_guard_rejects_bad_sizes() -> None:
    with pytest.raises(ValueError, match="positive"):
        ReplayGuard(window=0)


def test_window_boundary_through_the_receiver(clock: FakeClock) -> None:
    """Spec §6: with highest = 10 and a window of 8, seq 2 (= 10 - 8) is out, seq 3 in."""
    p = make_pair(clock, replay_window=8)
    envs = [p.sender.seal(b"%d" % i, keyexpr=KE, include_key=True) for i in range(1, 11)]
    assert p.receiver.open(envs[9], keyexpr=KE).seq == 10
    assert reason(p.receiver, envs[1]) is Reason.REPLAYED  # seq 2, never seen
    assert p.receiver.open(envs[2], keyexpr=KE).seq == 3
