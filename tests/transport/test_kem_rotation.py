"""Rotating recipient KEM keys over Zenoh (docs/envelope-v1.md §5.1, docs/transport.md §6.4)."""

from __future__ import annotations

import time
from collections.abc import Callable

import pytest

from skyseal.crypto import DecryptionKey, SigningKey
from skyseal.keyring import sign_epoch
from skyseal.transport import NodeOptions, SecureNode, SecurePublisher, TransportConfigError
from skyseal.transport._kem import kem_keyexpr
from tests.transport.conftest import Members, Net, Nodes

CMD = "fleet/uav1/cmd/land"
WARMUP = b"\x00warmup"


def wait_for(predicate: Callable[[], object], timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return bool(predicate())


def _wraps_for(pub: SecurePublisher, rcpt_id: bytes | None) -> bool:
    pub.put(WARMUP)  # a put re-resolves the recipients
    return [k.rcpt_id for k in pub.recipients] == [rcpt_id]


def _epoch_rcpt(node: SecureNode) -> bytes | None:
    kem = node._kem
    assert kem is not None
    doc = kem.directory.current(node.sender_id, node.clock())
    return None if doc is None else doc.encryption_key.rcpt_id


def test_traffic_continues_without_loss_across_rotations(members: Members, net: Net,
                                                         nodes: Nodes) -> None:
    """uav1 rotates every 0.6 s (grace 0.4 s); gcs1 switches to each new epoch key and
    every command sent meanwhile arrives, in order."""
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav, options=NodeOptions(kem_rotate_seconds=0.6,
                                                         kem_grace_seconds=0.4))
    sub = uav.subscriber(CMD)
    pub = gcs.publisher(CMD, block=True)
    certificate_rid = members.uav.decryption_key.public().rcpt_id
    assert _epoch_rcpt(uav) is not None
    # gcs1 learns uav1's epoch key and wraps for it, not for the certificate's
    assert wait_for(lambda: _wraps_for(pub, _epoch_rcpt(uav)))
    seen: set[bytes] = set()
    sent = 0
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline or len(seen) < 3:
        assert time.monotonic() < deadline + 5.0, "gcs1 never followed the rotations"
        pub.put(b"cmd %d" % sent)
        sent += 1
        got = sub.recv(timeout=2.0).payload
        while got == WARMUP:  # a warm-up held for its key before gcs1 learned the epoch
            got = sub.recv(timeout=2.0).payload
        assert got == b"cmd %d" % (sent - 1)
        seen.update(k.rcpt_id for k in pub.recipients)
        time.sleep(0.01)
    assert certificate_rid not in seen
    assert len(seen) >= 3  # three epoch keys in turn
    assert uav.metrics.snapshot()["kem_rotations"] >= 3
    assert uav.metrics.snapshot()["kem_destroyed"] >= 1
    assert len(uav._core.receiver.rcpt_ids) <= 3  # certificate, current, one in grace
    assert gcs.metrics.snapshot()["kem_refused"] == 0


def test_a_forged_epoch_document_on_zenoh_is_refused(members: Members, net: Net,
                                                      nodes: Nodes) -> None:
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav, options=NodeOptions(kem_rotate_seconds=3600))
    pub = gcs.publisher(CMD, block=True)
    genuine = _epoch_rcpt(uav)
    assert wait_for(lambda: _wraps_for(pub, genuine))
    now = gcs.clock()
    mallory_key = DecryptionKey.generate()
    forged = sign_epoch(SigningKey.generate(), epoch=now + 10**9, not_before_us=now,
                        not_after_us=now + 60_000_000, encryption_key=mallory_key.public())
    claimed = forged.raw[:5] + members.uav.sender_id + forged.raw[21:]
    b.put(kem_keyexpr("uav1"), claimed)
    assert wait_for(lambda: gcs.metrics.snapshot()["kem_refused"] >= 1)
    pub.put(b"after")
    assert [k.rcpt_id for k in pub.recipients] == [genuine]


def test_rotation_off_wraps_for_the_certificate_key(members: Members, net: Net,
                                                    nodes: Nodes) -> None:
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav, options=NodeOptions(kem_rotate_seconds=0))
    sub = uav.subscriber(CMD)
    pub = gcs.publisher(CMD, block=True)
    assert uav._kem is not None
    assert not uav._kem.rotating
    assert _epoch_rcpt(uav) is None
    pub.put(WARMUP)
    assert [k.rcpt_id for k in pub.recipients] == [
        members.uav.decryption_key.public().rcpt_id]
    del sub


@pytest.mark.parametrize(("name", "value"), [
    ("kem_rotate_seconds", -1), ("kem_rotate_seconds", float("inf")),
    ("kem_rotate_seconds", True), ("kem_grace_seconds", 0), ("kem_grace_seconds", "60")])
def test_kem_options_are_checked(name: str, value: object) -> None:
    with pytest.raises(TransportConfigError, match=name):
        NodeOptions(**{name: value})  # type: ignore[arg-type]  # wrong values on purpose
