"""Shared fixtures: an injectable clock and small fleets of crypto identities."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from skyseal.crypto import (
    DecryptionKey,
    Family,
    Peer,
    Receiver,
    Sender,
    SigningKey,
    StaticTrust,
    allow_all,
)

T0 = 1_800_000_000_000_000  # µs since the Unix epoch: a fixed start for fake clocks


class FakeClock:
    """A clock that moves only when told to (µs since the Unix epoch)."""

    def __init__(self, start: int = T0) -> None:
        self.now = start

    def __call__(self) -> int:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += int(seconds * 1_000_000)


@dataclass
class Node:
    name: str
    role: str
    signing: SigningKey
    decryption: DecryptionKey

    def peer(self, **kw: object) -> Peer:
        return Peer(
            name=self.name,
            role=self.role,
            verify_key=self.signing.public(),
            encryption_key=self.decryption.public(),
            **kw,  # type: ignore[arg-type]  # test-only pass-through of Peer fields
        )


def make_node(name: str, role: str, family: Family = Family.ED25519) -> Node:
    return Node(name, role, SigningKey.generate(family), DecryptionKey.generate(family))


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture(params=[Family.ED25519, Family.P256, Family.PQ], ids=lambda f: f.value)
def family(request: pytest.FixtureRequest) -> Family:
    return request.param  # type: ignore[no-any-return]  # pytest's param is Any


@dataclass
class Pair:
    gcs: Node
    uav: Node
    trust: StaticTrust
    sender: Sender
    receiver: Receiver
    clock: FakeClock


def make_pair(clock: FakeClock, family: Family = Family.ED25519, *, signed: bool = False,
              **receiver_kw: object) -> Pair:
    gcs, uav = make_node("gcs1", "gcs", family), make_node("uav1", "uav", family)
    trust = StaticTrust([gcs.peer()])
    suite = f"{family.value}-signed" if signed else family.value
    sender = Sender(gcs.signing, clock=clock, suite=suite,
                    recipients=() if signed else [uav.decryption.public()])
    receiver = Receiver(trust=trust, authorize=receiver_kw.pop("authorize", allow_all),  # type: ignore[arg-type]  # test-only keyword pass-through
                        clock=clock, decryption_key=uav.decryption, suites=[suite],
                        **{"started_at_us": clock(), **receiver_kw})  # type: ignore[arg-type]  # test-only keyword pass-through
    return Pair(gcs, uav, trust, sender, receiver, clock)


@pytest.fixture
def pair(clock: FakeClock) -> Pair:
    return make_pair(clock)
