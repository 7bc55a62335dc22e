"""Revocation is not optional: nodes follow the key service without the caller wiring it.

Real Zenoh sessions on 127.0.0.1 (a router, every node a client of it),
multicast scouting off. Every node here has its *own* trust and policy
stores, as separate processes would: nothing reaches a node's stores except
through the key service, so each test shows what the node learned over Zenoh.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import pytest

from skyseal.crypto import Reason, Receiver, Rejected, StaticTrust, allow_all
from skyseal.keyring import (
    Fleet,
    FleetTrust,
    NodeIdentity,
    PolicyAuthorizer,
    PolicyStore,
    parse_grants,
)
from skyseal.transport import (
    KeyService,
    Message,
    NodeOptions,
    NoTrustSourceError,
    SecureNode,
    SecurePublisher,
    Session,
    TransportConfigError,
    TrustSync,
    key_keyexpr,
)
from skyseal.transport._ksproto import iter_replies

if TYPE_CHECKING:
    from conftest import Members, Net, Nodes

ALL = "fleet/all/cmd/go"
"""A key both UAVs may read (the extra grant below): one stream, two recipients."""

EXTRA_GRANT = """
[[grant]]
role = "uav"
subscribe = ["fleet/all/cmd/**"]
"""

QUIET = NodeOptions(alerts=False, metrics_period=0)


def wait_for(predicate: Callable[[], object], timeout: float) -> float:
    """Poll ``predicate`` on a deadline; the seconds it took; fails on the deadline."""
    start = time.monotonic()
    deadline = start + timeout
    while not predicate():
        if time.monotonic() >= deadline:
            raise AssertionError(f"not true within {timeout} s")
        time.sleep(0.005)
    return time.monotonic() - start


@dataclass
class Stores:
    """A node's own trust and policy stores, shared with nobody."""

    trust: FleetTrust
    policies: PolicyStore
    authorize: PolicyAuthorizer

    def kw(self) -> dict[str, object]:
        return {"trust": self.trust, "policies": self.policies, "authorize": self.authorize}


def own_stores(fleet: Fleet) -> Stores:
    """As a node's keystore would give them: every certificate, the current policy and CRL."""
    certs = [c for p in fleet.trust.peers()
             if (c := fleet.trust.certificate(p.sender_id)) is not None]
    trust = FleetTrust(fleet.authority.certificate, certificates=certs,
                       revocations=fleet.trust.revocations.current)
    policies = PolicyStore(fleet.authority.certificate, fleet.policies.current)
    return Stores(trust=trust, policies=policies, authorize=PolicyAuthorizer(policies))


def clock() -> int:
    return time.time_ns() // 1000


@dataclass
class Arrivals:
    """What a handler saw: (arrival time, seq) per message, thread-safe."""

    got: list[tuple[float, int]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __call__(self, m: Message) -> None:
        with self.lock:
            self.got.append((time.monotonic(), m.seq))

    def seqs(self) -> list[int]:
        with self.lock:
            return [s for _, s in self.got]

    def last_at(self) -> float:
        with self.lock:
            return self.got[-1][0]


class Streamer:
    """Puts on a publisher every 10 ms on its own thread until stopped."""

    def __init__(self, pub: SecurePublisher) -> None:
        self.pub = pub
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.pub.put(b"setpoint")
            self._stop.wait(0.01)

    def stop(self) -> int:
        """Stop; returns the last sequence number put."""
        self._stop.set()
        self._thread.join(5.0)
        assert not self._thread.is_alive()
        return self.pub.seq


@dataclass
class Fleetside:
    """A router, a key service over the fleet, and client sessions for nodes."""

    net: Net
    members: Members
    endpoint: str
    service: KeyService
    uav2: NodeIdentity

    def client(self) -> Session:
        return self.net.connector(self.endpoint, mode="client")

    def node(self, nodes: Nodes, identity: NodeIdentity, **kw: object) -> SecureNode:
        """A node that follows the key service on its own (no TrustSync from the test)."""
        kw.setdefault("options", QUIET)
        return nodes.node(self.client(), identity, static=False,
                          **own_stores(self.members.fleet).kw(), **kw)


@pytest.fixture
def side(members: Members, net: Net) -> Iterator[Fleetside]:
    fleet = members.fleet
    uav2 = fleet.enroll("uav2", role="uav")
    current = fleet.policies.current
    assert current is not None
    fleet.set_policy((*current.grants, *parse_grants(EXTRA_GRANT)))
    _router, endpoint = net.listener(mode="router")
    with KeyService.from_fleet(net.connector(endpoint, mode="client"), fleet) as service:
        yield Fleetside(net=net, members=members, endpoint=endpoint, service=service,
                        uav2=uav2)


def rcpt_id(identity: NodeIdentity) -> bytes:
    return identity.decryption_key.public().rcpt_id


def recipient_ids(pub: SecurePublisher) -> set[bytes]:
    return {k.rcpt_id for k in pub.recipients}


# --- (a) the receiver follows the CRL without the caller creating a TrustSync -------------


def test_node_without_a_callers_trustsync_rejects_a_revoked_sender_within_2s(
        side: Fleetside, nodes: Nodes) -> None:
    members = side.members
    gcs = side.node(nodes, members.gcs)
    uav = side.node(nodes, members.uav)
    assert uav.trust_sync is not None  # made by the node itself
    assert uav.trust_sync.synced
    arrivals = Arrivals()
    uav.subscriber("fleet/uav1/cmd/**", arrivals)
    streamer = Streamer(gcs.publisher("fleet/uav1/cmd/land", block=True))
    try:
        wait_for(lambda: len(arrivals.seqs()) >= 5, timeout=5.0)
        revoked_at = time.monotonic()
        side.service.revoke("gcs1")  # published through the key service at once
        took = wait_for(lambda: uav.metrics.rejected(Reason.REVOKED) >= 3, timeout=2.0)
        accepted = len(arrivals.seqs())
        wait_for(lambda: uav.metrics.rejected(Reason.REVOKED) >= 20, timeout=2.0)
    finally:
        streamer.stop()
    assert len(arrivals.seqs()) == accepted, "accepted from gcs1 after the revocation"
    assert arrivals.last_at() - revoked_at < 2.0
    assert uav.trust_sync.counters()["crl_accepted"] >= 1
    print(f"revoked sender refused {took:.3f} s after KeyService.revoke; "
          f"last accepted {arrivals.last_at() - revoked_at:.3f} s after")


# --- (b) the sender drops a revoked recipient and rotates --------------------------------


def test_publisher_rotates_away_from_a_revoked_recipient_without_loss_for_the_others(
        side: Fleetside, nodes: Nodes) -> None:
    members = side.members
    gcs = side.node(nodes, members.gcs)
    uav1 = side.node(nodes, members.uav)
    uav2 = side.node(nodes, side.uav2)
    kept, lost = Arrivals(), Arrivals()
    uav1.subscriber(ALL, kept)
    uav2.subscriber(ALL, lost)
    pub = gcs.publisher(ALL, block=True)
    streamer = Streamer(pub)
    try:
        wait_for(lambda: len(kept.seqs()) >= 5 and len(lost.seqs()) >= 5, timeout=5.0)
        assert rcpt_id(side.uav2) in recipient_ids(pub)
        revoked_at = time.monotonic()
        side.service.revoke("uav2")
        rotated = wait_for(lambda: rcpt_id(side.uav2) not in recipient_ids(pub), timeout=2.0)
        boundary = pub.seq  # every envelope after this one was sealed after the rotation
        wait_for(lambda: uav2.metrics.rejected(Reason.WRONG_RECIPIENT) >= 20, timeout=3.0)
    finally:
        last = streamer.stop()
    assert recipient_ids(pub) == {rcpt_id(members.uav)}
    # the revoked node opened nothing sealed after the rotation, and stopped within 2 s
    assert max(lost.seqs()) <= boundary
    assert lost.last_at() - revoked_at < 2.0
    # the node still valid lost nothing, across the rotation
    wait_for(lambda: max(kept.seqs()) == last, timeout=3.0)
    seqs = kept.seqs()
    assert seqs == list(range(seqs[0], last + 1))
    assert sum(uav1.metrics.snapshot()["rejected"].values()) == 0
    print(f"recipients rotated {rotated:.3f} s after KeyService.revoke; revoked node's "
          f"last message {lost.last_at() - revoked_at:.3f} s after")


def test_an_idle_publisher_rotates_too(side: Fleetside, nodes: Nodes) -> None:
    members = side.members
    gcs = side.node(nodes, members.gcs)
    pub = gcs.publisher(ALL)
    pub.put(b"once")  # then nothing: no put can trigger the re-resolution
    before = recipient_ids(pub)
    assert before == {rcpt_id(members.uav), rcpt_id(side.uav2)}
    side.service.revoke("uav2")
    took = wait_for(lambda: recipient_ids(pub) == {rcpt_id(members.uav)}, timeout=2.0)
    print(f"idle publisher rotated {took:.3f} s after KeyService.revoke")


# --- (c) key recovery refuses revoked recipients -------------------------------------------


def test_key_recovery_is_refused_to_a_revoked_recipient(side: Fleetside,
                                                        nodes: Nodes) -> None:
    members = side.members
    gcs = side.node(nodes, members.gcs)
    pub = gcs.publisher(ALL, key_repeat_seconds=30)
    pub.put(b"first")
    asker = side.client()
    key = key_keyexpr(members.gcs.sender_id, ALL)
    wait_for(lambda: list(iter_replies(asker, key, timeout=0.5)), timeout=5.0)
    # the revoked node as it sees itself: it still trusts gcs1 and holds its own keys
    stale = own_stores(members.fleet)
    receivers = {who.name: Receiver(trust=stale.trust, authorize=allow_all, clock=clock,
                                    decryption_key=who.decryption_key, started_at_us=clock())
                 for who in (members.uav, side.uav2)}
    side.service.revoke("uav2")
    wait_for(lambda: rcpt_id(side.uav2) not in recipient_ids(pub), timeout=2.0)

    # a revoked asker that says who it is: no reply at all, counted as a revoked refusal
    refused_before = gcs.metrics.get("key_refused")
    assert list(iter_replies(asker, key, payload=side.uav2.sender_id, timeout=0.5)) == []
    assert gcs.metrics.get("key_refused") == refused_before + 1
    assert gcs.metrics.rejected(Reason.REVOKED) >= 1
    # one that does not: the reply's key block is not wrapped for it
    anonymous = list(iter_replies(asker, key, timeout=0.5))
    assert anonymous
    with pytest.raises(Rejected) as exc:
        receivers["uav2"].open(anonymous[0], keyexpr=ALL)
    assert exc.value.reason is Reason.WRONG_RECIPIENT
    # a valid recipient that says who it is gets the key
    named = list(iter_replies(asker, key, payload=members.uav.sender_id, timeout=0.5))
    assert named
    assert receivers["uav1"].open(named[0], keyexpr=ALL).is_key
    assert gcs.metrics.get("key_refused") == refused_before + 1


# --- (d) no trust source: refuse to start, unless told so -----------------------------------


def _left_threads() -> list[str]:
    return [t.name for t in threading.enumerate()
            if t.name.startswith(("skyseal-trustsync", "skyseal-rx-", "skyseal-ticker-"))]


def test_a_node_with_no_key_service_refuses_to_start(members: Members, net: Net) -> None:
    lonely = net.listener()[0]
    stores = own_stores(members.fleet)
    with pytest.raises(NoTrustSourceError) as exc:
        SecureNode(lonely, members.uav, stores.trust, stores.authorize,
                   policies=stores.policies, options=NodeOptions(trust_wait_seconds=0.3))
    message = str(exc.value)
    assert "\n" not in message
    assert "no key service answered within 0.3 s" in message
    assert "static_trust=True" in message
    assert isinstance(exc.value, TransportConfigError)
    wait_for(lambda: not _left_threads(), timeout=5.0)  # its own TrustSync was closed
    # a trust store it cannot keep current: refused at once
    with pytest.raises(NoTrustSourceError, match="no trust source"):
        SecureNode(lonely, members.uav, StaticTrust(), allow_all)


def test_static_trust_is_the_explicit_opt_out(members: Members, net: Net,
                                              nodes: Nodes) -> None:
    a, b = net.pair()
    static = NodeOptions(static_trust=True, alerts=False, metrics_period=0)
    gcs = nodes.node(a, members.gcs, static=False, options=static)
    uav = nodes.node(b, members.uav, static=False, options=static)
    assert gcs.trust_sync is None
    got = Arrivals()
    uav.subscriber("fleet/uav1/cmd/**", got)
    pub = gcs.publisher("fleet/uav1/cmd/land", block=True)
    deadline = time.monotonic() + 5.0
    while not got.seqs() and time.monotonic() < deadline:
        pub.put(b"land")
        time.sleep(0.02)
    assert got.seqs()
    sync = TrustSync(a, members.fleet.trust, members.fleet.policies)
    with pytest.raises(TransportConfigError, match="exclude each other"):
        SecureNode(a, members.gcs2, members.fleet.trust, members.fleet.authorizer,
                   policies=members.fleet.policies, trust_sync=sync, options=static)


def test_a_callers_trustsync_is_followed_and_left_open(side: Fleetside, nodes: Nodes) -> None:
    members = side.members
    stores = own_stores(members.fleet)
    session = side.client()
    with TrustSync(session, stores.trust, stores.policies) as sync:
        node = nodes.node(session, members.uav, static=False, trust_sync=sync, options=QUIET,
                          **stores.kw())
        assert node.trust_sync is sync
        other = own_stores(members.fleet)
        with pytest.raises(TransportConfigError, match="own trust and policies"):
            SecureNode(session, members.gcs, other.trust, other.authorize,
                       policies=other.policies, trust_sync=sync, options=QUIET)
        node.close()
        side.service.revoke("gcs1")  # the caller's sync still runs after the node closed
        wait_for(lambda: sync.counters().get("crl_accepted", 0) >= 1, timeout=2.0)


def test_an_authorizer_over_another_policy_store_is_refused(side: Fleetside) -> None:
    """Policy updates reach ``policies=``; an authorizer reading another store would never
    see them (``Keystore.authorizer()`` next to ``Keystore.policies()`` is such a pair)."""
    stores, other = own_stores(side.members.fleet), own_stores(side.members.fleet)
    with pytest.raises(TransportConfigError, match="another policy store"):
        SecureNode(side.client(), side.members.uav, stores.trust, other.authorize,
                   policies=stores.policies, options=QUIET)
    wait_for(lambda: not _left_threads(), timeout=5.0)
