"""The receive pipeline under junk, over real Zenoh on 127.0.0.1 (multicast scouting off).

The ingress filter runs on Zenoh's callback thread before any queue; the
scheduler serves streams that have verified before unknown or failing ones.
These tests check behaviour (what is delivered, what is rejected and why,
what is never hashed), never timings.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import threading
import time
from collections import Counter
from typing import TYPE_CHECKING

import pytest

import skyseal.crypto._stream as stream_module
import skyseal.transport._core as core_module
from skyseal.crypto import Reason, Sender
from skyseal.keyring import NodeIdentity
from skyseal.transport import NodeOptions, Publisher, Session
from skyseal.transport._core import ReceiveCore

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator

    from conftest import Members, Net, Nodes

CMD = "fleet/uav1/cmd/trajectory_setpoint"
QUIET = NodeOptions(alerts=False, metrics_period=0)


def wait_for(predicate: object, timeout: float = 5.0) -> bool:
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

    def spy(self: ReceiveCore, sub: int, keyexpr: str, data: bytes, now: float,  # noqa: PLR0917 - ReceiveCore.feed, self included
            source: float = math.nan) -> object:
        fed.append(len(data))
        return real_feed(self, sub, keyexpr, data, now, source)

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


class PacedJunk:
    """An attacker's thread: mixed junk at ``rate`` a second, kind after kind."""

    KINDS = ("garbage", "uncertified", "random_ids", "bad_signature", "oversized")

    def __init__(self, pub: Publisher, members: Members, clock: Callable[[], int], *,
                 rate: float) -> None:
        self.pub, self.rate, self.clock = pub, rate, clock
        stranger = NodeIdentity.generate("stranger", role="gcs")  # valid keys, no certificate
        forger = Sender(stranger.signing_key, clock=clock,
                        recipients=[members.uav.decryption_key.public()])
        self.pool = [forger.seal(b"\0" * 48, keyexpr=CMD) for _ in range(16)]
        self.big = forger.seal(b"\0" * 8192, keyexpr=CMD)  # over the route's cap
        self.gcs_id = members.gcs.sender_id
        self.sent: Counter[str] = Counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="test-junk", daemon=True)

    def _sample(self, kind: str, n: int) -> bytes:
        if kind == "garbage":
            return os.urandom(16 + n % 400)
        data = bytearray(self.big if kind == "oversized" else self.pool[n % len(self.pool)])
        data[32:40] = data[56:64] = (n + 1).to_bytes(8, "big")  # seq, and the nonce's
        data[40:48] = self.clock().to_bytes(8, "big")  # fresh: meets the check it aims at
        if kind == "random_ids":
            data[8:24] = os.urandom(16)
        elif kind in ("bad_signature", "oversized"):
            data[8:24] = self.gcs_id  # a certified, granted sender's id
        return bytes(data)

    def _run(self) -> None:
        start = time.monotonic()
        n = 0
        while not self._stop.is_set():
            kind = self.KINDS[n % len(self.KINDS)]
            self.pub.put(self._sample(kind, n))
            self.sent[kind] += 1
            n += 1
            delay = start + n / self.rate - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)

    def __enter__(self) -> PacedJunk:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5.0)


@pytest.mark.parametrize("inline", [False, True], ids=["worker", "inline"])
def test_paced_mixed_junk_leaves_every_setpoint_delivered(
        members: Members, net: Net, nodes: Nodes, *, injector: list[Publisher],
        inline: bool) -> None:
    uav_session, endpoint = net.listener()
    gcs_session = net.connector(endpoint)
    attacker = net.connector(endpoint)  # a plain Zenoh session: no keys at all
    looked_up: list[bytes] = []

    def nobody(sender_id: bytes) -> bool:  # a key service that knows none of them
        looked_up.append(sender_id)
        return False

    gcs = nodes.node(gcs_session, members.gcs, options=QUIET)
    # a small budget for unverified streams, so that the test can see it hold
    budget = dataclasses.replace(QUIET, unverified_rate=20.0)
    uav = nodes.node(uav_session, members.uav, options=budget, on_unknown_sender=nobody)
    got: list[bytes] = []
    uav.subscriber(CMD, lambda m: got.append(m.payload), max_payload=1024, inline=inline)
    pub = gcs.publisher(CMD, block=True)
    assert wait_for(lambda: pub.put(b"warm-up") and got)
    got.clear()
    evil = raw_publisher(attacker, CMD, injector)
    sent = [b"sp %d" % i for i in range(100)]
    with PacedJunk(evil, members, uav.clock, rate=500.0) as junk:
        start = flood_start = time.monotonic()
        for i, payload in enumerate(sent):  # 50 Hz for 2 s, under the junk
            pub.put(payload)
            delay = start + (i + 1) / 50 - time.monotonic()
            if delay > 0:
                time.sleep(delay)
    assert wait_for(lambda: len([p for p in got if p.startswith(b"sp")]) >= len(sent))
    assert [p for p in got if p.startswith(b"sp")] == sent  # every setpoint, in order
    assert wait_for(lambda: uav.metrics.rejected(Reason.BAD_SIGNATURE)
                    + uav.metrics.get("unverified_dropped") >= junk.sent["bad_signature"])
    elapsed = time.monotonic() - flood_start
    snap = uav.metrics.snapshot()
    r = snap["rejected"]
    # the ingress filter decided garbage and oversized samples on Zenoh's thread
    assert snap["filtered"] >= r["malformed"] + r["too_large"]
    assert r["too_large"] == junk.sent["oversized"]  # the route's cap, not a signature
    # forgeries under a certified id: a signature check each, but only within the budget
    # (20/s, 5 at once); the rest were dropped from the shared queue, never verified
    assert r["bad_signature"] <= 20 * elapsed + 5
    assert snap["unverified_dropped"] > 0
    assert sum(junk.sent.values()) >= 500  # the junk did flow
    assert r["malformed"] > 0
    assert r["unknown_sender"] > 0
    assert r["too_large"] > 0
    assert r["bad_signature"] > 0
    assert len(looked_up) <= 8 + 10 * 3  # look-ups at their rate, not the junk's
    assert snap["internal_error"] == 0
