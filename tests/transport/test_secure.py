"""Secure publish/subscribe over real Zenoh sessions on 127.0.0.1 (multicast scouting off)."""

from __future__ import annotations

import json
import math
import pickle
import threading
import time
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING

import pytest

from skyseal.crypto import Reason, Receiver, Rejected, Sender, _stream
from skyseal.crypto._stream import SignatureCheck
from skyseal.keyring import Fleet, FleetTrust, NodeIdentity
from skyseal.transport import (
    ClosedError,
    Message,
    NodeOptions,
    NoRecipientsError,
    Publisher,
    SecureNode,
    SecurePublisher,
    SecureSubscriber,
    Session,
    TransportConfigError,
    TransportError,
    alerts_keyexpr,
    key_keyexpr,
    metrics_keyexpr,
)
from skyseal.transport._core import Pending, ReceiveCore
from skyseal.transport._ksproto import iter_replies

if TYPE_CHECKING:
    from conftest import Members, Net, Nodes

GRANTS = """
[[grant]]
role = "gcs"
publish = ["fleet/*/cmd/**"]
subscribe = ["@skyseal/alerts/*"]
[[grant]]
role = "uav"
publish = ["@skyseal/alerts/${name}"]
subscribe = ["fleet/${name}/cmd/**"]
"""

GRANTS_NO_READERS = """
[[grant]]
role = "gcs"
publish = ["fleet/*/cmd/**"]
[[grant]]
role = "uav"
publish = ["@skyseal/alerts/${name}", "@skyseal/metrics/${name}"]
subscribe = ["fleet/${name}/cmd/**"]
"""

KEY_BURST = getattr(_stream, "DEFAULT_KEY_BURST", 1)
"""How many envelopes after a rotation carry the key block (a lost announcement is all)."""

CMD = "fleet/uav1/cmd/land"
TELEMETRY = "fleet/uav1/telemetry/battery"
WARMUP = b"warmup"


def wait_for(predicate: Callable[[], object], timeout: float = 3.0,
             interval: float = 0.005) -> bool:
    """Poll ``predicate`` until it is true or ``timeout`` seconds pass; returns its last truth."""
    deadline = time.monotonic() + timeout
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return bool(predicate())
        time.sleep(interval)


def prime(pub: SecurePublisher, sub: SecureSubscriber, timeout: float = 3.0) -> None:
    """Put ``WARMUP`` until the channel subscription ``sub`` receives one, then drain it.

    Zenoh drops what is published before a subscription reaches the
    publisher's session; this waits for that on a deadline.
    """
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        pub.put(WARMUP)
        try:
            if sub.recv(timeout=0.02).payload == WARMUP:
                break
        except TimeoutError:
            continue
    else:
        raise AssertionError(f"{sub.keyexpr!r} never received from {pub.keyexpr!r}")
    time.sleep(0.02)  # let in-flight warm-ups land, then throw them away
    while sub.try_recv() is not None:
        pass


def recv_payloads(sub: SecureSubscriber, n: int, timeout: float = 3.0) -> list[bytes]:
    """The next ``n`` non-warm-up payloads."""
    out: list[bytes] = []
    deadline = time.monotonic() + timeout
    while len(out) < n:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        try:
            m = sub.recv(timeout=left)
        except TimeoutError:
            break
        if m.payload != WARMUP:
            out.append(m.payload)
    return out


def inject(session: Session, keyexpr: str, data: bytes) -> None:
    """What an attacker on the link sends: raw bytes, no envelope logic.

    Through a publisher that blocks under congestion, so that CPU contention
    cannot make Zenoh drop the attack on the sending side.
    """
    pubs: dict[str, Publisher] = _INJECTORS.setdefault(id(session), {})
    pub = pubs.get(keyexpr)
    if pub is None:
        pub = pubs[keyexpr] = session.publisher(keyexpr, block=True)
    pub.put(data)


_INJECTORS: dict[int, dict[str, Publisher]] = {}


@pytest.fixture(autouse=True)
def _forget_injectors() -> Iterator[None]:
    yield
    for pubs in _INJECTORS.values():
        for pub in pubs.values():
            pub.close()
    _INJECTORS.clear()


@pytest.fixture(params=[False, True], ids=["worker", "inline"])
def inline(request: pytest.FixtureRequest) -> bool:
    """Both ways a subscription can open samples: on the node's worker or on Zenoh's thread."""
    return bool(request.param)


def rejected(node: object, reason: Reason) -> int:
    return node.metrics.rejected(reason)  # type: ignore[attr-defined,no-any-return]


# --- round trips ------------------------------------------------------------------


def test_peer_to_peer_round_trip_of_bytes(members: Members, net: Net, nodes: Nodes,
                                          inline: bool) -> None:
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav)
    sub = uav.subscriber("fleet/uav1/cmd/**", content_type="raw", inline=inline)
    pub = gcs.publisher(CMD, content_type="raw", block=True)  # no loss under CPU contention
    prime(pub, sub)
    payloads = [b"", b"\x00\xff" * 100, bytes(range(256)), b"x" * 70_000]
    seqs = [pub.put(p) for p in payloads]
    got = [sub.recv(timeout=2.0) for _ in payloads]
    assert [m.payload for m in got] == payloads
    first = got[0]
    assert isinstance(first, Message)
    assert (first.sender, first.role, first.keyexpr) == ("gcs1", "gcs", CMD)
    assert first.sender_id == members.gcs.sender_id
    assert (first.suite, first.content_type) == ("ed25519", "raw")
    assert [m.seq for m in got] == seqs
    assert "payload" not in repr(first)
    assert uav.metrics.snapshot()["accepted"] >= len(payloads)
    assert sum(uav.metrics.snapshot()["rejected"].values()) == 0


def test_large_payloads_reuse_the_publishers_buffer_intact(members: Members, net: Net,
                                                          nodes: Nodes) -> None:
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav)
    sub = uav.subscriber(CMD, queue_size=64)
    pub = gcs.publisher(CMD, block=True)
    prime(pub, sub)
    # same-sized frames (the buffer is reused as is), then a larger and a smaller one
    payloads = [bytes([i]) * 200_000 for i in range(8)] + [b"L" * 300_000, b"s" * 20_000]
    for p in payloads:
        pub.put(p)
    assert recv_payloads(sub, len(payloads), timeout=10.0) == payloads
    assert sum(uav.metrics.snapshot()["rejected"].values()) == 0


def test_signed_only_round_trip_and_no_downgrade(members: Members, net: Net,
                                                 nodes: Nodes) -> None:
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav)
    signed = gcs.subscriber("fleet/*/telemetry/**", suites=["ed25519-signed"])
    default = gcs.subscriber(TELEMETRY)  # encrypting suites only: signed data is refused
    pub = uav.publisher(TELEMETRY, suite="ed25519-signed", content_type="json")
    assert pub.recipients == ()
    prime(pub, signed)
    pub.put(b'{"v": 15.9}')
    m = signed.recv(timeout=2.0)
    assert (m.payload, m.suite, m.sender) == (b'{"v": 15.9}', "ed25519-signed", "uav1")
    assert wait_for(lambda: rejected(gcs, Reason.UNSUPPORTED_SUITE) >= 1)
    assert default.try_recv() is None


@pytest.mark.parametrize("family", ["p256", "pq"])
def test_round_trip_in_other_families(family: str, net: Net) -> None:
    fleet = Fleet.create(name=f"{family}-fleet", family=family)
    gcs_id = fleet.enroll("gcs1", role="gcs")
    uav_id = fleet.enroll("uav1", role="uav")
    fleet.set_policy(GRANTS)
    a, b = net.pair()
    made = []
    static = NodeOptions(static_trust=True, start_guard=False)  # one in-memory fleet, one clock
    try:
        gcs = SecureNode(a, gcs_id, fleet.trust, fleet.authorizer, policies=fleet.policies,
                         options=static)
        made.append(gcs)
        uav = SecureNode(b, uav_id, fleet.trust, fleet.authorizer, policies=fleet.policies,
                         options=static)
        made.append(uav)
        sub = uav.subscriber(CMD)
        alerts = gcs.subscriber(alerts_keyexpr("uav1"))
        pub = gcs.publisher(CMD, block=True)
        prime(pub, sub)
        pub.put(b"family " + family.encode())
        m = sub.recv(timeout=2.0)
        assert (m.payload, m.suite) == (b"family " + family.encode(), family)
        inject(a, CMD, b"junk")
        alert = alerts.recv(timeout=2.0)
        assert alert.suite == family  # sealed for the readers the policy grants
        assert json.loads(alert.payload)["reason"] == "malformed"
    finally:
        for n in reversed(made):
            n.close()


def test_through_a_router(members: Members, net: Net, nodes: Nodes) -> None:
    _router, endpoint = net.listener(mode="router")
    a = net.connector(endpoint, mode="client")
    b = net.connector(endpoint, mode="client")
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav)
    sub = uav.subscriber(CMD)
    pub = gcs.publisher(CMD, key_repeat_seconds=30, block=True)
    prime(pub, sub)
    for i in range(5):
        pub.put(b"via router %d" % i)
    assert recv_payloads(sub, 5) == [b"via router %d" % i for i in range(5)]


@pytest.mark.parametrize("inline", [False, True], ids=["worker", "inline"])
def test_stage_stamps_through_a_router_are_in_path_order(members: Members, net: Net,
                                                          nodes: Nodes, *, inline: bool) -> None:
    """With ``stage_stamps`` each message says where it was when: sealed, the router's
    ingress stamp, the callback, the start of opening, the hand-over, in that order on
    this host's one clock; without it, nothing is stamped."""
    _router, endpoint = net.listener(mode="router")
    a = net.connector(endpoint, mode="client")
    b = net.connector(endpoint, mode="client")
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav, options=NodeOptions(stage_stamps=True))
    sub = uav.subscriber(CMD, inline=inline)
    pub = gcs.publisher(CMD, block=True)
    prime(pub, sub)
    pub.put(b"stamped")
    m = sub.recv(timeout=2.0)
    while m.payload != b"stamped":
        m = sub.recv(timeout=2.0)
    st = m.stamps
    assert st is not None
    # built on first read, then the same object; a copy carries them as they were read
    assert m.stamps is st
    assert pickle.loads(pickle.dumps(m)) == m  # noqa: S301 - our own bytes
    assert st.received_ns <= st.taken_ns <= st.handed_ns <= time.monotonic_ns()
    assert abs(st.received - (st.received_ns / 1e9 + (time.time() - time.monotonic()))) < 0.1
    sealed = m.timestamp_us / 1e6
    # the sender's µs stamp and Zenoh's NTP64 round differently: a few µs of slack
    assert sealed - 1e-5 <= st.source <= st.received + 1e-5
    assert st.received <= st.taken <= st.handed <= time.time()
    assert st.handed - sealed < 5.0
    plain = nodes.node(net.connector(endpoint, mode="client"), members.uav)
    sub2 = plain.subscriber(CMD)
    prime(pub, sub2)
    pub.put(b"plain")
    m2 = sub2.recv(timeout=2.0)
    while m2.payload != b"plain":
        m2 = sub2.recv(timeout=2.0)
    assert m2.stamps is None


# --- keys: late joiners, lost announcements, rotation --------------------------


def test_late_joiner_receives_within_one_second(members: Members, net: Net,
                                                nodes: Nodes, inline: bool) -> None:
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav)
    pub = gcs.publisher(CMD)
    stop = threading.Event()

    def publish() -> None:
        while not stop.is_set():
            pub.put(b"setpoint")
            stop.wait(0.01)

    t = threading.Thread(target=publish, daemon=True)
    t.start()
    try:
        assert wait_for(lambda: pub.seq >= 20)
        joined = time.monotonic()
        sub = uav.subscriber(CMD, inline=inline)
        m = sub.recv(timeout=1.0)
        assert time.monotonic() - joined < 1.0
        assert m.payload == b"setpoint"
    finally:
        stop.set()
        t.join(2.0)


def test_lost_announcement_recovered_by_query(members: Members, net: Net,
                                              nodes: Nodes, inline: bool) -> None:
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav)
    # the in-band repeat is off (30 s): only a key query can recover the key
    pub = gcs.publisher(CMD, key_repeat_seconds=30, block=True)
    for _ in range(KEY_BURST):  # the key block and its burst; nobody subscribes yet: lost
        pub.put(b"announcement")
    sub = uav.subscriber(CMD, inline=inline)
    joined = time.monotonic()
    got = None
    while got is None and time.monotonic() - joined < 1.0:
        pub.put(b"after")  # no key block in any of these
        try:
            got = sub.recv(timeout=0.02)
        except TimeoutError:
            continue
    assert got is not None, "no recovery within 1 s"
    assert got.payload == b"after"
    assert time.monotonic() - joined < 1.0
    snap = uav.metrics.snapshot()
    assert snap["key_queries"] >= 1
    assert snap["unwraps"] == 1
    assert gcs.metrics.get("key_replies") >= 1
    for i in range(20):
        pub.put(b"more %d" % i)
    assert recv_payloads(sub, 20)[-1] == b"more 19"
    assert uav.metrics.get("unwraps") == 1  # one rotation, one unwrap
    assert rejected(uav, Reason.UNKNOWN_KEY) == 0


def test_a_key_query_after_a_rotation_is_answered_with_the_previous_key_too(
        members: Members, net: Net, nodes: Nodes) -> None:
    """Samples sealed just before a rotation may be what an asker holds: while the sender
    retains the previous key, a key query gets it (first) and the current one, each a
    KEY envelope the asker's receiver opens."""
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav)
    pub = gcs.publisher(CMD, key_repeat_seconds=30, rotate_after_messages=3, block=True)
    for _ in range(4):  # the fourth starts the second key
        pub.put(b"x")
    key = key_keyexpr(members.gcs.sender_id, CMD)
    assert wait_for(lambda: len(list(iter_replies(b, key, timeout=0.5))) >= 2)
    got = list(iter_replies(b, key, timeout=0.5))
    key_ids = sorted(int.from_bytes(r[48:52], "big") for r in got)  # envelope-v1 §2.1
    assert len(got) == 2
    assert key_ids[1] == key_ids[0] + 1  # the previous key and the current one
    receiver = uav._core.receiver
    for r in got:
        assert receiver.open(r, keyexpr=CMD).is_key
    assert gcs.metrics.get("key_replies") >= 4


def test_rogue_key_responder_cannot_hide_the_real_key(members: Members, net: Net,
                                                      nodes: Nodes) -> None:
    """Through a router, Zenoh's default get would return only one of two replies."""
    _router, endpoint = net.listener(mode="router")
    a = net.connector(endpoint, mode="client")
    b = net.connector(endpoint, mode="client")
    evil = net.connector(endpoint, mode="client")
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav)
    pub = gcs.publisher(CMD, key_repeat_seconds=30, block=True)
    for _ in range(KEY_BURST):
        pub.put(b"announcement")  # lost: nobody subscribes yet
    key = key_keyexpr(members.gcs.sender_id, CMD)
    junk = b"SKSL\x01\x01\x02\x01" + members.gcs.sender_id + bytes(100)
    rogue = evil.serve(key, lambda q: q.reply(junk))
    try:
        assert wait_for(lambda: len(list(iter_replies(b, key, timeout=0.5))) == 2)
        sub = uav.subscriber(CMD)
        joined = time.monotonic()
        got = None
        while got is None and time.monotonic() - joined < 1.0:
            pub.put(b"after")
            try:
                got = sub.recv(timeout=0.02)
            except TimeoutError:
                continue
        assert got is not None, "no recovery within 1 s"
        # the rogue's reply was heard too, and refused
        assert wait_for(lambda: rejected(uav, Reason.MALFORMED) >= 1)
        assert uav.metrics.get("unwraps") == 1
    finally:
        rogue.close()


def test_rotation_under_traffic_loses_nothing(members: Members, net: Net,
                                              nodes: Nodes, inline: bool) -> None:
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav)
    sub = uav.subscriber(CMD, queue_size=1024, inline=inline)
    pub = gcs.publisher(CMD, rotate_after_messages=5, block=True)
    prime(pub, sub)
    sent = [b"n:%d" % i for i in range(300)]
    for p in sent:
        pub.put(p)
    assert recv_payloads(sub, len(sent), timeout=10.0) == sent
    snap = uav.metrics.snapshot()
    assert sum(snap["rejected"].values()) == 0
    assert snap["overflow"] == 0
    assert len(sent) // 5 <= snap["unwraps"] <= math.ceil(pub.seq / 5)


# --- what must be refused --------------------------------------------------------


def test_valid_identity_without_publish_grant_is_not_authorized(
        members: Members, net: Net, nodes: Nodes, inline: bool) -> None:
    a, b = net.pair()
    rogue = nodes.node(a, members.rogue)
    gcs = nodes.node(a, members.gcs, options=NodeOptions(alerts=False))
    uav = nodes.node(b, members.uav)
    sub = uav.subscriber("fleet/uav1/cmd/**", inline=inline)
    prime(gcs.publisher("fleet/uav1/cmd/prime"), sub)
    accepted = uav.metrics.get("accepted")
    pub = rogue.publisher(CMD)  # recipients from the policy: uav1
    assert len(pub.recipients) == 0  # resolved lazily, at the first put
    pub.put(b"land now")
    assert len(pub.recipients) == 1
    assert wait_for(lambda: rejected(uav, Reason.NOT_AUTHORIZED) >= 1)
    pub.put(b"land now!")
    assert wait_for(lambda: rejected(uav, Reason.NOT_AUTHORIZED) >= 2)
    assert sub.try_recv() is None
    assert uav.metrics.get("accepted") == accepted
    assert uav.metrics.get("unwraps") == 1  # the prime stream's only: rogue's never unwrapped


def test_replay_of_captured_bytes_is_rejected(members: Members, net: Net,
                                              nodes: Nodes, inline: bool) -> None:
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav)
    captured: list[bytes] = []
    tap = b.subscribe(CMD, lambda _k, data: captured.append(data))
    try:
        sub = uav.subscriber(CMD, inline=inline)
        pub = gcs.publisher(CMD, block=True)
        prime(pub, sub)
        pub.put(b"arm")
        assert sub.recv(timeout=2.0).payload == b"arm"
        assert wait_for(lambda: len(captured) >= 2)
        for envelope in (captured[0], captured[-1]):
            inject(a, CMD, envelope)  # the attacker re-sends what it recorded
        assert wait_for(lambda: rejected(uav, Reason.REPLAYED) >= 2)
        assert sub.try_recv() is None
    finally:
        tap.close()


@pytest.mark.parametrize("guard", [True, False], ids=["start-guard", "no-guard"])
def test_replay_after_a_restart_from_a_sender_whose_clock_runs_ahead(
        members: Members, net: Net, nodes: Nodes, guard: bool) -> None:
    """gcs1's clock runs 1.9 s ahead, within uav1's max_skew (2 s here): uav1 accepts
    its "arm", restarts (empty replay windows) and the capture comes back at once. Its
    timestamp is after the restart; only the start guard (the default) refuses it."""
    a, b = net.pair()
    options = NodeOptions(max_skew_seconds=2.0)

    def ahead() -> int:
        return time.time_ns() // 1000 + 1_900_000

    gcs = nodes.node(a, members.gcs, clock=ahead)
    first = nodes.node(b, members.uav, options=options, start_guard=guard)
    captured: list[bytes] = []
    tap = b.subscribe(CMD, lambda _k, data: captured.append(data))
    try:
        sub = first.subscriber(CMD)
        pub = gcs.publisher(CMD, block=True)
        prime(pub, sub)
        captured.clear()
        pub.put(b"arm")
        assert sub.recv(timeout=2.0).payload == b"arm"
        assert wait_for(lambda: captured)
        first.close()
        restarted = nodes.node(b, members.uav, options=options, start_guard=guard)
        again = restarted.subscriber(CMD)
        inject(a, CMD, captured[0])
        if guard:
            assert wait_for(lambda: rejected(restarted, Reason.STALE) >= 1)
            assert again.try_recv() is None
        else:  # the hole the guard closes
            assert again.recv(timeout=2.0).payload == b"arm"
    finally:
        tap.close()


def test_junk_is_malformed_and_harmless(members: Members, net: Net, nodes: Nodes,
                                        inline: bool) -> None:
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav)
    sub = uav.subscriber("fleet/uav1/cmd/**", inline=inline)
    pub = gcs.publisher(CMD, block=True)
    prime(pub, sub)
    known = members.gcs.sender_id
    junk = {
        Reason.MALFORMED: [b"", b"junk", b"SKSL", bytes(70), b"\xff" * 5000,
                           b"SKSL\x01\x01\x07\x00" + known + bytes(200)],  # unknown kind
        Reason.UNSUPPORTED_VERSION: [b"SKSL\x02" + bytes(200)],
        Reason.UNSUPPORTED_SUITE: [b"SKSL\x01\x00" + bytes(200)],
        # a sender nobody knows is judged by its id alone, before the rest of its header
        Reason.UNKNOWN_SENDER: [b"SKSL\x01\x01\x07\x00" + bytes(16) + bytes(200)],
    }
    for samples in junk.values():
        for data in samples:
            inject(a, CMD, data)
    expected = {reason: len(samples) for reason, samples in junk.items()}
    assert wait_for(lambda: all(rejected(uav, r) == n for r, n in expected.items())), (
        {r.value: rejected(uav, r) for r in expected})
    pub.put(b"still alive")
    assert recv_payloads(sub, 1) == [b"still alive"]
    assert uav.metrics.get("internal_error") == 0


def test_overlapping_subscriptions_each_get_one_copy_and_replays_none(
        members: Members, net: Net, nodes: Nodes, inline: bool) -> None:
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav)
    wide = uav.subscriber("fleet/uav1/cmd/**", inline=inline)
    exact = uav.subscriber(CMD, inline=inline)
    captured: list[bytes] = []
    tap = b.subscribe(CMD, lambda _k, data: captured.append(data))
    try:
        pub = gcs.publisher(CMD, block=True)
        prime(pub, exact)
        prime(pub, wide)
        pub.put(b"one")
        assert recv_payloads(wide, 1) == [b"one"]
        assert recv_payloads(exact, 1) == [b"one"]
        assert wait_for(lambda: captured and captured[-1] is not None)
        inject(a, CMD, captured[-1])
        assert wait_for(lambda: rejected(uav, Reason.REPLAYED) >= 2)  # one per copy
        assert wide.try_recv() is None
        assert exact.try_recv() is None
    finally:
        tap.close()


# --- unknown senders -------------------------------------------------------------


def test_unknown_sender_is_fetched_by_the_hook_and_the_held_sample_delivered(
        members: Members, net: Net, nodes: Nodes, inline: bool) -> None:
    fleet = members.fleet
    known = [c for c in (members.uav.certificate, members.gcs2.certificate) if c is not None]
    local = FleetTrust(fleet.authority.certificate, certificates=known)  # gcs1 is missing
    calls: list[bytes] = []

    def fetch_certificate(sender_id: bytes) -> bool:
        calls.append(sender_id)
        cert = fleet.trust.certificate(sender_id)  # stands in for the key service
        if cert is None:
            return False
        local.add(cert)
        return True

    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    gcs2 = nodes.node(a, members.gcs2, options=NodeOptions(alerts=False, metrics_period=0))
    uav = nodes.node(b, members.uav, trust=local, on_unknown_sender=fetch_certificate)
    sub = uav.subscriber("fleet/uav1/cmd/**", inline=inline)
    prime(gcs2.publisher("fleet/uav1/cmd/prime", block=True), sub)  # the route is live
    held_before = uav.metrics.get("held")  # priming may have held a warm-up for its key
    pub = gcs.publisher(CMD, block=True)
    seq = pub.put(b"from an unknown sender")  # exactly one envelope: it must be held
    got = sub.recv(timeout=1.0)
    assert (got.payload, got.seq, got.sender) == (b"from an unknown sender", seq, "gcs1")
    assert calls == [members.gcs.sender_id]
    snap = uav.metrics.snapshot()
    assert snap["held"] - held_before == 1
    assert snap["hook_calls"] == 1
    assert snap["rejected"]["unknown_sender"] == 0
    pub.put(b"next")
    assert recv_payloads(sub, 1) == [b"next"]
    assert uav.metrics.get("hook_calls") == 1


def test_unknown_sender_look_ups_are_bounded(members: Members, net: Net,
                                             nodes: Nodes) -> None:
    calls: list[bytes] = []

    def nobody(sender_id: bytes) -> bool:
        calls.append(sender_id)
        return False

    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav, on_unknown_sender=nobody)
    sub = uav.subscriber("fleet/uav1/cmd/**")
    prime(gcs.publisher("fleet/uav1/cmd/prime"), sub)
    uav_key = members.uav.decryption_key.public()

    def forged(identity: NodeIdentity, n: int) -> list[bytes]:
        s = Sender(identity.signing_key, clock=uav.clock, recipients=[uav_key])
        return [s.seal(b"x", keyexpr=CMD) for _ in range(n)]

    stranger = NodeIdentity.generate("stranger", role="uav")  # valid keys, no certificate
    for envelope in forged(stranger, 20):
        inject(a, CMD, envelope)
    assert wait_for(lambda: rejected(uav, Reason.UNKNOWN_SENDER) >= 20)
    assert calls == [stranger.sender_id]  # once per id, however many envelopes
    for i in range(30):  # thirty ids, as junk with random sender ids would have
        inject(a, CMD, forged(NodeIdentity.generate(f"s{i}", role="uav"), 1)[0])
    assert wait_for(lambda: rejected(uav, Reason.UNKNOWN_SENDER) >= 50)
    assert len(calls) <= 16  # the global look-up budget (10/s) and the pending bound
    assert sub.try_recv() is None


def test_unknown_key_that_never_comes_expires(members: Members, net: Net,
                                              nodes: Nodes, inline: bool) -> None:
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav, options=NodeOptions(hold_seconds=0.3))
    sub = uav.subscriber("fleet/uav1/cmd/**", inline=inline)
    prime(gcs.publisher("fleet/uav1/cmd/prime"), sub)
    # a genuine gcs1 stream whose key nobody serves: no block, no queryable
    s = Sender(members.gcs.signing_key, clock=gcs.clock,
               recipients=[members.uav.decryption_key.public()])
    inject(a, CMD, s.seal(b"orphan", keyexpr=CMD, include_key=False))
    assert wait_for(lambda: uav.metrics.get("held") >= 1)
    assert wait_for(lambda: rejected(uav, Reason.UNKNOWN_KEY) == 1, timeout=2.0)
    assert uav.metrics.get("key_queries") >= 1
    assert sub.try_recv() is None


# --- recipients follow the policy and the CRL -------------------------------------


def test_recipients_follow_policy_and_revocation(members: Members, net: Net,
                                                 nodes: Nodes) -> None:
    a, _b = net.pair()
    uav = nodes.node(a, members.uav)
    pub = uav.publisher(TELEMETRY)
    pub.put(b"1")
    ids = {k.rcpt_id for k in pub.recipients}
    gcs_keys = {m.decryption_key.public().rcpt_id for m in (members.gcs, members.gcs2)}
    assert ids == gcs_keys  # both ground stations, not uav1 itself, not the rogue
    members.fleet.revoke("gcs2")
    pub.put(b"2")
    assert {k.rcpt_id for k in pub.recipients} == {members.gcs.decryption_key.public().rcpt_id}
    members.fleet.set_policy(
        '[[grant]]\nname = "uav1"\nsubscribe = ["fleet/uav1/**"]\n'
        'publish = ["fleet/uav1/telemetry/**"]\n')
    pub.put(b"3")
    assert {k.rcpt_id for k in pub.recipients} == {members.uav.decryption_key.public().rcpt_id}
    nowhere = uav.publisher("fleet/uav1/telemetry/nobody/cares")
    members.fleet.set_policy('[[grant]]\nrole = "gcs"\npublish = ["fleet/*/cmd/**"]\n')
    with pytest.raises(NoRecipientsError):
        nowhere.put(b"4")
    with pytest.raises(NoRecipientsError):
        pub.put(b"5")  # nobody may read it any more: do not encrypt for the old set


# --- alerts and metrics -----------------------------------------------------------


def test_alerts_are_sealed_for_their_readers_rate_limited_and_carry_no_payload(
        members: Members, net: Net, nodes: Nodes) -> None:
    fleet = members.fleet
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav)
    key = alerts_keyexpr("uav1")
    alerts = gcs.subscriber(key, content_type="application/json")
    raw: list[bytes] = []
    tap = a.subscribe(key, lambda _k, data: raw.append(data))
    try:
        independent = Receiver(trust=fleet.trust, authorize=fleet.authorizer, clock=gcs.clock,
                               decryption_key=members.gcs.decryption_key,
                               started_at_us=gcs.clock())
        # a fleet member the policy does not let read alerts cannot open them
        outsider = Receiver(trust=fleet.trust, authorize=fleet.authorizer, clock=gcs.clock,
                            decryption_key=members.rogue.decryption_key)
        sub = uav.subscriber("fleet/uav1/cmd/**")
        prime(gcs.publisher("fleet/uav1/cmd/prime"), sub)
        secret = b"SECRET-PAYLOAD-BYTES"
        inject(a, CMD, secret)
        first = alerts.recv(timeout=2.0)
        body = json.loads(first.payload)
        assert body == {"reason": "malformed", "keyexpr": CMD, "count": 1}
        assert (first.sender, first.suite) == ("uav1", "ed25519")
        assert wait_for(lambda: raw)
        opened = independent.open(raw[0], keyexpr=key, content_type="application/json")
        assert opened.sender.name == "uav1"
        assert json.loads(opened.payload) == body
        assert CMD.encode() not in raw[0]  # the probed key expression is not readable
        with pytest.raises(Rejected) as refused:
            outsider.open(raw[0], keyexpr=key, content_type="application/json")
        assert refused.value.reason is Reason.WRONG_RECIPIENT
        tampered = bytearray(raw[0])
        tampered[-1] ^= 1
        with pytest.raises(Rejected):
            independent.open(bytes(tampered), keyexpr=key)
        # a flood on 40 keys: at most 5 alerts a second (plus the burst), counts aggregated
        before = uav.metrics.get("alerts")
        for i in range(40):
            for _ in range(3):
                inject(a, f"fleet/uav1/cmd/k{i}", secret)
        assert wait_for(lambda: rejected(uav, Reason.MALFORMED) >= 121)
        window = time.monotonic()
        bodies = []
        while time.monotonic() - window < 1.0:
            try:
                bodies.append(json.loads(alerts.recv(timeout=0.05).payload))
            except TimeoutError:
                continue
        assert 1 <= uav.metrics.get("alerts") - before <= 11
        assert all(set(x) == {"reason", "keyexpr", "count"} for x in bodies)
        per_key: dict[str, int] = {}
        for x in bodies:
            per_key[x["keyexpr"]] = per_key.get(x["keyexpr"], 0) + x["count"]
        assert all(n <= 3 for n in per_key.values())  # aggregated, never over-counted
        assert all(secret not in envelope for envelope in raw)
    finally:
        tap.close()


def test_metrics_are_published_sealed(members: Members, net: Net, nodes: Nodes) -> None:
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav, options=NodeOptions(metrics_period=0.2))
    metrics = gcs.subscriber(metrics_keyexpr("uav1"), content_type="application/json")
    m = metrics.recv(timeout=2.0)
    body = json.loads(m.payload)
    assert (m.sender, m.suite) == ("uav1", "ed25519")
    assert set(body) == set(uav.metrics.snapshot())
    assert set(body["rejected"]) == {r.value for r in Reason}


def test_alerts_and_metrics_go_nowhere_when_the_policy_grants_no_reader(
        members: Members, net: Net, nodes: Nodes) -> None:
    fleet = members.fleet
    fleet.set_policy(GRANTS_NO_READERS)
    a, b = net.pair()
    nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav, options=NodeOptions(metrics_period=0.1))
    raw: list[bytes] = []
    tap = a.subscribe("@skyseal/*/uav1", lambda _k, data: raw.append(data))
    uav.subscriber("fleet/uav1/cmd/**")
    try:
        def probe() -> bool:
            inject(a, CMD, b"junk")
            return rejected(uav, Reason.MALFORMED) >= 1
        assert wait_for(probe, interval=0.05)
        time.sleep(0.5)  # five metrics periods and the alert tick: nothing may appear
        assert raw == []
        assert uav.metrics.get("alerts") == 0
    finally:
        tap.close()


# --- the API's own contract ------------------------------------------------------------


def test_no_zenoh_exception_leaks(members: Members, net: Net, nodes: Nodes) -> None:
    a, _b = net.pair()
    gcs = nodes.node(a, members.gcs)
    for bad in ("a//b", "fleet/*/cmd", "fleet/**", "fleet/$*", "", "a/b/", "a?b"):
        with pytest.raises(TransportConfigError):
            gcs.publisher(bad)
    for bad in ("a//b", "", "fleet/$*/x", "a#b"):
        with pytest.raises(TransportConfigError):
            gcs.subscriber(bad)
    with pytest.raises(TransportConfigError):
        gcs.publisher(CMD, suite="rsa")
    with pytest.raises(TransportConfigError):
        gcs.publisher(CMD, suite="p256")  # not this node's family
    with pytest.raises(TransportConfigError):
        gcs.publisher(CMD, content_type="é")
    with pytest.raises(TransportConfigError):
        gcs.publisher(CMD, suite="ed25519-signed",
                      recipients=[members.uav.decryption_key.public()])
    with pytest.raises(TransportConfigError):
        gcs.subscriber(CMD, suites=["pq"])
    with pytest.raises(TransportConfigError):
        gcs.subscriber(CMD, queue_size=0)
    with pytest.raises(TransportConfigError):
        gcs.publisher(CMD, rotate_after_messages=0)
    pub = gcs.publisher(CMD)
    pub.put(b"ok")
    with pytest.raises(TransportConfigError):
        gcs.publisher(CMD)  # one stream per key and node
    with_handler = gcs.subscriber(CMD, lambda m: None)
    with pytest.raises(TransportConfigError):
        with_handler.recv(timeout=0.01)
    a.close()  # the session goes away under the node
    with pytest.raises(ClosedError):
        pub.put(b"after close")
    with pytest.raises(ClosedError):
        gcs.subscriber(CMD)
    with pytest.raises(ClosedError):
        gcs.publisher("fleet/uav1/cmd/other")
    gcs.close()
    gcs.close()
    with pytest.raises(ClosedError):
        gcs.publisher(CMD)


def test_a_closed_publisher_frees_its_key(members: Members, net: Net, nodes: Nodes) -> None:
    a, _b = net.pair()
    gcs = nodes.node(a, members.gcs)
    with gcs.publisher(CMD) as pub:
        pub.put(b"1")
    with pytest.raises(ClosedError):
        pub.put(b"2")
    again = gcs.publisher(CMD)
    assert again.put(b"3") == 1  # a new stream: a new epoch, seq from 1


def test_closed_node_refuses_and_wakes_readers(members: Members, net: Net,
                                               nodes: Nodes) -> None:
    a, _b = net.pair()
    gcs = nodes.node(a, members.gcs)
    pub = gcs.publisher(CMD)
    sub = gcs.subscriber("fleet/**")
    woke: list[BaseException] = []

    def read() -> None:
        try:
            sub.recv(timeout=5.0)
        except (ClosedError, TimeoutError) as exc:
            woke.append(exc)

    t = threading.Thread(target=read)
    t.start()
    gcs.close()
    t.join(3.0)
    assert len(woke) == 1
    assert isinstance(woke[0], ClosedError)
    assert list(sub) == []
    with pytest.raises(ClosedError):
        pub.put(b"x")
    with pytest.raises(TransportError):
        gcs.subscriber(CMD)


def test_handler_raising_does_not_stop_delivery(members: Members, net: Net,
                                                nodes: Nodes, inline: bool) -> None:
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav)
    seen: list[bytes] = []

    def handler(m: Message) -> None:
        seen.append(m.payload)
        if m.payload == b"boom":
            raise RuntimeError("handler bug, with " + m.payload.decode())

    uav.subscriber(CMD, handler, inline=inline)
    pub = gcs.publisher(CMD)
    assert wait_for(lambda: pub.put(b"boom") and b"boom" in seen, interval=0.02)
    assert wait_for(lambda: pub.put(b"after") and b"after" in seen, interval=0.02)
    assert uav.metrics.get("handler_error") >= 1
    assert uav.metrics.get("internal_error") == 0


def test_inline_handlers_run_on_zenohs_thread_and_others_on_the_worker(
        members: Members, net: Net, nodes: Nodes) -> None:
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav)
    threads: dict[str, set[str]] = {"inline": set(), "worker": set()}
    uav.subscriber(CMD, lambda m: threads["inline"].add(threading.current_thread().name),
                   inline=True)
    uav.subscriber(TELEMETRY.replace("telemetry/battery", "cmd/takeoff"),
                   lambda m: threads["worker"].add(threading.current_thread().name))
    land = gcs.publisher(CMD)
    takeoff = gcs.publisher("fleet/uav1/cmd/takeoff")
    assert wait_for(lambda: land.put(b"x") and takeoff.put(b"y") and all(threads.values()),
                    interval=0.02)
    assert threads["worker"] == {f"skyseal-rx-{uav.name}"}
    # a sample that had to wait for its key was released on the worker; once the key
    # is known and nothing is held, every sample is opened on the thread it came on
    assert wait_for(uav._core.idle)
    threads["inline"].clear()
    for _ in range(20):
        land.put(b"x")
    assert wait_for(lambda: len(threads["inline"]) >= 1)
    assert not any(name.startswith("skyseal-") for name in threads["inline"]), threads


def test_the_worker_checks_signatures_outside_the_nodes_lock(
        members: Members, net: Net, nodes: Nodes, monkeypatch: pytest.MonkeyPatch) -> None:
    """The worker's public-key operation runs without the node's lock (and, in
    libsodium, without the GIL): Zenoh's thread feeds the core meanwhile instead of
    waiting on the lock for each signature the worker checks."""
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav)
    held_lock: list[bool] = []
    real = ReceiveCore.check_ahead

    def spy(core: ReceiveCore, pending: Pending) -> SignatureCheck | None:
        held_lock.append(uav._mutex.locked())
        return real(core, pending)

    monkeypatch.setattr(ReceiveCore, "check_ahead", spy)
    sub = uav.subscriber(CMD)  # on the worker
    pub = gcs.publisher(CMD)
    prime(pub, sub)
    for i in range(10):
        pub.put(b"%d" % i)
    assert recv_payloads(sub, 10) == [b"%d" % i for i in range(10)]
    assert held_lock
    assert not any(held_lock), held_lock
    assert uav.metrics.get("internal_error") == 0


def test_inline_sample_never_overtakes_an_older_one_of_its_stream(
        members: Members, net: Net, nodes: Nodes) -> None:
    """The worker holds sample 1 for its key; sample 2 brings the key in band. Opened
    where it arrived, 2 would be delivered first and 1 would wait for a key reply that
    never comes; it goes behind 1 instead, and the worker releases 1 first."""
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav)
    sub = uav.subscriber("fleet/uav1/cmd/**", inline=True)
    prime(gcs.publisher("fleet/uav1/cmd/prime"), sub)
    # a genuine gcs1 stream nobody serves the key of (no queryable): only in band
    s = Sender(members.gcs.signing_key, clock=gcs.clock,
               recipients=[members.uav.decryption_key.public()])
    first = s.seal(b"first", keyexpr=CMD, include_key=False)
    second = s.seal(b"second", keyexpr=CMD, include_key=True)
    inject(a, CMD, first)
    inject(a, CMD, second)
    assert recv_payloads(sub, 2) == [b"first", b"second"]
    assert rejected(uav, Reason.UNKNOWN_KEY) == 0
    assert wait_for(uav._core.idle)


@pytest.mark.parametrize("inline", [False, True], ids=["worker", "inline"])
def test_no_handler_runs_after_close_returns(members: Members, net: Net, nodes: Nodes,
                                             inline: bool) -> None:
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav)
    started = threading.Event()
    spans: list[tuple[float, float]] = []

    def slow(m: Message) -> None:
        t0 = time.monotonic()
        started.set()
        time.sleep(0.3)
        spans.append((t0, time.monotonic()))

    uav.subscriber(CMD, slow, inline=inline)
    pub = gcs.publisher(CMD)
    assert wait_for(lambda: pub.put(b"x") and started.is_set(), interval=0.02)
    uav.close()
    closed_at = time.monotonic()
    time.sleep(0.4)  # anything still running or queued would finish or start by now
    assert spans, "the running handler was not waited for"
    assert all(end <= closed_at for _, end in spans), (spans, closed_at)


def test_junk_from_unknown_senders_cannot_push_a_stream_off_the_inline_path(
        members: Members, net: Net, nodes: Nodes) -> None:
    """While a stranger's envelopes wait on the worker for a slow certificate look-up,
    a genuine stream on the same subscription is still opened where it arrives, in
    order: the worker path is per stream, not per node."""
    def slow_nobody(_sender_id: bytes) -> bool:
        time.sleep(0.05)  # a key service that takes its time, then knows nobody
        return False

    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav, on_unknown_sender=slow_nobody)
    got: list[tuple[bytes, str]] = []
    uav.subscriber("fleet/uav1/cmd/**",
                   lambda m: got.append((m.payload, threading.current_thread().name)),
                   inline=True)
    pub = gcs.publisher(CMD, block=True)
    assert wait_for(lambda: pub.put(WARMUP) and got, interval=0.02)
    assert wait_for(uav._core.idle)
    got.clear()
    stranger = NodeIdentity.generate("stranger", role="gcs")  # valid keys, no certificate
    s = Sender(stranger.signing_key, clock=uav.clock,
               recipients=[members.uav.decryption_key.public()])
    sent = [b"n:%d" % i for i in range(40)]
    for p in sent:
        inject(a, CMD, s.seal(b"junk", keyexpr=CMD))
        pub.put(p)
    assert wait_for(lambda: len([g for g in got if g[0] != WARMUP]) >= len(sent), timeout=5.0)
    legit = [g for g in got if g[0] != WARMUP]
    assert [p for p, _ in legit] == sent
    assert not any(name.startswith("skyseal-") for _, name in legit), legit[:3]
    assert wait_for(lambda: rejected(uav, Reason.UNKNOWN_SENDER) >= 1)
    assert uav.metrics.get("held") >= 1  # the junk did wait on the worker
    assert uav.metrics.get("internal_error") == 0


def test_every_rejection_is_reported_with_the_sender_its_envelope_names(
        members: Members, net: Net, nodes: Nodes, inline: bool) -> None:
    """``watch_rejections``: each rejected envelope, with its reason and the sender id its
    header claims (``None`` when it has no readable header); a watcher that raises is
    counted and changes nothing for the samples after it."""
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav)
    sub = uav.subscriber("fleet/uav1/cmd/**", inline=inline)
    pub = gcs.publisher(CMD, block=True)
    prime(pub, sub)
    seen: list[tuple[Reason, str, bytes | None]] = []
    uav.watch_rejections(lambda reason, ke, sid: seen.append((reason, ke, sid)))
    known = members.gcs.sender_id
    s = Sender(members.gcs.signing_key, clock=gcs.clock,
               recipients=[members.uav.decryption_key.public()])
    genuine = s.seal(b"once", keyexpr=CMD)
    inject(a, CMD, genuine)
    assert recv_payloads(sub, 1) == [b"once"]
    tampered = bytearray(s.seal(b"tampered", keyexpr=CMD))
    tampered[-1] ^= 1
    for data in (b"junk", genuine, bytes(tampered),
                 s.seal(b"moved", keyexpr="fleet/uav1/cmd/arm"),
                 b"SKSL\x01\x01\x07\x00" + bytes(16) + bytes(200)):
        inject(a, CMD, data)
    expected = [(Reason.MALFORMED, CMD, None), (Reason.REPLAYED, CMD, known),
                (Reason.BAD_SIGNATURE, CMD, known), (Reason.WRONG_KEYEXPR, CMD, known),
                (Reason.UNKNOWN_SENDER, CMD, bytes(16))]
    assert wait_for(lambda: len(seen) >= len(expected)), seen
    assert sorted(seen, key=repr) == sorted(expected, key=repr)

    def broken(reason: Reason, ke: str, sid: bytes | None) -> None:
        raise RuntimeError("a watcher's bug")

    uav.watch_rejections(broken)
    inject(a, CMD, b"junk again")
    assert wait_for(lambda: uav.metrics.get("handler_error") == 1)
    pub.put(b"still delivered")
    assert recv_payloads(sub, 1) == [b"still delivered"]
    assert uav.metrics.get("internal_error") == 0
