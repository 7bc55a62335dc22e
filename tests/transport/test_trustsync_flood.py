"""A flood on the update keys cannot withhold a revocation (issue 10, docs/keyservice.md).

The TrustSync here runs over a stand-in session (no Zenoh): the test calls
the update callback exactly as Zenoh's thread would, from a thread of its
own and as fast as Python goes, and the stand-in answers the refresh
queries with whatever the "service" currently serves and counts them.
"""

from __future__ import annotations

import os
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import cast

import pytest

from skyseal.keyring import Authority, Fleet, FleetTrust, NodeIdentity, PolicyStore
from skyseal.transport import Session, TrustSync
from skyseal.transport._ksproto import KE_CRL, KE_POLICY, KE_UPDATE_CRL, KE_UPDATES

DEADLINE = 10.0


def wait_for(predicate: Callable[[], object], timeout: float = DEADLINE) -> None:
    """Poll ``predicate`` until it holds; fail at the deadline."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() >= deadline:
            raise AssertionError(f"not true within {timeout} s")
        time.sleep(0.005)


@dataclass(frozen=True)
class _Reply:
    payload: bytes


class _Handle:
    def close(self) -> None:
        pass


class FakeSession:
    """What TrustSync uses of a Session: ``subscribe`` and ``replies``."""

    def __init__(self) -> None:
        self.answers: dict[str, list[bytes]] = {}
        self.queries: Counter[str] = Counter()
        self.callback: Callable[[str, bytes], None] | None = None
        self._lock = threading.Lock()

    def subscribe(self, keyexpr: str, callback: Callable[[str, bytes], None]) -> _Handle:
        assert keyexpr == f"{KE_UPDATES}/*"
        self.callback = callback
        return _Handle()

    def replies(self, selector: str, *, payload: bytes | None = None,
                timeout: float = 1.0) -> Iterator[_Reply]:
        with self._lock:
            self.queries[selector] += 1
            served = list(self.answers.get(selector, ()))
        for p in served:
            yield _Reply(p)

    def serve(self, selector: str, payloads: list[bytes]) -> None:
        with self._lock:
            self.answers[selector] = list(payloads)

    def count(self, selector: str) -> int:
        with self._lock:
            return self.queries[selector]


class Flood:
    """A thread that calls the update callback with ``payloads`` in a loop until stopped."""

    def __init__(self, callback: Callable[[str, bytes], None], payloads: list[bytes]) -> None:
        self.sent = 0
        self._stop = threading.Event()
        self._callback = callback
        self._payloads = payloads
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            for p in self._payloads:
                self._callback(KE_UPDATE_CRL, p)
                self.sent += 1

    def __enter__(self) -> Flood:
        self._thread.start()
        wait_for(lambda: self.sent >= 2000)  # it is flooding before the test goes on
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=DEADLINE)

    @property
    def running(self) -> bool:
        return self._thread.is_alive() and not self._stop.is_set()


@dataclass
class World:
    fleet: Fleet
    uav: NodeIdentity
    session: FakeSession
    trust: FleetTrust
    policies: PolicyStore
    crls: list[bytes]  # crls[n] is CRL number n (DER); crls[0] unused

    def sync(self, **kw: float) -> TrustSync:
        return TrustSync(cast(Session, self.session), self.trust, self.policies,
                         refresh_interval=kw.get("refresh_interval", 0.2), query_timeout=0.1)


@pytest.fixture
def world() -> World:
    fleet = Fleet.create()
    uav = fleet.enroll("uav1", role="uav")
    for name in ("rogue1", "rogue2", "rogue3"):
        fleet.enroll(name, role="uav")
    crls = [b""] + [fleet.revoke(name).to_der() for name in ("rogue1", "rogue2", "rogue3")]
    crls.append(fleet.revoke("uav1").to_der())  # number 4 revokes uav1
    assert uav.certificate is not None
    trust = FleetTrust(fleet.authority.certificate, certificates=[uav.certificate])
    policies = PolicyStore(fleet.authority.certificate)
    session = FakeSession()
    session.serve(KE_CRL, [crls[2]])  # what the service answers queries with, for now
    return World(fleet, uav, session, trust, policies, crls)


def uav_revoked(w: World) -> bool:
    peer = w.trust.peer(w.uav.sender_id)
    return peer is not None and peer.revoked


def test_a_flood_of_old_and_duplicate_crls_cannot_withhold_a_newer_one(world: World) -> None:
    w = world
    with w.sync() as sync:
        crl = w.trust.revocations.current
        assert crl is not None
        assert crl.number == 2
        assert w.session.callback is not None
        # older (validly signed) and replays of the current one, as fast as one thread goes
        with Flood(w.session.callback, [w.crls[1], w.crls[2]]) as flood:
            refreshes = w.session.count(KE_CRL)
            w.session.callback(KE_UPDATE_CRL, w.crls[4])  # the revocation, once
            wait_for(lambda: uav_revoked(w))
            # the refresh keeps its own schedule while the flood goes on
            wait_for(lambda: w.session.count(KE_CRL) >= refreshes + 3)
            assert flood.running
        crl = w.trust.revocations.current
        assert crl is not None
        assert crl.number == 4  # only the push could bring it: queries still answer number 2
        counts = sync.counters()
    assert counts["crl_accepted"] == 2  # the start's answer and the push
    assert counts["crl_prechecked"] >= 2000  # the flood, dropped before any queue
    assert counts["refreshes"] >= 3
    assert counts.get("errors", 0) == 0


def test_replays_of_the_current_crl_do_not_keep_sync_age_young(world: World) -> None:
    w = world
    with w.sync() as sync:
        assert sync.synced
        assert w.session.callback is not None
        w.session.serve(KE_CRL, [])  # the service's answers are withheld from now on
        with Flood(w.session.callback, [w.crls[2], w.crls[1]]) as flood:
            wait_for(lambda: (sync.sync_age() or 0.0) > 1.0)
            assert flood.running
            unchanged = sync.counters()["crl_unchanged"]
            assert unchanged >= 1000  # the replays did arrive (and were recognised as copies)
            # the answers come back: the next refresh verifies the current CRL again
            w.session.serve(KE_CRL, [w.crls[2]])
            wait_for(lambda: (sync.sync_age() or 99.0) < 0.5)
        crl = w.trust.revocations.current
        assert crl is not None
        assert crl.number == 2


def test_a_newer_crl_restarts_sync_age_and_a_fresh_answer_does_too(world: World) -> None:
    w = world
    w.session.serve(KE_CRL, [])
    w.session.serve(KE_POLICY, [])
    sync = w.sync(refresh_interval=60.0)
    assert sync.sync_age() is None
    with sync:
        assert not sync.synced  # nothing answered
        assert w.session.callback is not None
        w.session.callback(KE_UPDATE_CRL, w.crls[3])  # a verified, newer document
        wait_for(lambda: sync.synced)
        age = sync.sync_age()
        since = time.monotonic()
        assert age is not None
        w.session.callback(KE_UPDATE_CRL, w.crls[3])  # the same again: a copy, no news
        wait_for(lambda: sync.counters().get("crl_unchanged", 0) == 1)
        waited = time.monotonic() - since
        later = sync.sync_age()
        assert later is not None
        assert later >= age + waited  # still counted from the first verification
        w.session.serve(KE_CRL, [w.crls[3]])
        assert sync.refresh()  # the service's own answer to a query: heard from for sure
        fresh = sync.sync_age()
        assert fresh is not None
        assert fresh < later


def test_the_newest_pending_document_is_verified_first_and_alone(world: World) -> None:
    w = world
    sync = w.sync(refresh_interval=60.0)
    cb = sync._on_update  # driven as Zenoh would, before the worker runs
    for n in (3, 1, 4, 3, 4):
        cb(KE_UPDATE_CRL, w.crls[n])
    counts = sync.counters()
    assert counts["crl_coalesced"] == 4  # 1 (older than 3), 3 (superseded by 4), 3, 4 (copies)
    assert "crl_accepted" not in counts
    with sync:  # the start's query answers number 2; then the worker takes number 4 only
        wait_for(lambda: uav_revoked(w))
        wait_for(lambda: sync.counters().get("crl_accepted", 0) == 2)
        cb(KE_UPDATE_CRL, w.crls[3])  # older than the verified 4: dropped on the callback
        cb(KE_UPDATE_CRL, w.crls[4])
        counts = sync.counters()
    assert counts["crl_prechecked"] == 2
    assert counts["crl_refused"] == 1
    assert counts["crl_unchanged"] == 1
    assert counts["crl_accepted"] == 2  # 3 was never verified


def test_forged_and_junk_updates_are_refused_once_then_dropped_unverified(world: World) -> None:
    w = world
    foreign = Fleet(Authority.create(name=w.fleet.authority.name))  # same name, other key
    for name in ("a", "b", "c", "d", "e", "f"):
        foreign.enroll(name, role="uav")
    forged = [foreign.revoke(name).to_der() for name in ("a", "b", "c", "d", "e", "f")]
    with w.sync(refresh_interval=60.0) as sync:
        assert w.session.callback is not None
        cb = w.session.callback
        cb(KE_UPDATE_CRL, forged[5])  # claims number 6: pending, then refused by the worker
        wait_for(lambda: sync.counters().get("crl_refused", 0) == 1)
        huge = b"x" * (5 << 20)
        for _ in range(100):
            cb(KE_UPDATE_CRL, forged[5])  # remembered: one hash each, never verified again
            cb(KE_UPDATE_CRL, os.urandom(64))
            cb(KE_UPDATE_CRL, b"\x30\x82" + os.urandom(40))
            cb(KE_UPDATE_CRL, huge)  # over the CRL size limit
        counts = sync.counters()
        crl = w.trust.revocations.current
        assert crl is not None
        assert crl.number == 2
    assert counts["crl_refused"] == 401
    assert counts["crl_prechecked"] == 400
    assert counts.get("errors", 0) == 0
