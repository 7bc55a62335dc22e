"""``Message``: a delivered message wraps the receiver's ``Opened`` (nothing copied) and
keeps the public face of the value object it was: keyword construction, immutability,
equality, a repr without the payload, pickling."""

from __future__ import annotations

import copy
import pickle

import pytest

from skyseal.crypto import Family, Opened, Peer, SigningKey, suite_by_name
from skyseal.transport import Message, Stamps


def by_hand(**kw: object) -> Message:
    fields: dict[str, object] = {
        "payload": b"secret setpoint", "keyexpr": "fleet/uav1/cmd/x", "sender": "gcs1",
        "role": "gcs", "sender_id": bytes(16), "seq": 7, "epoch": 3, "timestamp_us": 11,
        "content_type": "", "suite": "ed25519"} | kw
    return Message(**fields)  # type: ignore[arg-type]  # the keywords above


def test_wraps_opened_without_copying() -> None:
    peer = Peer(name="gcs1", role="gcs", verify_key=SigningKey.generate(Family.ED25519).public())
    opened = Opened(payload=b"x" * 68, sender=peer, keyexpr="a/b", content_type="t",
                    suite=suite_by_name("ed25519-stream"), epoch=5, seq=9, timestamp_us=42)
    m = Message._from(opened)
    assert m.payload is opened.payload
    assert (m.keyexpr, m.sender, m.role, m.sender_id, m.seq, m.epoch, m.timestamp_us,
            m.content_type, m.suite, m.stamps) == (
        "a/b", "gcs1", "gcs", peer.sender_id, 9, 5, 42, "t", "ed25519-stream", None)
    assert m == by_hand(payload=b"x" * 68, keyexpr="a/b", sender_id=peer.sender_id, seq=9,
                        epoch=5, timestamp_us=42, content_type="t", suite="ed25519-stream")


def test_immutable_hashable_and_payload_not_in_repr() -> None:
    m = by_hand()
    with pytest.raises(AttributeError):
        m.seq = 8  # type: ignore[misc]  # read-only on purpose
    with pytest.raises(AttributeError):
        del m.payload  # type: ignore[misc]  # read-only on purpose
    assert hash(m) == hash(by_hand())
    assert m != by_hand(seq=8)
    assert "secret" not in repr(m)
    assert "seq=7" in repr(m)


def test_pickle_and_copy_round_trip() -> None:
    m = by_hand(stamps=Stamps(1.0, 2.0, 3.0, 4.0, 5, 6, 7))
    again = pickle.loads(pickle.dumps(m))  # noqa: S301 - our own bytes
    assert again == m
    assert again.stamps == m.stamps
    assert copy.copy(m) == m
