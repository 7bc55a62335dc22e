"""Only the key service speaks on the key service's key expressions (issue 10).

A real Zenoh router on 127.0.0.1 with the access control ``write_zenoh_configs``
generates (default deny), every node a client from its generated config,
multicast scouting off. The key service runs on its own link (role
``keyservice``). An insider (a valid fleet link of role ``uav``) puts forged
updates on ``@skyseal/ks/updates/**`` and declares queryables on the key
service's keys; none of it reaches anyone, while the key service's own
publications, answers and revocations still do.

That a put was *dropped* is shown with a barrier, as in test_router.py: the
insider then puts on a key it is granted, to the same receiver, whose callback
runs on Zenoh's own thread in arrival order; once the barrier arrives the
dropped sample would have too.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from skyseal.keyring import (
    Fleet,
    FleetTrust,
    LinkNode,
    NodeIdentity,
    PolicyStore,
    parse_grants,
    write_zenoh_configs,
)
from skyseal.lab import free_port
from skyseal.transport import KeyService, Query, Router, Session, SessionConfig, TrustSync
from skyseal.transport._ksproto import KE_CRL, KE_ENROLL, KE_UPDATE_CRL, KE_UPDATE_POLICY

GRANTS = """
[[grant]]
role = "gcs"
publish = ["fleet/*/cmd/**"]
subscribe = ["fleet/*/telemetry/**"]

[[grant]]
role = "uav"
publish = ["fleet/${name}/telemetry/**"]
subscribe = ["fleet/${name}/cmd/**"]
"""
NODES = [LinkNode("gcs1", "gcs"), LinkNode("uav1", "uav"), LinkNode("insider", "uav"),
         LinkNode("keyservice", "keyservice")]
DEADLINE = 10.0


def wait_for(predicate: Callable[[], object], timeout: float = DEADLINE) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() >= deadline:
            raise AssertionError(f"not true within {timeout} s")
        time.sleep(0.01)


class Inbox:
    """``(keyexpr, payload)`` of every sample, in arrival order."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.items: list[tuple[str, bytes]] = []

    def on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def payloads(self) -> list[bytes]:
        with self._lock:
            return [p for _, p in self.items]

    def keyexprs(self) -> list[str]:
        with self._lock:
            return [k for k, _ in self.items]


@dataclass
class Rig:
    out: Path
    fleet: Fleet
    stack: contextlib.ExitStack
    service: KeyService
    ids: dict[str, NodeIdentity]

    def session(self, name: str) -> Session:
        return self.stack.enter_context(Session(SessionConfig.from_file(self.out / f"{name}.toml")))

    def watch(self, name: str, *keyexprs: str) -> Inbox:
        """A raw client of ``name`` whose callbacks run on Zenoh's thread, in order."""
        inbox = Inbox()
        z = zenoh.open(zenoh.Config.from_file(str(self.out / f"{name}.json5")))
        self.stack.callback(z.close)
        for k in keyexprs:
            z.declare_subscriber(k, zenoh.handlers.Callback(inbox.on, indirect=False))
        return inbox


@pytest.fixture
def rig(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Rig]:
    default_deny = getattr(request, "param", True)
    fleet = Fleet.create()
    ids = {name: fleet.enroll(name, role="uav") for name in ("uav1", "uav2", "rogue1")}
    fleet.revoke("rogue1")  # CRL number 1
    grants = parse_grants(GRANTS)
    fleet.set_policy(grants)
    port = free_port()
    out = tmp_path / "zenoh"
    write_zenoh_configs(fleet.authority, out=out, router_listen=[f"tls/127.0.0.1:{port}"],
                        nodes=NODES, grants=grants, default_deny=default_deny)
    with contextlib.ExitStack() as stack:
        stack.enter_context(Router.from_file(out / "router.json5"))
        ks_session = stack.enter_context(Session(SessionConfig.from_file(out / "keyservice.toml")))
        service = stack.enter_context(KeyService.from_fleet(ks_session, fleet,
                                                            publish_interval=0.2))
        yield Rig(out, fleet, stack, service, ids)


def test_only_the_key_service_puts_updates(rig: Rig) -> None:
    inbox = rig.watch("gcs1", "@skyseal/ks/updates/*", "fleet/*/telemetry/**")
    insider = rig.session("insider")
    # the key service's own publications get through the router
    wait_for(lambda: KE_UPDATE_CRL in inbox.keyexprs() and KE_UPDATE_POLICY in inbox.keyexprs())
    end = time.monotonic() + DEADLINE
    while b"ready" not in inbox.payloads():  # the insider's link and grant work
        assert time.monotonic() < end, "the insider's granted put never arrived"
        insider.put("fleet/insider/telemetry/x", b"ready")
        time.sleep(0.1)
    forged = {KE_UPDATE_CRL: b"forged-crl", KE_UPDATE_POLICY: b"forged-policy",
              "@skyseal/ks/updates/cert": b"forged-cert", "@skyseal/ks/**": b"wild-1",
              "@skyseal/ks/*/crl": b"wild-2", "@skyseal/**": b"wild-3"}
    for key, payload in forged.items():
        insider.put(key, payload)
    insider.put("fleet/insider/telemetry/x", b"barrier")
    wait_for(lambda: b"barrier" in inbox.payloads())
    got = inbox.payloads()
    assert not [p for p in forged.values() if p in got]


class Spy:
    """A queryable that counts what reaches it and answers with a rogue payload."""

    def __init__(self, session: Session, keyexpr: str) -> None:
        self.count = 0
        self._lock = threading.Lock()
        self.handle = session.serve(keyexpr, self._on)

    def _on(self, q: Query) -> None:
        with self._lock:
            self.count += 1
        q.reply(b"rogue")


@pytest.mark.parametrize("rig", [True, False], ids=["default-deny", "default-allow"],
                         indirect=True)
def test_only_the_key_service_serves_its_key_expressions(rig: Rig) -> None:
    """In both modes: in default-allow the query egress deny keeps every query from it."""
    insider = rig.session("insider")
    asker = rig.session("gcs1")
    spies = [Spy(insider, f"{KE_ENROLL}/*"), Spy(insider, KE_CRL), Spy(insider, "@skyseal/ks/**")]
    probe = Spy(insider, "@skyseal/key/probe/insider")  # a key every node may serve
    # the insider's declarations reached the router (they are handled in order)
    wait_for(lambda: asker.query("@skyseal/key/probe/insider", timeout=0.5))
    assert probe.count >= 1
    crl = rig.fleet.trust.revocations.current
    assert crl is not None
    replies = asker.query(KE_CRL, timeout=1.0)
    assert [r.payload for r in replies] == [crl.to_der()]  # the key service's answer only
    token_id = os.urandom(16).hex()
    asker.query(f"{KE_ENROLL}/{token_id}", payload=b"junk", timeout=1.0)
    assert [s.count for s in spies] == [0, 0, 0]  # not one enrollment request, no CRL query


def test_a_revocation_reaches_a_node_under_the_generated_acl(rig: Rig) -> None:
    uav = rig.fleet.trust.peers()
    target = next(p for p in uav if p.name == "uav2")
    trust = FleetTrust(rig.fleet.authority.certificate)
    cert = rig.fleet.trust.certificate(target.sender_id)
    assert cert is not None
    trust.add(cert)
    policies = PolicyStore(rig.fleet.authority.certificate)
    with TrustSync(rig.session("uav1"), trust, policies) as sync:
        wait_for(lambda: sync.synced and trust.revocations.current is not None)
        rig.service.revoke("uav2")
        wait_for(lambda: trust.peer(target.sender_id).revoked)  # type: ignore[union-attr]  # added above
        assert policies.current is not None


def test_epoch_kem_documents_pass_the_generated_acl(rig: Rig) -> None:
    """With rotating KEM keys on (docs/envelope-v1.md §5.1), uav1's epoch document reaches
    gcs1 through the generated default-deny router: gcs1 then wraps for uav1's epoch
    key, not the certificate key. Without the router's @skyseal/kem rules the document
    never arrives and gcs1 keeps wrapping for the certificate key."""
    from skyseal.keyring import PolicyAuthorizer  # noqa: PLC0415 - this test's own needs
    from skyseal.transport import NodeOptions, SecureNode  # noqa: PLC0415 - this test's own needs

    fleet = rig.fleet
    gcs_id, uav_id = fleet.enroll("gcs1", role="gcs"), rig.ids["uav1"]
    static = NodeOptions(static_trust=True, start_guard=False)
    gcs = rig.stack.enter_context(SecureNode(
        rig.session("gcs1"), gcs_id, fleet.trust, PolicyAuthorizer(fleet.policies),
        policies=fleet.policies, options=static))
    uav = rig.stack.enter_context(SecureNode(
        rig.session("uav1"), uav_id, fleet.trust, PolicyAuthorizer(fleet.policies),
        policies=fleet.policies,
        options=NodeOptions(static_trust=True, start_guard=False, kem_rotate_seconds=3600)))
    kem = uav._kem
    assert kem is not None
    pub = gcs.publisher("fleet/uav1/cmd/land", block=True)

    def wraps_for_epoch() -> bool:
        doc = kem.directory.current(uav.sender_id, uav.clock())
        pub.put(b"\x00probe")  # a put re-resolves the recipients
        return doc is not None and [k.rcpt_id for k in pub.recipients] == [
            doc.encryption_key.rcpt_id]

    wait_for(wraps_for_epoch)
