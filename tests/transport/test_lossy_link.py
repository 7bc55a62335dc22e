"""A secure stream over a lossy link, through skyseal.lab's impairment proxy: no false rejects.

The wireless hop is impaired as the benches' lossy-link series is (20 % loss,
50 ± 20 ms, 5 % reorder, 1 % duplicates, both directions, seeded): a ground
station (client) reaches a router through the proxy, the drone's node is on
the router's loopback side. A 50 Hz setpoint stream runs for a few seconds and
its content key rotates in the middle (``rotate_after_seconds``).

What must hold, for every link: no legitimate sample is rejected for any
reason — in particular no ``unknown_key`` after the rotation (the key block
burst, its repeats and key queries recover a lost announcement within the
hold) and no ``late`` (``max_age`` is sized above the link's delay: 2 s for
UDP, whose samples are never retransmitted, 5 s for QUIC, whose
retransmissions after a burst of losses can take over a second).

- UDP: Zenoh 1.x's UDP link is best effort (no hop-to-hop retransmission),
  and its receiver discards a datagram that arrives after a later one, so
  delivery is about (1 - loss)(1 - reorder) ≈ 76 %: asserted ≥ 65 %, four
  standard deviations below, for 200 samples.
- QUIC: streams are reliable; with a publisher that blocks under congestion
  (``block=True``) every sample arrives (a dropping publisher can lose some on
  the sending side when QUIC's window is full: that is Zenoh's congestion
  control, not the link).

And after a blackout on a reliable link (TCP, as the routers' backbone is),
the samples queued during it arrive over age: they are reported ``late``
(authentic), never ``stale``, in metrics and alerts.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from skyseal.crypto import Reason
from skyseal.lab import Impairment
from skyseal.lab.bench.lossy import Collected, Link, mark, stream
from skyseal.lab.bench.lossy import wireless as lossy_wireless
from skyseal.transport import SecureNode, SecurePublisher, alerts_keyexpr

if TYPE_CHECKING:
    from conftest import Members

KE = "fleet/uav1/cmd/trajectory_setpoint"
RATE_HZ = 50
SECONDS = 4.0
ROTATE_S = 2.0
def wait_for(predicate: object, timeout: float = 10.0) -> bool:
    assert callable(predicate)
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return bool(predicate())


@contextlib.contextmanager
def wireless(members: Members, proto: str, tmp_path: Path, *, max_age: float,
             impairment: Impairment | None = None) -> Iterator[Link]:
    """gcs1 ─(proto, through the proxy)─► router ◄─(tcp loopback)─ uav1 (the bench's rig)."""
    with lossy_wireless(members.fleet, members.gcs, members.uav, proto, tmp_path,
                        max_age=max_age, impairment=impairment) as link:
        yield link


def warm_up(pub: SecurePublisher, got: Collected) -> None:
    """Until the clean link delivers: declarations propagate asynchronously."""
    assert mark(pub, got, b"warm", 15.0), "the link never came up"


def drain(link: Link, pub: SecurePublisher, got: Collected) -> None:
    """Clean link, then markers until one arrives; a little longer for held-back ones."""
    link.proxy.set_impairment(Impairment())
    assert mark(pub, got, b"end", 20.0)
    time.sleep(0.3)  # the proxy's reorder hold-back (100 ms) and key holds settle


def rejections(node: SecureNode) -> dict[str, int]:
    return {k: v for k, v in node.metrics.snapshot()["rejected"].items() if v}


@dataclass(frozen=True)
class Case:
    proto: str
    block: bool  # the publisher blocks under congestion instead of dropping
    max_age: float  # above the link's worst delay
    seed: int


@pytest.mark.parametrize("case", [Case("udp", block=False, max_age=2.0, seed=11),
                                  Case("quic", block=True, max_age=5.0, seed=12)],
                         ids=lambda c: c.proto)
def test_a_lossy_link_with_a_key_rotation_has_no_false_rejects(
        members: Members, tmp_path: Path, case: Case) -> None:
    proto, block, seed = case.proto, case.block, case.seed
    with wireless(members, proto, tmp_path, max_age=case.max_age) as link:
        got = Collected()
        link.uav.subscriber("fleet/uav1/cmd/**", got)
        pub = link.gcs.publisher(KE, rotate_after_seconds=ROTATE_S, block=block)
        warm_up(pub, got)
        unwraps_before = link.uav.metrics.get("unwraps")
        link.proxy.set_impairment(Impairment.lossy_link(seed=seed))  # type: ignore[attr-defined]  # loosely typed fixture
        sent = stream(pub, SECONDS)
        lost_on_link = link.proxy.stats().upstream.dropped_loss  # type: ignore[attr-defined]  # loosely typed fixture
        drain(link, pub, got)
        delivered = got.stream()
        rejected = rejections(link.uav)
        unwraps = link.uav.metrics.get("unwraps") - unwraps_before
    assert lost_on_link > 0, "the link lost nothing: the proxy was not in the path"
    assert unwraps >= 1, "no key rotation happened during the stream"
    assert rejected == {}, rejected  # no unknown_key, no late, nothing
    assert len(delivered) == len(set(delivered)), "a sample was delivered twice"
    if proto == "quic":
        assert len(delivered) == sent
    else:
        assert len(delivered) >= 0.65 * sent, (len(delivered), sent)


def test_a_rotation_whose_key_blocks_are_all_lost_recovers_within_the_hold(
        members: Members, tmp_path: Path) -> None:
    """The link goes dark exactly while the new key's burst of key blocks is sent:
    the envelopes after it are held (``unknown_key`` for now) and released when a
    repeated key block or a key query gets through, within the hold (1 s, after
    which they would be rejected): nothing outside the blackout is lost."""
    rotate_after = 100  # DATA envelopes per key: the 101st put starts key 2 (and only it)
    with wireless(members, "udp", tmp_path, max_age=2.0) as link:
        got = Collected()
        link.uav.subscriber("fleet/uav1/cmd/**", got)
        pub = link.gcs.publisher(KE, rotate_after_messages=rotate_after)
        warm_up(pub, got)
        warm = pub.seq  # DATA envelopes so far, all under key 1 (no KEY envelope was asked)
        assert warm < rotate_after
        lost: list[bytes] = []
        start = time.monotonic()
        for i in range(150):
            if warm + i == rotate_after:  # this put rotates: its burst is 3 puts long
                link.proxy.blackout(0.05)  # type: ignore[attr-defined]  # loosely typed fixture
            payload = b"sp%05d" % i
            if rotate_after <= warm + i < rotate_after + 3:
                lost.append(payload)
            pub.put(payload)
            delay = start + (i + 1) / RATE_HZ - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        drain(link, pub, got)
        held = link.uav.metrics.get("held")
        rejected = rejections(link.uav)
        unwraps = link.uav.metrics.get("unwraps")
        blacked_out = link.proxy.stats().upstream.dropped_blackout  # type: ignore[attr-defined]  # loosely typed fixture
    assert blacked_out >= 3
    assert rejected == {}, rejected  # in particular no unknown_key
    assert held > 0, "nothing waited for the key: the blackout missed the key blocks"
    assert unwraps == 2
    delivered = set(got.stream())
    missing = {b"sp%05d" % i for i in range(150)} - delivered
    assert missing <= set(lost), sorted(missing - set(lost))


def test_after_a_blackout_authentic_samples_are_late_not_stale(members: Members,
                                                                tmp_path: Path) -> None:
    """A reliable link holds what was sent during a 2 s blackout and delivers it
    afterwards: older than max_age (1 s), authentic, first copies: ``late``."""
    with wireless(members, "tcp", tmp_path, max_age=1.0) as link:
        got = Collected()
        link.uav.subscriber("fleet/uav1/cmd/**", got)
        alerts: list[dict[str, object]] = []
        link.gcs.subscriber(alerts_keyexpr("uav1"),
                            lambda m: alerts.append(json.loads(m.payload)),
                            content_type="application/json")
        # blocking: a dropping publisher would lose some to its own full queue, which is
        # not what this test is about
        pub = link.gcs.publisher(KE, block=True)
        warm_up(pub, got)
        link.proxy.blackout(2.0)  # type: ignore[attr-defined]  # loosely typed fixture
        sent = stream(pub, 2.0)
        drain(link, pub, got)
        late = link.uav.metrics.rejected(Reason.LATE)
        rejected = rejections(link.uav)
        assert wait_for(lambda: any(a.get("reason") == "late" for a in alerts))
    assert late > 0, (late, sent)  # how many: what the link held past max_age (timing)
    assert set(rejected) == {"late"}, rejected  # not stale, not replayed
    assert late + len(got.stream()) == sent  # every sample either delivered or late
    assert not any(a.get("reason") == "stale" for a in alerts)
