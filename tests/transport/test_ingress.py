"""The receive pipeline under junk, over real Zenoh on 127.0.0.1 (multicast scouting off).

The ingress filter runs on Zenoh's callback thread before any queue; the
scheduler serves streams that have verified before unknown or failing ones.
These tests check behaviour (what is delivered, what is rejected and why,
what is never hashed), never timings.
"""

from __future__ import annotations

import hashlib
from typing import TYPE_CHECKING

import pytest

import skyseal.crypto._stream as stream_module
import skyseal.transport._core as core_module
from skyseal.crypto import Reason, Sender
from skyseal.transport import NodeOptions, Publisher, Session
from skyseal.transport._core import ReceiveCore

if TYPE_CHECKING:
    from collections.abc import Iterator

    from conftest import Members, Net, Nodes

CMD = "fleet/uav1/cmd/trajectory_setpoint"
QUIET = NodeOptions(alerts=False, metrics_period=0)


def wait_for(predicate: object, timeout: float = 5.0) -> bool:
    import time  # noqa: PLC0415 - the one helper that sleeps

    deadline = time.monotonic() + timeout
    while not predicate():  # type: ignore[operator]  # a callable
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.005)
    return True


class BigHashes:
    """Stands in for ``hashlib``: counts SHA-256 over more than ``limit`` bytes."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.big = 0

    def sha256(self, data: bytes | memoryview = b"") -> object:
        if len(data) > self.limit:
            self.big += 1
        return hashlib.sha256(data)


@pytest.fixture
def injector() -> Iterator[list[Publisher]]:
    pubs: list[Publisher] = []
    yield pubs
    for p in pubs:
        p.close()


def raw_publisher(session: Session, keyexpr: str, pubs: list[Publisher]) -> Publisher:
    """An attacker's plain Zenoh publisher (blocking, so CPU contention drops nothing)."""
    pub = session.publisher(keyexpr, block=True)
    pubs.append(pub)
    return pub


@pytest.mark.parametrize("inline", [False, True], ids=["worker", "inline"])
def test_oversized_envelope_of_a_known_sender_is_too_large_and_never_copied_or_hashed(
        members: Members, net: Net, nodes: Nodes, *, injector: list[Publisher],
        monkeypatch: pytest.MonkeyPatch, inline: bool) -> None:
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs, options=QUIET)
    uav = nodes.node(b, members.uav, options=QUIET)
    got: list[bytes] = []
    uav.subscriber(CMD, lambda m: got.append(m.payload), max_payload=1024, inline=inline)
    pub = gcs.publisher(CMD, block=True)
    assert wait_for(lambda: pub.put(b"warm-up") and got)
    # a valid envelope of a certified, granted sender: only its size is wrong
    big = Sender(members.gcs.signing_key, clock=uav.clock,
                 recipients=[members.uav.decryption_key.public()]).seal(
        b"\0" * 65536, keyexpr=CMD)
    fed: list[int] = []
    real_feed = ReceiveCore.feed

    def spy(self: ReceiveCore, sub: int, keyexpr: str, data: bytes, now: float) -> object:
        fed.append(len(data))
        return real_feed(self, sub, keyexpr, data, now)

    hashes = BigHashes(limit=4096)
    monkeypatch.setattr(ReceiveCore, "feed", spy)
    monkeypatch.setattr(stream_module, "hashlib", hashes)
    monkeypatch.setattr(core_module, "hashlib", hashes)
    raw_publisher(a, CMD, injector).put(big)
    assert wait_for(lambda: uav.metrics.rejected(Reason.TOO_LARGE) == 1)
    assert uav.metrics.get("filtered") == 1
    assert hashes.big == 0  # neither the receiver nor the fan-out hashed it
    assert all(n <= 4096 for n in fed)  # Zenoh's buffer was never copied into the core
    got.clear()
    assert wait_for(lambda: pub.put(b"after") and b"after" in got)
    assert uav.metrics.get("internal_error") == 0
