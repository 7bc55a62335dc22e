"""Fixtures for transport tests: real Zenoh sessions on 127.0.0.1, a fleet, secure nodes.

Every session listens or connects on ``tcp/127.0.0.1:<free port>`` with
multicast scouting off; every session and node is closed by its fixture.
The helpers tests call at run time (``wait_for``, ``prime``) live in the test
modules: ``import conftest`` would be ambiguous next to ``tests/conftest.py``.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field

import pytest

from skyseal.keyring import Fleet, NodeIdentity
from skyseal.lab import on_free_port
from skyseal.transport import NodeOptions, SecureNode, Session, SessionConfig

GRANTS = """
[[grant]]
role = "gcs"
publish = ["fleet/*/cmd/**", "@skyseal/alerts/${name}", "@skyseal/metrics/${name}"]
subscribe = ["fleet/*/telemetry/**", "@skyseal/alerts/*", "@skyseal/metrics/*"]

[[grant]]
role = "uav"
publish = ["fleet/${name}/telemetry/**", "@skyseal/alerts/${name}", "@skyseal/metrics/${name}"]
subscribe = ["fleet/${name}/cmd/**"]

[[grant]]
role = "rogue"
subscribe = ["fleet/${name}/**"]
"""
"""gcs commands UAVs and reads telemetry and alerts; a UAV takes only its own commands;
a rogue is a valid fleet member with no publish grant at all."""

NODE_THREADS = ("skyseal-rx-", "skyseal-recovery-", "skyseal-ticker-", "skyseal-trustsync")
"""Name prefixes of a SecureNode's threads (and of the TrustSync it makes for itself)."""


@dataclass
class Net:
    """Opens sessions and closes them at teardown."""

    sessions: list[Session] = field(default_factory=list)

    def open(self, config: SessionConfig) -> Session:
        session = Session(config)
        self.sessions.append(session)
        return session

    def listener(self, mode: str = "peer") -> tuple[Session, str]:
        """A session listening on a free port; returns it and its endpoint."""
        return on_free_port(lambda endpoint: self.open(SessionConfig(
            mode=mode, listen=(endpoint,), zenoh={"scouting/delay": 0})))  # type: ignore[arg-type]  # a wrong type on purpose

    def connector(self, endpoint: str, mode: str = "peer") -> Session:
        return self.open(SessionConfig(mode=mode, connect=(endpoint,),  # type: ignore[arg-type]  # a wrong type on purpose
                                       zenoh={"scouting/delay": 0}))

    def pair(self) -> tuple[Session, Session]:
        """Two peers, the second connected to the first."""
        a, endpoint = self.listener()
        return a, self.connector(endpoint)

    def close(self) -> None:
        for s in reversed(self.sessions):
            s.close()


@pytest.fixture
def net() -> Iterator[Net]:
    n = Net()
    try:
        yield n
    finally:
        n.close()


@dataclass
class Nodes:
    """Creates secure nodes and closes them (before their sessions) at teardown."""

    fleet: Fleet
    nodes: list[SecureNode] = field(default_factory=list)

    def node(self, session: Session, identity: NodeIdentity, *, static: bool = True,
             **kw: object) -> SecureNode:
        """A node over the shared in-memory fleet. ``static``: it follows no key service
        (the explicit opt-out; the tests change the fleet's stores directly). Pass
        ``static=False`` for a node that must follow a key service."""
        # senders here share this host's clock: no restart window to guard against,
        # unless the test asks for the guard (start_guard=True)
        options = kw.get("options") or NodeOptions()
        assert isinstance(options, NodeOptions)
        kw["options"] = dataclasses.replace(options,
                                            start_guard=bool(kw.pop("start_guard", False)))
        if static:
            options = kw.get("options") or NodeOptions()
            assert isinstance(options, NodeOptions)
            kw["options"] = dataclasses.replace(options, static_trust=True)
        kw.setdefault("policies", self.fleet.policies)
        trust = kw.pop("trust", self.fleet.trust)
        authorize = kw.pop("authorize", self.fleet.authorizer)
        node = SecureNode(session, identity, trust, authorize, **kw)  # type: ignore[arg-type]  # test-only keyword pass-through
        self.nodes.append(node)
        return node

    def close(self) -> None:
        for n in reversed(self.nodes):
            n.close()


@dataclass
class Members:
    fleet: Fleet
    gcs: NodeIdentity
    gcs2: NodeIdentity
    uav: NodeIdentity
    rogue: NodeIdentity


@pytest.fixture
def members() -> Members:
    fleet = Fleet.create(name="transport-test")
    m = Members(
        fleet=fleet,
        gcs=fleet.enroll("gcs1", role="gcs"),
        gcs2=fleet.enroll("gcs2", role="gcs"),
        uav=fleet.enroll("uav1", role="uav"),
        rogue=fleet.enroll("rogue1", role="rogue"),
    )
    fleet.set_policy(GRANTS)
    return m


@pytest.fixture
def nodes(members: Members, net: Net) -> Iterator[Nodes]:
    # depends on ``net`` so that nodes close before the sessions under them
    n = Nodes(members.fleet)
    try:
        yield n
    finally:
        n.close()
    left = [t.name for t in threading.enumerate() if t.name.startswith(NODE_THREADS)]
    assert not left, f"node threads still running after close(): {left}"

