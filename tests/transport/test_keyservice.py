"""KeyService and TrustSync over real Zenoh sessions on 127.0.0.1 (docs/keyservice.md)."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from skyseal.keyring import (
    Authority,
    Fleet,
    FleetTrust,
    Keystore,
    NodeIdentity,
    PolicyStore,
    RevocationReason,
    parse_grants,
)
from skyseal.transport import (
    KeyService,
    KeyServiceEvent,
    Message,
    NodeOptions,
    Query,
    Session,
    TrustSync,
)
from skyseal.transport._ksproto import (
    KE_CERT_ID,
    KE_CRL,
    KE_UPDATE_CRL,
    KE_UPDATE_POLICY,
    iter_replies,
)

if TYPE_CHECKING:
    from conftest import Members, Net, Nodes

MORE_GRANTS = '[[grant]]\nrole = "uav"\npublish = ["fleet/${name}/status"]\n'


def wait_for(predicate: Callable[[], object], timeout: float = 3.0) -> float:
    """Poll ``predicate`` on a deadline; returns the seconds it took, fails on the deadline."""
    start = time.monotonic()
    deadline = start + timeout
    while not predicate():
        if time.monotonic() >= deadline:
            raise AssertionError(f"not true within {timeout} s")
        time.sleep(0.005)
    return time.monotonic() - start


OUR_THREADS = ("skyseal-ks-", "skyseal-trustsync")


@pytest.fixture(autouse=True)
def no_threads_left() -> Iterator[None]:
    """Every KeyService and TrustSync a test starts has stopped its threads when it ends."""
    yield
    wait_for(lambda: not [t for t in threading.enumerate() if t.name.startswith(OUR_THREADS)],
             timeout=5.0)


def stores(fleet: Fleet) -> tuple[FleetTrust, PolicyStore]:
    """An empty trust store and policy store bound to the fleet's authority (a new node's)."""
    return FleetTrust(fleet.authority.certificate), PolicyStore(fleet.authority.certificate)


@pytest.fixture
def wired(net: Net) -> tuple[Session, Session, str]:
    """The service's session (listening peer) and a node's session (client of it)."""
    service, endpoint = net.listener()
    return service, net.connector(endpoint, mode="client"), endpoint


@pytest.fixture
def service(members: Members, wired: tuple[Session, Session, str]) -> Iterator[KeyService]:
    members.fleet.revoke("rogue1")  # a first CRL (number 1)
    with KeyService.from_fleet(wired[0], members.fleet, publish_interval=0.25) as ks:
        yield ks


class Spy:
    """A queryable that counts the queries it sees and answers with ``replies``."""

    def __init__(self, session: Session, keyexpr: str, replies: Callable[[Query], list[bytes]]
                 ) -> None:
        self.count = 0
        self._lock = threading.Lock()
        self._replies = replies
        self.handle = session.serve(keyexpr, self._on)

    def _on(self, q: Query) -> None:
        with self._lock:
            self.count += 1
        for payload in self._replies(q):
            q.reply(payload)


def wait_declared(session: Session, keyexpr: str) -> None:
    """Wait until a queryable on ``keyexpr`` answers ``session`` (declarations propagate)."""
    wait_for(lambda: any(True for _ in iter_replies(session, keyexpr, timeout=0.5)))


# --- start, fetch on demand ------------------------------------------------------------


def test_start_fetches_policy_and_crl(members: Members, wired: tuple[Session, Session, str],
                                      service: KeyService) -> None:
    trust, policies = stores(members.fleet)
    with TrustSync(wired[1], trust, policies) as sync:
        wait_for(lambda: policies.current is not None and trust.revocations.current is not None)
        assert sync.synced
        age = sync.sync_age()
        assert age is not None
        assert age < 3
    current = members.fleet.policies.current
    assert current is not None
    assert policies.current is not None
    assert policies.current.serial == current.serial
    crl = trust.revocations.current
    assert crl is not None
    assert crl.number == 1
    assert len(trust) == 0  # certificates come on demand


def test_unknown_sender_is_fetched_on_demand(members: Members,
                                             wired: tuple[Session, Session, str],
                                             service: KeyService) -> None:
    trust, policies = stores(members.fleet)
    with TrustSync(wired[1], trust, policies) as sync:
        wait_declared(wired[1], f"{KE_CERT_ID}/{members.gcs.sender_id.hex()}")
        assert trust.peer(members.gcs.sender_id) is None
        assert sync.fetch_sender(members.gcs.sender_id)
        peer = trust.peer(members.gcs.sender_id)
        assert peer is not None
        assert (peer.name, peer.role, peer.revoked) == ("gcs1", "gcs", False)
        assert sync.fetch_sender(members.gcs.sender_id)  # known now: no second query
        assert sync.counters()["fetch_ok"] == 1
        # a revoked sender is fetched too, so that receivers reject it as REVOKED
        assert sync.fetch_sender(members.rogue.sender_id)
        rogue = trust.peer(members.rogue.sender_id)
        assert rogue is not None
        assert rogue.revoked
        assert sync.fetch_name("uav1") == 1
        assert trust.peer(members.uav.sender_id) is not None


def test_junk_sender_ids_cause_bounded_queries(members: Members,
                                               wired: tuple[Session, Session, str]) -> None:
    service_session, node_session, _ = wired
    spy = Spy(service_session, f"{KE_CERT_ID}/*", lambda q: [])
    wait_for(lambda: any(True for _ in iter_replies(node_session, f"{KE_CERT_ID}/x",
                                                     timeout=0.2)) or spy.count > 0)
    spy.count = 0
    trust, policies = stores(members.fleet)
    sync = TrustSync(node_session, trust, policies, max_failed_ids=4, failed_ttl=0.5,
                     fetch_interval=1.0)
    with sync:
        junk = [os.urandom(16) for _ in range(50)]
        assert not any(sync.fetch_sender(sid) for sid in junk)
        assert spy.count == 4  # the cap of remembered failures
        assert not sync.fetch_sender(junk[0])  # remembered: no query
        assert spy.count == 4
        for bad in (b"", b"\x00" * 15, b"\x00" * 17, "not bytes"):
            assert not sync.fetch_sender(bad)  # type: ignore[arg-type]  # a wrong type on purpose
        assert spy.count == 4
        # after the expiry, an id may be tried again, once per fetch interval
        time.sleep(0.55)
        assert not sync.fetch_sender(junk[10])
        assert spy.count == 5
        # concurrent callers for one id share one query
        fresh = os.urandom(16)
        time.sleep(0.55)
        threads = [threading.Thread(target=sync.fetch_sender, args=(fresh,)) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert spy.count == 6
        counts = sync.counters()
        assert counts["fetch_failed"] == 6
        assert counts["fetch_limited"] >= 47


def test_forged_and_foreign_certificates_from_a_rogue_are_refused(
        members: Members, wired: tuple[Session, Session, str], net: Net) -> None:
    service_session, node_session, endpoint = wired
    rogue_session = net.connector(endpoint, mode="client")
    victim = members.gcs
    foreign = Authority.create(name=members.fleet.authority.name)  # same name, other key
    foreign_cert = foreign.issue(victim.request())  # the victim's own keys, wrong issuer
    other_cert = members.uav.certificate  # genuine, but for another sender id
    assert other_cert is not None
    served = [b"junk", foreign_cert.to_der(), other_cert.to_der(), b"\x30" * 70000]
    Spy(rogue_session, f"{KE_CERT_ID}/*", lambda q: served)
    trust, policies = stores(members.fleet)
    with TrustSync(node_session, trust, policies, fetch_interval=0.05, failed_ttl=0.05) as sync:
        wait_for(lambda: any(True for _ in iter_replies(node_session, f"{KE_CERT_ID}/x",
                                                         timeout=0.5)))
        assert not sync.fetch_sender(victim.sender_id)
        assert trust.peer(victim.sender_id) is None
        assert trust.peer(members.uav.sender_id) is None  # a certificate nobody asked for
        assert sync.counters()["fetch_refused"] == 4
        # with the real service on the network too, the rogue cannot hide its answer
        with KeyService.from_fleet(service_session, members.fleet):
            time.sleep(0.06)  # past the failed-id expiry
            wait_for(lambda: sync.fetch_sender(victim.sender_id), timeout=3.0)
        peer = trust.peer(victim.sender_id)
        assert peer is not None
        assert peer.name == "gcs1"
        cert = trust.certificate(victim.sender_id)
        assert cert == victim.certificate


# --- revocation and policy updates ----------------------------------------------------------


def test_revocation_reaches_a_node_within_two_seconds(
        members: Members, wired: tuple[Session, Session, str], service: KeyService) -> None:
    uav_cert = members.uav.certificate
    assert uav_cert is not None
    trust, policies = stores(members.fleet)
    trust.add(uav_cert)
    with TrustSync(wired[1], trust, policies) as sync:
        wait_for(lambda: sync.synced)
        wait_for(lambda: sync.counters().get("crl_unchanged", 0) >= 1)  # updates flow
        started = time.monotonic()
        service.revoke("uav1", reason=RevocationReason.KEY_COMPROMISE)
        elapsed = wait_for(lambda: trust.peer(members.uav.sender_id).revoked,  # type: ignore[union-attr]  # a None here fails the test anyway
                           timeout=2.0)
        assert elapsed < 2.0
        assert time.monotonic() - started < 2.0
        crl = trust.revocations.current
        assert crl is not None
        assert crl.number == 2
        assert sync.counters()["crl_accepted"] >= 1


def test_crl_and_policy_are_republished_periodically(
        members: Members, wired: tuple[Session, Session, str], service: KeyService) -> None:
    seen: list[str] = []
    handle = wired[1].subscribe(f"{KE_UPDATE_CRL}", lambda k, p: seen.append(k))
    handle2 = wired[1].subscribe(f"{KE_UPDATE_POLICY}", lambda k, p: seen.append(k))
    try:
        wait_for(lambda: seen.count(KE_UPDATE_CRL) >= 3 and seen.count(KE_UPDATE_POLICY) >= 3,
                 timeout=3.0)
    finally:
        handle.close()
        handle2.close()


def test_periodic_query_recovers_a_missed_update(
        members: Members, wired: tuple[Session, Session, str]) -> None:
    """No publication at all (a fake service that only answers queries): refresh catches up."""
    fleet = members.fleet
    first = fleet.revoke("rogue1")
    served = [first.to_der()]
    Spy(wired[0], KE_CRL, lambda q: list(served))
    trust, policies = stores(fleet)
    with TrustSync(wired[1], trust, policies, refresh_interval=0.2) as sync:
        wait_for(lambda: trust.revocations.current is not None)
        served[0] = fleet.revoke("uav1").to_der()  # missed: nothing is published
        wait_for(lambda: trust.revocations.current.number == 2,  # type: ignore[union-attr]  # a None here fails the test anyway
                 timeout=2.0)
        assert sync.counters()["crl_accepted"] == 2


def test_policy_update_applies_and_older_serials_replayed_change_nothing(
        members: Members, wired: tuple[Session, Session, str], service: KeyService,
        net: Net) -> None:
    fleet = members.fleet
    old_policy = fleet.policies.current
    old_crl = fleet.trust.revocations.current
    assert old_policy is not None
    assert old_crl is not None
    trust, policies = stores(fleet)
    with TrustSync(wired[1], trust, policies) as sync:
        wait_for(lambda: policies.current is not None and trust.revocations.current is not None)
        new_policy = service.set_policy(MORE_GRANTS)
        service.revoke("uav1")
        wait_for(lambda: policies.current.serial == new_policy.serial  # type: ignore[union-attr]  # a None here fails the test anyway
                 and trust.revocations.current.number == 2, timeout=2.0)  # type: ignore[union-attr]  # a None here fails the test anyway
        assert policies.current is not None
        assert len(policies.current.grants) == 1
        # an attacker replays the older documents on the update keys
        attacker = net.connector(wired[2], mode="client")
        foreign = Authority.create()
        forged = foreign.sign_policy(parse_grants(MORE_GRANTS), serial=99)
        before = sync.counters()
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            attacker.put(KE_UPDATE_POLICY, old_policy.to_bytes())
            attacker.put(KE_UPDATE_CRL, old_crl.to_der())
            attacker.put(KE_UPDATE_POLICY, forged.to_bytes())
            counts = sync.counters()
            if (counts.get("policy_refused", 0) - before.get("policy_refused", 0) >= 2
                    and counts.get("crl_refused", 0) - before.get("crl_refused", 0) >= 1):
                break
            time.sleep(0.02)
        else:
            raise AssertionError(f"replays not seen: {sync.counters()}")
        assert policies.current.serial == new_policy.serial
        assert trust.revocations.current.number == 2  # type: ignore[union-attr]  # a None here fails the test anyway
        peer = trust.peer(members.uav.sender_id)
        assert peer is None or peer.revoked


def test_new_certificates_are_pushed_to_nodes(
        members: Members, wired: tuple[Session, Session, str], service: KeyService) -> None:
    trust, policies = stores(members.fleet)
    with TrustSync(wired[1], trust, policies) as sync:
        wait_for(lambda: sync.counters().get("crl_unchanged", 0) >= 1)
        newcomer = members.fleet.enroll("uav9", role="uav")
        assert newcomer.certificate is not None
        assert service.add_certificate(newcomer.certificate)
        assert not service.add_certificate(newcomer.certificate)
        wait_for(lambda: trust.peer(newcomer.sender_id) is not None, timeout=2.0)
        assert sync.counters()["cert_accepted"] == 1


# --- a keystore-backed service ----------------------------------------------------------------


def test_keystore_service_publishes_a_revocation_made_by_another_process(
        tmp_path: Path, wired: tuple[Session, Session, str]) -> None:
    ks = Keystore(tmp_path / "authority")
    authority = Authority.create(name="ks-fleet")
    ks.create_authority(authority, unprotected=True)
    uav = NodeIdentity.generate("uav1", role="uav")
    cert, _ = ks.issue(authority, uav.request(), role="uav")
    events: list[KeyServiceEvent] = []
    trust = FleetTrust(authority.certificate, certificates=[cert])
    policies = PolicyStore(authority.certificate)
    with KeyService.from_keystore(wired[0], ks, publish_interval=0.2,
                                  on_event=events.append) as service, \
            TrustSync(wired[1], trust, policies) as sync:
        assert service.certificates() == [cert]
        wait_for(lambda: sync.synced)
        # `skyseal keys revoke uav1` in another terminal: another Keystore object, same files
        Keystore(ks.root).revoke(ks.load_authority(), [cert.serial])
        elapsed = wait_for(lambda: trust.peer(uav.sender_id).revoked,  # type: ignore[union-attr]  # a None here fails the test anyway
                           timeout=2.0)
        assert elapsed < 2.0
        # and a revocation through the service lands in the keystore
        other = NodeIdentity.generate("uav2", role="uav")
        cert2, _ = ks.issue(authority, other.request(), role="uav")
        wait_for(lambda: len(service.certificates()) == 2)
        service.revoke("uav2")
        crl = ks.revocations()
        assert crl is not None
        assert crl.is_revoked(cert2.serial)
        assert crl.number == 3
    revoked = [e for e in events if e.kind == "revoked"]
    assert [e.name for e in revoked] == ["uav1", "uav2"]
    assert str(revoked[0]).startswith("revoked uav1 role=uav serial=")


# --- the secure subscriber's hook -------------------------------------------------------------


def test_secure_node_learns_an_unknown_sender_through_fetch_sender(
        members: Members, net: Net, nodes: Nodes) -> None:
    fleet = members.fleet
    a, endpoint = net.listener()
    b = net.connector(endpoint)
    trust, policies = stores(fleet)
    assert members.uav.certificate is not None
    trust.add(members.uav.certificate)
    with KeyService.from_fleet(a, fleet), TrustSync(b, trust, policies) as sync:
        wait_for(lambda: policies.current is not None)
        quiet = NodeOptions(alerts=False, metrics_period=0)
        gcs = nodes.node(a, members.gcs, options=quiet)
        uav = nodes.node(b, members.uav, trust=trust, policies=policies,
                         authorize=fleet.authorizer, on_unknown_sender=sync.fetch_sender,
                         options=quiet)
        got: list[Message] = []
        uav.subscriber("fleet/uav1/cmd/**", got.append)
        pub = gcs.publisher("fleet/uav1/cmd/land", block=True)
        deadline = time.monotonic() + 5.0
        while not got and time.monotonic() < deadline:
            pub.put(b"land now")
            time.sleep(0.05)
        assert got, f"nothing delivered: {uav.metrics.snapshot()}"
        assert got[0].payload == b"land now"
        assert got[0].sender == "gcs1"
        assert trust.peer(members.gcs.sender_id) is not None
        assert sync.counters()["fetch_ok"] == 1
