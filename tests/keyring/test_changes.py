"""The change count (skyseal.crypto.CHANGES): every store that says it follows the count
bumps it when its answers change, so a receiver's fast path, which keeps a stream's
trust entry and grant while the count stands, sees each change on the next envelope."""

from __future__ import annotations

import dataclasses
import datetime as dt
import time
from collections.abc import Callable

import pytest

from skyseal.crypto import (
    CHANGES,
    DecryptionKey,
    Opened,
    Peer,
    Reason,
    Receiver,
    Rejected,
    Sender,
    StaticTrust,
    allow_all,
    follows_changes,
)
from skyseal.keyring import (
    EpochDirectory,
    Fleet,
    NodeIdentity,
    PolicyStore,
    Revocation,
    RevocationStore,
    parse_grants,
    sign_epoch,
)

KE = "fleet/uav1/cmd/setpoint"
GRANTS = """
[[grant]]
role = "gcs"
publish = ["fleet/*/cmd/**"]
[[grant]]
role = "uav"
subscribe = ["fleet/*/cmd/**"]
"""
NO_GCS = """
[[grant]]
role = "uav"
subscribe = ["fleet/*/cmd/**"]
"""
SUITE = "ed25519-stream"


def _clock() -> int:
    return time.time_ns() // 1000


class _Link:
    """A ground sender and a drone receiver of one fleet, on one stream whose fast path
    is established (the last envelope was opened by Receiver.open_next)."""

    def __init__(self, fleet: Fleet, gcs: NodeIdentity, uav: NodeIdentity, *,
                 authorize: Callable[[Peer, str], bool] | None = None) -> None:
        peer = fleet.trust.peer(uav.sender_id)
        assert peer is not None
        assert peer.encryption_key is not None
        self.receiver = Receiver(trust=fleet.trust,
                                 authorize=authorize or fleet.authorizer, clock=_clock,
                                 decryption_key=uav.decryption_key, suites=[SUITE],
                                 started_at_us=_clock() - 1_000_000)
        self.sender = Sender(gcs.signing_key, clock=_clock, suite=SUITE,
                             recipients=[peer.encryption_key])
        key = self.sender.announce(keyexpr=KE, content_type="", first=True)
        assert key is not None
        assert self.receiver.open(key, keyexpr=KE).is_key
        assert self.next() == b"first"  # the procedure: it remembers the stream
        assert self.fast() == b"fast"   # the fast path from here on

    def seal(self, payload: bytes) -> bytes:
        return self.sender.seal(payload, keyexpr=KE)

    def next(self, payload: bytes = b"first") -> bytes | Reason:
        try:
            return self.receiver.open(self.seal(payload), keyexpr=KE).payload
        except Rejected as exc:
            return exc.reason

    def fast(self, payload: bytes = b"fast") -> bytes | Reason | None:
        """The next envelope by the fast path: its payload, the verdict it names, or
        ``None`` when it declines (then the procedure's verdict is asked for)."""
        env = self.seal(payload)
        try:
            opened = self.receiver.open_next(env, KE)
        except Rejected as exc:
            return exc.reason
        if opened is None:
            return None
        assert isinstance(opened, Opened)
        return opened.payload


@pytest.fixture
def fleet() -> tuple[Fleet, NodeIdentity, NodeIdentity]:
    fleet = Fleet.create()
    gcs = fleet.enroll("gcs1", role="gcs")
    uav = fleet.enroll("uav1", role="uav")
    fleet.set_policy(GRANTS)
    return fleet, gcs, uav


def _revoke(fleet: Fleet, gcs: NodeIdentity) -> None:
    fleet.revoke("gcs1")


def _deny(fleet: Fleet, gcs: NodeIdentity) -> None:
    fleet.set_policy(NO_GCS)


@pytest.mark.parametrize(("change", "verdict"), [(_revoke, Reason.REVOKED),
                                                 (_deny, Reason.NOT_AUTHORIZED)],
                         ids=["revocation", "policy"])
def test_a_change_ends_the_fast_path_on_the_next_envelope(
        fleet: tuple[Fleet, NodeIdentity, NodeIdentity],
        change: Callable[[Fleet, NodeIdentity], None], verdict: Reason) -> None:
    f, gcs, uav = fleet
    link = _Link(f, gcs, uav)
    before = CHANGES.count
    change(f, gcs)
    assert CHANGES.count > before
    env = link.seal(b"after")
    assert link.receiver.open_next(env, KE) is None
    with pytest.raises(Rejected) as exc:
        link.receiver.open(env, keyexpr=KE)
    assert exc.value.reason is verdict


def test_retiring_the_old_authority_ends_its_nodes_fast_path(
        fleet: tuple[Fleet, NodeIdentity, NodeIdentity]) -> None:
    """A node of the old authority during a rotation: valid until the retirement, which
    changes no store of the node's own but the anchors."""
    f, gcs, uav = fleet
    f.rotate_authority()
    link = _Link(f, gcs, uav)
    before = CHANGES.count
    f.trust.anchors.retire()
    assert CHANGES.count > before
    assert link.fast() is None
    assert link.next() is Reason.REVOKED


def test_a_peer_replaced_in_a_static_store_is_seen(
        fleet: tuple[Fleet, NodeIdentity, NodeIdentity]) -> None:
    """StaticTrust.add replaces a peer: the stream's next envelope sees the new entry."""
    f, gcs, uav = fleet
    link = _Link(f, gcs, uav)
    peer = f.trust.peer(gcs.sender_id)
    assert peer is not None
    static = StaticTrust([peer])
    link.receiver._trust = static  # the same peer, in a store of crypto's own
    assert link.fast() == b"fast"
    static.add(dataclasses.replace(peer, revoked=True))
    assert link.fast() is None
    assert link.next() is Reason.REVOKED


def test_an_authorizer_that_does_not_follow_the_count_is_asked_every_time(
        fleet: tuple[Fleet, NodeIdentity, NodeIdentity]) -> None:
    f, gcs, uav = fleet
    allowed = [True]

    def authorize(peer: Peer, keyexpr: str) -> bool:
        return allowed[0]

    link = _Link(f, gcs, uav, authorize=authorize)
    allowed[0] = False  # no store changed, CHANGES did not move
    assert link.fast() is None
    assert link.next() is Reason.NOT_AUTHORIZED


def test_while_nothing_changes_the_fast_path_asks_no_store(
        fleet: tuple[Fleet, NodeIdentity, NodeIdentity]) -> None:
    """What the count saves: the trust store and the authorizer are not asked again."""
    f, gcs, uav = fleet
    link = _Link(f, gcs, uav)
    asked: list[str] = []
    trust, authorize = link.receiver._trust, link.receiver._authorize

    class Counting:
        follows_changes = True

        def peer(self, sender_id: bytes) -> Peer | None:
            asked.append("peer")
            return trust.peer(sender_id)

    def counting(peer: Peer, keyexpr: str) -> bool:
        asked.append("grant")
        return authorize(peer, keyexpr)

    link.receiver._trust = Counting()
    link.receiver._authorize = counting
    for _ in range(3):
        assert link.fast() == b"fast"
    assert asked == []
    CHANGES.bump()  # any change anywhere: asked once again, then kept
    for _ in range(3):
        assert link.fast() == b"fast"
    assert asked == ["peer", "grant"]


def test_the_stores_that_follow_the_count(
        fleet: tuple[Fleet, NodeIdentity, NodeIdentity]) -> None:
    f, _gcs, _uav = fleet
    assert follows_changes(f.trust)
    assert follows_changes(f.authorizer)
    assert follows_changes(f.policies)
    assert follows_changes(StaticTrust())
    assert follows_changes(allow_all)
    assert not follows_changes(lambda peer, keyexpr: True)
    assert not follows_changes(object())


def _bumps(change: Callable[[], object]) -> bool:
    before = CHANGES.count
    change()
    return CHANGES.count > before


def test_every_change_of_a_store_is_counted_and_a_no_change_is_not() -> None:
    """The stores of a fleet and the plain ones beside them: each change that moves an
    answer bumps the count; offering what is held already does not."""
    fleet = Fleet.create()
    gcs = fleet.enroll("gcs1", role="gcs")
    authority = fleet.authority
    policy = authority.sign_policy(parse_grants(GRANTS), serial=1)
    crl = authority.revocation_list([Revocation(serial=7, revoked_at=dt.datetime.now(
        dt.UTC))], number=1)
    plain_policies = PolicyStore(authority.certificate)
    plain_crls = RevocationStore(authority.certificate)
    assert _bumps(lambda: plain_policies.update(policy))
    assert not _bumps(lambda: plain_policies.update(policy))
    assert _bumps(lambda: plain_crls.update(crl))
    assert not _bumps(lambda: plain_crls.update(crl))
    assert _bumps(lambda: fleet.policies.update(policy))
    assert not _bumps(lambda: fleet.policies.update(policy))
    assert _bumps(lambda: fleet.trust.update_revocations(crl))
    assert not _bumps(lambda: fleet.trust.update_revocations(crl))
    assert _bumps(lambda: fleet.enroll("uav1", role="uav"))  # FleetTrust.add
    assert _bumps(lambda: fleet.trust.anchors.bind_revocations(fleet.trust.revocations
                                                               .is_revoked))
    _successor, transition = authority.rotate(window=dt.timedelta(days=1))
    assert _bumps(lambda: fleet.trust.anchors.learn(transition))
    # the trust store rebuilds its entries when next asked (its size may change then)
    assert _bumps(lambda: fleet.trust.peer(gcs.sender_id))
    assert not _bumps(lambda: fleet.trust.peer(gcs.sender_id))
    assert _bumps(fleet.trust.anchors.retire)
    directory = EpochDirectory()
    now = _clock()
    doc = sign_epoch(gcs.signing_key, epoch=1, not_before_us=now, not_after_us=now + 60_000_000,
                     encryption_key=DecryptionKey.generate().public())
    assert _bumps(lambda: directory.add(doc, now_us=now))
    assert not _bumps(lambda: directory.add(doc, now_us=now))
    assert _bumps(lambda: directory.forget([gcs.sender_id]))
    assert not _bumps(lambda: directory.forget([gcs.sender_id]))
