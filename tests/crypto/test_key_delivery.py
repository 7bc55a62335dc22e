"""Key block delivery over a lossy link (docs/envelope-v1.md §5): the burst after a
rotation, and the previous key, announceable for a while after a rotation."""

from __future__ import annotations

import pytest

from skyseal.crypto import EnvelopeValueError, Reason, Rejected, Sender
from tests.conftest import FakeClock, Pair, make_node, make_pair

KE = "fleet/uav1/cmd/setpoint"


def carries_key(env: bytes) -> bool:
    return bool(env[7] & 1)  # the KEYBLOCK flag


def key_id_of(env: bytes) -> int:
    return int.from_bytes(env[48:52], "big")


def reason(pair: Pair, env: bytes) -> Reason:
    with pytest.raises(Rejected) as info:
        pair.receiver.open(env, keyexpr=KE)
    return info.value.reason


def test_the_first_envelopes_after_a_rotation_carry_the_key(clock: FakeClock, pair: Pair
                                                            ) -> None:
    flags = []
    for _ in range(5):
        flags.append(carries_key(pair.sender.seal(b"x", keyexpr=KE)))
        clock.advance(0.02)  # 50 Hz: well inside the 0.25 s repeat interval
    assert flags == [True, True, True, False, False]
    pair.sender.rotate()
    again = [carries_key(pair.sender.seal(b"x", keyexpr=KE)) for _ in range(4)]
    assert again == [True, True, True, False]
    clock.advance(0.25)
    assert carries_key(pair.sender.seal(b"x", keyexpr=KE))  # the repeat goes on as before


def test_one_of_the_burst_is_enough(clock: FakeClock, pair: Pair) -> None:
    """Two of three key-carrying envelopes lost: the third delivers the key, and
    everything after it opens without a key block."""
    burst = [pair.sender.seal(b"%d" % i, keyexpr=KE) for i in range(3)]
    plain = pair.sender.seal(b"plain", keyexpr=KE)
    assert not carries_key(plain)
    assert pair.receiver.open(burst[2], keyexpr=KE).payload == b"2"
    assert pair.receiver.open(plain, keyexpr=KE).payload == b"plain"
    assert pair.receiver.unwraps == 1


def test_key_burst_of_one_is_the_old_schedule(clock: FakeClock) -> None:
    gcs, uav = make_node("gcs1", "gcs"), make_node("uav1", "uav")
    s = Sender(gcs.signing, clock=clock, recipients=[uav.decryption.public()], key_burst=1)
    assert [carries_key(s.seal(b"x", keyexpr=KE)) for _ in range(3)] == [True, False, False]


@pytest.mark.parametrize("kw", [{"key_burst": 0}, {"key_burst": 1.0}, {"key_burst": True},
                                {"key_retain_seconds": -1}, {"key_retain_seconds": "5"},
                                {"key_retain_seconds": float("nan")}])
def test_delivery_arguments_are_checked(clock: FakeClock, kw: dict[str, object]) -> None:
    gcs, uav = make_node("gcs1", "gcs"), make_node("uav1", "uav")
    with pytest.raises(EnvelopeValueError, match=r"key_burst|key_retain_seconds"):
        Sender(gcs.signing, clock=clock, recipients=[uav.decryption.public()],
               **kw)  # type: ignore[arg-type]  # wrong types on purpose


def test_a_key_that_lived_too_briefly_is_recovered_by_announcing_it(clock: FakeClock,
                                                                     pair: Pair) -> None:
    """Every key block of key 1 was lost and the sender has moved on to key 2: a KEY
    envelope for key 1 (``key_id=``) opens the envelopes still waiting under it."""
    waiting = [pair.sender.seal(b"k1-%d" % i, keyexpr=KE) for i in range(4)]
    assert not carries_key(waiting[3])
    pair.sender.rotate()
    assert pair.sender.key_ids == (2, 1)
    assert reason(pair, waiting[3]) is Reason.UNKNOWN_KEY
    announce = pair.sender.key_envelope(keyexpr=KE, key_id=1)
    assert key_id_of(announce) == 1
    assert pair.receiver.open(announce, keyexpr=KE).is_key
    assert pair.receiver.open(waiting[3], keyexpr=KE).payload == b"k1-3"
    current = pair.sender.key_envelope(keyexpr=KE)  # default: the current key
    assert key_id_of(current) == 2
    assert pair.receiver.open(current, keyexpr=KE).is_key
    assert pair.receiver.unwraps == 2


def test_the_previous_key_is_announceable_only_for_a_while(clock: FakeClock) -> None:
    gcs, uav = make_node("gcs1", "gcs"), make_node("uav1", "uav")
    s = Sender(gcs.signing, clock=clock, recipients=[uav.decryption.public()],
               key_retain_seconds=2.0)
    s.rotate()
    clock.advance(1.9)
    assert s.key_ids == (2, 1)
    clock.advance(0.2)
    assert s.key_ids == (2,)
    with pytest.raises(EnvelopeValueError, match="not announceable"):
        s.key_envelope(keyexpr=KE, key_id=1)
    with pytest.raises(EnvelopeValueError, match="not announceable"):
        s.key_envelope(keyexpr=KE, key_id=7)
    with pytest.raises(EnvelopeValueError, match="key_id"):
        s.key_envelope(keyexpr=KE, key_id="1")  # type: ignore[arg-type]  # on purpose


def test_a_change_of_recipients_never_re_announces_the_old_key(clock: FakeClock,
                                                               pair: Pair) -> None:
    """The previous key is wrapped for the old recipients: after a change (a
    revocation, say) it is not kept, so nobody removed is ever re-keyed."""
    pair.sender.rotate()
    assert pair.sender.key_ids == (2, 1)
    other = make_node("uav2", "uav")
    pair.sender.set_recipients([other.decryption.public()])
    assert pair.sender.key_ids == (3,)
    with pytest.raises(EnvelopeValueError, match="not announceable"):
        pair.sender.key_envelope(keyexpr=KE, key_id=2)


def test_rotation_by_time_keeps_the_previous_key(clock: FakeClock) -> None:
    gcs, uav = make_node("gcs1", "gcs"), make_node("uav1", "uav")
    s = Sender(gcs.signing, clock=clock, recipients=[uav.decryption.public()],
               rotate_after_seconds=1.0)
    s.seal(b"a", keyexpr=KE)
    clock.advance(1.0)
    assert key_id_of(s.seal(b"b", keyexpr=KE)) == 2
    assert s.key_ids == (2, 1)


def test_no_retention_when_told_and_none_for_signed_only(clock: FakeClock) -> None:
    gcs, uav = make_node("gcs1", "gcs"), make_node("uav1", "uav")
    s = Sender(gcs.signing, clock=clock, recipients=[uav.decryption.public()],
               key_retain_seconds=0)
    s.rotate()
    assert s.key_ids == (2,)
    signed = make_pair(clock, signed=True).sender
    assert signed.key_ids == ()
