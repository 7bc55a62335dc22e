"""A Receiver holding several decryption keys (certificate + epoch keys, envelope-v1 §5.1)."""

from __future__ import annotations

import pytest

from skyseal.crypto import (
    DecryptionKey,
    EnvelopeValueError,
    Family,
    Reason,
    Receiver,
    Rejected,
    Sender,
    StaticTrust,
    allow_all,
)
from skyseal.crypto._keycache import KeyCache
from tests.conftest import FakeClock, make_node

KE = "fleet/uav1/cmd/setpoint"


def _reason(receiver: Receiver, data: bytes) -> Reason:
    with pytest.raises(Rejected) as info:
        receiver.open(data, keyexpr=KE)
    return info.value.reason


def test_an_epoch_key_opens_what_was_wrapped_for_it_until_it_is_removed(
        clock: FakeClock, family: Family) -> None:
    gcs, uav = make_node("gcs1", "gcs", family), make_node("uav1", "uav", family)
    epoch_key = DecryptionKey.generate(family)
    trust = StaticTrust([gcs.peer()])
    sender = Sender(gcs.signing, clock=clock, suite=family.value,
                    recipients=[epoch_key.public()])
    receiver = Receiver(trust=trust, authorize=allow_all, clock=clock,
                        decryption_key=uav.decryption, suites=[family.value],
                        started_at_us=clock())
    first = sender.seal(b"one", keyexpr=KE)
    assert _reason(receiver, first) is Reason.WRONG_RECIPIENT  # the certificate key only
    receiver.add_decryption_key(epoch_key)
    assert set(receiver.rcpt_ids) == {uav.decryption.public().rcpt_id,
                                      epoch_key.public().rcpt_id}
    assert receiver.open(first, keyexpr=KE).payload == b"one"
    assert receiver.unwraps == 1
    assert len(receiver._key_cache) == 1
    second = sender.seal(b"two", keyexpr=KE)
    assert receiver.remove_decryption_key(epoch_key.public().rcpt_id) is True
    assert len(receiver._key_cache) == 0  # the content key it unwrapped is gone with it
    assert _reason(receiver, second) is Reason.WRONG_RECIPIENT
    assert receiver.remove_decryption_key(epoch_key.public().rcpt_id) is False
    # the certificate key still works for a sender that wraps for it
    old = Sender(gcs.signing, clock=clock, suite=family.value,
                 recipients=[uav.decryption.public()])
    assert receiver.open(old.seal(b"three", keyexpr=KE), keyexpr=KE).payload == b"three"


def test_precheck_knows_every_held_key(clock: FakeClock) -> None:
    gcs, uav = make_node("gcs1", "gcs"), make_node("uav1", "uav")
    epoch_key = DecryptionKey.generate(Family.ED25519)
    receiver = Receiver(trust=StaticTrust([gcs.peer()]), authorize=allow_all, clock=clock,
                        decryption_key=uav.decryption, started_at_us=clock())
    env = Sender(gcs.signing, clock=clock, recipients=[epoch_key.public()]).seal(
        b"x", keyexpr=KE)
    assert receiver.precheck(env, keyexpr=KE) is Reason.WRONG_RECIPIENT
    receiver.add_decryption_key(epoch_key)
    assert receiver.precheck(env, keyexpr=KE) is None


def test_only_the_removed_keys_content_keys_are_forgotten(clock: FakeClock) -> None:
    gcs, uav = make_node("gcs1", "gcs"), make_node("uav1", "uav")
    epoch_key = DecryptionKey.generate(Family.ED25519)
    receiver = Receiver(trust=StaticTrust([gcs.peer()]), authorize=allow_all, clock=clock,
                        decryption_key=uav.decryption, started_at_us=clock())
    receiver.add_decryption_key(epoch_key)
    to_epoch = Sender(gcs.signing, clock=clock, recipients=[epoch_key.public()])
    to_cert = Sender(gcs.signing, clock=clock, recipients=[uav.decryption.public()])
    receiver.open(to_epoch.seal(b"a", keyexpr=KE), keyexpr=KE)
    receiver.open(to_cert.seal(b"b", keyexpr=KE), keyexpr=KE)
    assert len(receiver._key_cache) == 2
    receiver.remove_decryption_key(epoch_key.public().rcpt_id)
    assert len(receiver._key_cache) == 1
    # the certificate-key stream goes on without a key block (its content key is cached)
    assert receiver.open(to_cert.seal(b"c", keyexpr=KE, include_key=False),
                         keyexpr=KE).payload == b"c"


def test_add_decryption_key_refuses_what_cannot_open_the_suites(clock: FakeClock) -> None:
    gcs, uav = make_node("gcs1", "gcs"), make_node("uav1", "uav")
    receiver = Receiver(trust=StaticTrust([gcs.peer()]), authorize=allow_all, clock=clock,
                        decryption_key=uav.decryption)
    with pytest.raises(EnvelopeValueError, match="p256 decryption key cannot open"):
        receiver.add_decryption_key(DecryptionKey.generate(Family.P256))
    with pytest.raises(EnvelopeValueError, match="must be a DecryptionKey"):
        receiver.add_decryption_key(object())  # type: ignore[arg-type]  # a wrong type on purpose
    signed_only = Receiver(trust=StaticTrust(), authorize=allow_all, clock=clock,
                           suites=["ed25519-signed"])
    with pytest.raises(EnvelopeValueError, match="cannot open"):
        signed_only.add_decryption_key(DecryptionKey.generate(Family.ED25519))
    with pytest.raises(EnvelopeValueError, match="rcpt_id must be bytes-like"):
        receiver.remove_decryption_key(object())  # type: ignore[arg-type]  # a wrong type on purpose


def test_key_cache_discard_where_keeps_the_fairness_bookkeeping() -> None:
    cache: KeyCache[str] = KeyCache(4)
    for i in range(3):
        cache.put(b"a", 1, i, "epoch" if i else "cert")
    cache.put(b"b", 1, 0, "epoch")
    assert cache.discard_where(lambda v: v == "epoch") == 3
    assert (len(cache), cache.held_by(b"a"), cache.held_by(b"b")) == (1, 1, 0)
    for i in range(5):  # fills and evicts as before: the largest holder loses first
        cache.put(b"c", 2, i, "x")
    assert len(cache) == 4
    assert cache.held_by(b"a") == 1
