"""Epoch KEM documents and rotating keys: docs/envelope-v1.md §5.1 (forward secrecy)."""

from __future__ import annotations

import time

import pytest

from skyseal.crypto import (
    DecryptionKey,
    Family,
    Reason,
    Receiver,
    Rejected,
    Sender,
    SigningKey,
    allow_all,
)
from skyseal.keyring import (
    CertificateError,
    EpochDirectory,
    EpochKeyring,
    Fleet,
    KeyringValueError,
    NodeIdentity,
    sign_epoch,
    verify_epoch,
)
from skyseal.keyring._kem_epoch import MAX_EPOCH_DOC
from tests.conftest import FakeClock

KE = "fleet/uav1/cmd/setpoint"
S = 1_000_000


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock(time.time_ns() // 1000)  # inside the fleet's certificates' validity


def _fleet(family: Family = Family.ED25519) -> tuple[Fleet, NodeIdentity, NodeIdentity]:
    fleet = Fleet.create(name="kem-test")
    return (fleet, fleet.enroll("gcs1", role="gcs", family=family),
            fleet.enroll("uav1", role="uav", family=family))


def _receiver(fleet: Fleet, key: DecryptionKey, clock: FakeClock, family: Family
              ) -> Receiver:
    # freshness is no barrier to whoever holds a key: it opens a recording at leisure
    return Receiver(trust=fleet.trust, authorize=allow_all, clock=clock, decryption_key=key,
                    suites=[family.value], started_at_us=0,
                    max_age_seconds=86_400)


def test_recorded_traffic_of_a_destroyed_epoch_stays_closed_to_the_long_term_keys(
        clock: FakeClock, family: Family) -> None:
    """uav1 rotates; gcs1 wraps for its epoch key; an attacker records the envelope.
    Once the epoch's grace has ended and uav1 destroyed the key, uav1's long-term keys
    (certificate decryption key and signing key: all that is on its disk) do not open it."""
    fleet, gcs, uav = _fleet(family)
    ring = EpochKeyring(uav.signing_key, rotate_seconds=60, grace_seconds=10)
    change = ring.tick(clock())
    assert change.made is not None
    assert change.destroyed == ()
    doc, epoch_key = change.made
    live = _receiver(fleet, uav.decryption_key, clock, family)
    live.add_decryption_key(epoch_key)
    directory = EpochDirectory()
    assert directory.offer(doc.raw, fleet.trust, now_us=clock()) is True
    wrap_for = directory.key_for(uav.peer(), clock())
    assert wrap_for == epoch_key.public() != uav.decryption_key.public()
    sender = Sender(gcs.signing_key, clock=clock, suite=family.value, recipients=[wrap_for])
    recorded = sender.seal(b"land now", keyexpr=KE)
    assert live.open(recorded, keyexpr=KE).payload == b"land now"
    # control: while the epoch key lives, a receiver holding it opens the recording
    assert _receiver(fleet, epoch_key, clock, family).open(recorded, keyexpr=KE).payload \
        == b"land now"

    clock.advance(60)  # the next epoch begins; the old key is retired, not yet destroyed
    change = ring.tick(clock())
    assert change.made is not None
    assert change.destroyed == ()
    live.add_decryption_key(change.made[1])
    assert epoch_key in ring.keys
    clock.advance(10)  # its grace ends
    change = ring.tick(clock())
    assert change.destroyed == (epoch_key.public().rcpt_id,)
    assert epoch_key not in ring.keys
    for rid in change.destroyed:
        live.remove_decryption_key(rid)

    # the node itself, and anyone holding its long-term keys, is now out of the stream
    for receiver in (live, _receiver(fleet, uav.decryption_key, clock, family)):
        with pytest.raises(Rejected) as info:
            receiver.open(recorded, keyexpr=KE)
        assert info.value.reason is Reason.WRONG_RECIPIENT
    # the entry is there to try, but the long-term key cannot unwrap it
    long_term = _receiver(fleet, uav.decryption_key, clock, family)
    long_term._dkeys = {epoch_key.public().rcpt_id: uav.decryption_key}  # forced match
    with pytest.raises(Rejected) as info:
        long_term.open(recorded, keyexpr=KE)
    assert info.value.reason is Reason.DECRYPT_FAILED


def test_a_sender_switches_to_the_new_epoch_key_after_rotation(clock: FakeClock) -> None:
    fleet, _, uav = _fleet()
    ring = EpochKeyring(uav.signing_key, rotate_seconds=60, grace_seconds=10)
    directory = EpochDirectory()
    assert directory.key_for(uav.peer(), clock()) == uav.peer().encryption_key  # none known
    first = ring.tick(clock()).made
    assert first is not None
    assert directory.offer(first[0].raw, fleet.trust, now_us=clock())
    assert directory.key_for(uav.peer(), clock()) == first[1].public()
    version = directory.version
    clock.advance(60)
    second = ring.tick(clock()).made
    assert second is not None
    assert second[0].epoch > first[0].epoch
    assert directory.offer(second[0].raw, fleet.trust, now_us=clock())
    assert directory.version > version
    assert directory.key_for(uav.peer(), clock()) == second[1].public()
    # a replay of the older document changes nothing
    assert directory.offer(first[0].raw, fleet.trust, now_us=clock()) is False
    assert directory.key_for(uav.peer(), clock()) == second[1].public()
    # a node whose successor never arrives: after the window, the certificate key again
    clock.advance(60 + 5)  # rotate + grace/2
    assert directory.key_for(uav.peer(), clock()) == uav.peer().encryption_key


def test_a_forged_epoch_document_is_refused(clock: FakeClock) -> None:
    fleet, gcs, uav = _fleet()
    mallory = SigningKey.generate()
    stolen_for = DecryptionKey.generate()
    good = sign_epoch(uav.signing_key, epoch=1, not_before_us=clock(),
                      not_after_us=clock() + 60 * S, encryption_key=stolen_for.public())
    forged = sign_epoch(mallory, epoch=2, not_before_us=clock(),
                        not_after_us=clock() + 60 * S, encryption_key=stolen_for.public())
    # mallory's document names uav1's sender id but carries mallory's signature
    claimed = forged.raw[:5] + uav.sender_id + forged.raw[21:]
    directory = EpochDirectory()
    with pytest.raises(CertificateError, match="bad signature"):
        directory.offer(claimed, fleet.trust, now_us=clock())
    with pytest.raises(CertificateError, match="unknown sender"):  # mallory is nobody
        directory.offer(forged.raw, fleet.trust, now_us=clock())
    assert directory.key_for(uav.peer(), clock()) == uav.peer().encryption_key
    # gcs1 (a fleet member) signing a document for uav1's id: still uav1's key that counts
    by_gcs = sign_epoch(gcs.signing_key, epoch=3, not_before_us=clock(),
                        not_after_us=clock() + 60 * S, encryption_key=stolen_for.public())
    with pytest.raises(CertificateError, match="bad signature"):
        verify_epoch(by_gcs.raw[:5] + uav.sender_id + by_gcs.raw[21:], fleet.trust)
    # every byte of a genuine document matters
    for i in range(len(good.raw)):
        flipped = bytearray(good.raw)
        flipped[i] ^= 0x01
        with pytest.raises(CertificateError):
            verify_epoch(bytes(flipped), fleet.trust)
    for n in range(len(good.raw)):
        with pytest.raises(CertificateError):
            verify_epoch(good.raw[:n], fleet.trust)
    with pytest.raises(CertificateError):
        verify_epoch(good.raw + b"\x00", fleet.trust)
    doc, peer = verify_epoch(good.raw, fleet.trust)
    assert (doc.epoch, peer.name) == (1, "uav1")


def test_revoked_and_foreign_documents(clock: FakeClock) -> None:
    fleet, _, uav = _fleet()
    p256 = fleet.enroll("uav2", role="uav", family=Family.P256)
    ok = sign_epoch(uav.signing_key, epoch=1, not_before_us=clock(),
                    not_after_us=clock() + 60 * S,
                    encryption_key=DecryptionKey.generate().public())
    too_long = sign_epoch(uav.signing_key, epoch=2, not_before_us=clock(),
                          not_after_us=clock() + 8 * 86_400 * S,
                          encryption_key=DecryptionKey.generate().public())
    with pytest.raises(CertificateError, match="too long"):
        verify_epoch(too_long.raw, fleet.trust)
    assert len(sign_epoch(p256.signing_key, epoch=1, not_before_us=0, not_after_us=1,
                          encryption_key=DecryptionKey.generate(Family.P256).public()).raw) \
        < MAX_EPOCH_DOC
    pq_key = DecryptionKey.generate(Family.PQ)
    pq_doc = sign_epoch(SigningKey.generate(Family.PQ), epoch=1, not_before_us=0,
                        not_after_us=1, encryption_key=pq_key.public())
    assert len(pq_doc.raw) == 4575 <= MAX_EPOCH_DOC
    with pytest.raises(KeyringValueError, match="of the signer's family"):
        sign_epoch(uav.signing_key, epoch=1, not_before_us=0, not_after_us=1,
                   encryption_key=pq_key.public())
    with pytest.raises(KeyringValueError, match="after not_before_us"):
        sign_epoch(uav.signing_key, epoch=1, not_before_us=5, not_after_us=5,
                   encryption_key=DecryptionKey.generate().public())
    with pytest.raises(CertificateError, match="malformed"):
        verify_epoch(b"SKKE", fleet.trust)
    with pytest.raises(CertificateError, match="not bytes"):
        verify_epoch(object(), fleet.trust)  # type: ignore[arg-type]  # a wrong type on purpose
    fleet.revoke("uav1")
    with pytest.raises(CertificateError, match="revoked"):
        verify_epoch(ok.raw, fleet.trust)
    directory = EpochDirectory()
    expired = sign_epoch(p256.signing_key, epoch=1, not_before_us=clock() - 2 * S,
                         not_after_us=clock() - S,
                         encryption_key=DecryptionKey.generate(Family.P256).public())
    assert directory.offer(expired.raw, fleet.trust, now_us=clock()) is False


def test_keyring_numbers_grow_and_only_live_keys_are_kept(clock: FakeClock) -> None:
    uav = NodeIdentity.generate("uav1", role="uav")
    with pytest.raises(KeyringValueError, match="rotate_seconds must be a positive"):
        EpochKeyring(uav.signing_key, rotate_seconds=0, grace_seconds=1)
    with pytest.raises(KeyringValueError, match="grace_seconds must be a positive"):
        EpochKeyring(uav.signing_key, rotate_seconds=1, grace_seconds=float("inf"))
    ring = EpochKeyring(uav.signing_key, rotate_seconds=10, grace_seconds=30)
    assert ring.current is None
    assert ring.next_due_us() is None
    epochs = []
    for _ in range(5):
        change = ring.tick(clock())
        assert change.made is not None
        epochs.append(change.made[0].epoch)
        assert ring.tick(clock()).made is None  # not due again at once
        clock.advance(10)
    assert epochs == sorted(set(epochs))
    assert len(ring.keys) == 4  # the current one and three retired within 30 s
    assert len(ring.clear()) == 4
    assert ring.keys == ()
    # a restarted node (a new ring) starts above every number it used before
    again = EpochKeyring(uav.signing_key, rotate_seconds=10, grace_seconds=30)
    made = again.tick(clock()).made
    assert made is not None
    assert made[0].epoch > epochs[-1]
