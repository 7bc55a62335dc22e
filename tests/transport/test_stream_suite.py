"""Stream-authenticated suites through SecureNode, over real Zenoh sessions on 127.0.0.1.

The publisher puts the stream's KEY envelope before the first DATA under a key
and repeats it after DATA (its burst, then every ``key_repeat_seconds``); the
receiver drops repeats of a key it holds before opening them (``key_known``);
a DATA envelope whose key is unknown proves nothing (it is not authenticated)
and never makes its stream verified. Stream suites are opt-in per route and
per publisher: a subscription's default stays the per-message-signed suite.
"""

from __future__ import annotations

import os
import struct
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import pytest

from skyseal.crypto import DecryptionKey, Family, Reason
from skyseal.transport import Message, SecureNode, SecurePublisher, Session

if TYPE_CHECKING:
    from conftest import Members, Net, Nodes

CMD = "fleet/uav1/cmd/land"
STREAM = "ed25519-stream"


def wait_for(predicate: Callable[[], object], timeout: float = 5.0) -> bool:
    """Poll ``predicate`` until it is true or ``timeout`` seconds pass."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() >= deadline:
            return bool(predicate())
        time.sleep(0.005)
    return True


def reach(session: Session, node: SecureNode, keyexpr: str) -> None:
    """Put junk from ``session`` until ``node`` rejects one: its subscription on
    ``keyexpr`` has reached ``session``, so nothing a publisher there puts next is lost
    to Zenoh's declaration delay (the first put of a stream carries its KEY)."""
    before = node.metrics.rejected(Reason.MALFORMED)
    deadline = time.monotonic() + 5.0
    while node.metrics.rejected(Reason.MALFORMED) == before:
        assert time.monotonic() < deadline, "the subscription never reached the publisher"
        session.put(keyexpr, b"junk")
        time.sleep(0.01)


class Inbox:
    """A handler that keeps what it is given."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.got: list[Message] = []

    def __call__(self, m: Message) -> None:
        with self.lock:
            self.got.append(m)

    def payloads(self) -> list[bytes]:
        with self.lock:
            return [m.payload for m in self.got]


def put_all(pub: SecurePublisher, payloads: list[bytes], period: float = 0.0) -> None:
    for p in payloads:
        pub.put(p)
        if period:
            time.sleep(period)


@pytest.mark.parametrize("n_rcpts", [1, 3])
def test_stream_suite_delivers_with_its_key_in_band(members: Members, net: Net, nodes: Nodes,
                                                     n_rcpts: int) -> None:
    """The KEY goes out before the first DATA: every message is delivered, in order,
    with no sample held and no key query (with 3 recipients: the receiver's MAC)."""
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav)
    assert STREAM in [s.name for s in uav.suites]  # the node's receiver takes it
    inbox = Inbox()
    sub = uav.subscriber(CMD, inbox, suites=[STREAM])
    assert sub.suites == (STREAM,)
    reach(a, uav, CMD)
    rcpts = None
    if n_rcpts > 1:
        others = [DecryptionKey.generate(Family.ED25519).public() for _ in range(n_rcpts - 1)]
        rcpts = [members.uav.decryption_key.public(), *others]
    # both put paths: one lock (DROP, paced: Zenoh may drop a burst) and the wire lock
    block = n_rcpts > 1
    pub = gcs.publisher(CMD, suite=STREAM, recipients=rcpts, block=block)
    sent = [b"setpoint %d" % i for i in range(20)]
    # a new stream's first samples wait, at most 16, until its first (the KEY) opened
    pub.put(sent[0])
    assert wait_for(lambda: inbox.payloads() == sent[:1])
    put_all(pub, sent[1:], period=0 if block else 0.005)
    assert wait_for(lambda: len(inbox.payloads()) == len(sent)), (
        inbox.payloads(), uav.metrics.snapshot())
    assert inbox.payloads() == sent
    assert {m.suite for m in inbox.got} == {STREAM}
    assert len(pub.recipients) == n_rcpts
    assert uav.metrics.get("held") == 0
    assert uav.metrics.get("key_queries") == 0
    assert gcs.metrics.get("key_announced") >= 1
    assert gcs.metrics.get("published") == len(sent)  # DATA only


def test_default_route_suites_stay_per_message_signed(members: Members, net: Net,
                                                      nodes: Nodes) -> None:
    """Stream data is accepted only where a route names the suite."""
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav)
    inbox = Inbox()
    sub = uav.subscriber(CMD, inbox)
    assert sub.suites == ("ed25519",)
    reach(a, uav, CMD)
    pub = gcs.publisher(CMD, suite=STREAM)
    pub.put(b"not for a default route")
    assert wait_for(lambda: uav.metrics.rejected(Reason.UNSUPPORTED_SUITE) >= 2)  # KEY, DATA
    assert inbox.payloads() == []


def test_rotation_mid_stream_delivers_everything(members: Members, net: Net,
                                                 nodes: Nodes) -> None:
    """A new key every 4 messages: each is announced before its first DATA."""
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav)
    inbox = Inbox()
    uav.subscriber(CMD, inbox, suites=[STREAM], inline=True)
    reach(a, uav, CMD)
    # block: a DROP publisher's back-to-back burst may lose a KEY to Zenoh's queue
    pub = gcs.publisher(CMD, suite=STREAM, rotate_after_messages=4, block=True)
    sent = [b"sp %d" % i for i in range(30)]
    pub.put(sent[0])  # a new stream's first samples wait, at most 16, for its first KEY
    assert wait_for(lambda: inbox.payloads() == sent[:1])
    put_all(pub, sent[1:])
    assert wait_for(lambda: len(inbox.payloads()) == len(sent))
    assert inbox.payloads() == sent
    assert uav.metrics.get("key_queries") == 0
    assert uav.metrics.get("held") == 0
    assert uav.metrics.get("unwraps") >= 7  # one per key: 30 / 4 rotations


def test_late_joiner_gets_the_key_from_the_periodic_announcement(members: Members, net: Net,
                                                                 nodes: Nodes) -> None:
    """A receiver that joins after the burst learns the key from the KEY repeated after
    DATA every key_repeat_seconds (its key queryable is gone: no query can answer)."""
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    pub = gcs.publisher(CMD, suite=STREAM, key_repeat_seconds=0.05)
    pub.put(b"before anyone listens")
    pub._queryable.close()  # only the in-band announcement is left
    uav = nodes.node(b, members.uav)
    inbox = Inbox()
    uav.subscriber(CMD, inbox, suites=[STREAM])
    reach(a, uav, CMD)
    stop = threading.Event()

    def run() -> None:
        i = 0
        while not stop.is_set():
            pub.put(b"late %d" % i)
            i += 1
            time.sleep(0.01)

    t = threading.Thread(target=run)
    t.start()
    try:
        assert wait_for(lambda: len(inbox.payloads()) >= 10)
    finally:
        stop.set()
        t.join()
    assert all(p.startswith(b"late ") for p in inbox.payloads())


def test_late_joiner_gets_the_key_by_query(members: Members, net: Net, nodes: Nodes) -> None:
    """With no repeat due, the first DATA it sees is held and the key is queried."""
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    pub = gcs.publisher(CMD, suite=STREAM, key_repeat_seconds=3600.0)
    pub.put(b"before anyone listens")
    uav = nodes.node(b, members.uav)
    inbox = Inbox()
    uav.subscriber(CMD, inbox, suites=[STREAM])
    reach(a, uav, CMD)
    pub.put(b"held, then released")
    assert wait_for(lambda: inbox.payloads() == [b"held, then released"])
    assert uav.metrics.get("key_queries") >= 1
    assert uav.metrics.get("held") >= 1


_KEY_ID_AT = 48  # envelope-v1 §2.1: key id (4), then the nonce: key id (4) ‖ seq (8)


def forge_unknown_key(genuine: bytes, *, epoch: int, seq: int) -> bytes:
    """``genuine`` (a stream DATA envelope) claiming ``epoch`` and a key nobody announced:
    well-formed, its sender known and granted, so it passes every cheap check."""
    b = bytearray(genuine)
    key_id = int.from_bytes(os.urandom(4), "big")
    b[24:32] = epoch.to_bytes(8, "big")
    b[32:40] = seq.to_bytes(8, "big")
    b[_KEY_ID_AT:_KEY_ID_AT + 4] = key_id.to_bytes(4, "big")
    b[52:64] = struct.pack(">IQ", key_id, seq)
    return bytes(b)


def test_forged_unknown_key_data_never_verifies_its_stream(members: Members, net: Net,
                                                            nodes: Nodes) -> None:
    """A stream DATA envelope under an unknown key is refused before anything is
    authenticated: it must not promote its (sender, epoch) to a verified stream, and a
    flood of them does not keep the genuine verified stream from being delivered."""
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav)
    inbox = Inbox()
    uav.subscriber(CMD, inbox, suites=[STREAM], inline=True)
    captured: list[bytes] = []
    spy = net.connector(net.sessions[0].config.listen[0])
    spy.subscribe(CMD, lambda _k, d: captured.append(d))
    reach(a, uav, CMD)
    pub = gcs.publisher(CMD, suite=STREAM)
    pub.put(b"first")
    assert wait_for(lambda: inbox.payloads() == [b"first"])
    def data_envelopes() -> list[bytes]:  # kind 1 (the reach() junk is 4 bytes)
        return [d for d in list(captured) if len(d) > 70 and d[6] == 1]

    assert wait_for(data_envelopes)
    genuine = data_envelopes()[0]
    sid = members.gcs.sender_id
    forged_epoch = int.from_bytes(os.urandom(8), "big") | 1
    junk = a.publisher(CMD)
    sent = []
    for i in range(300):
        junk.put(forge_unknown_key(genuine, epoch=forged_epoch, seq=1000 + i))
        if i % 30 == 0:
            sent.append(b"genuine %d" % i)
            pub.put(sent[-1])
    assert wait_for(lambda: inbox.payloads()[1:] == sent)
    assert wait_for(lambda: uav.metrics.rejected(Reason.UNKNOWN_KEY)
                    + uav.metrics.get("unverified_dropped") > 0)
    with uav._cond:
        assert not uav._core.verified(sid, forged_epoch)
        assert uav._core.verified(sid, pub._sender.epoch)  # the genuine one is


def test_key_repeats_are_dropped_unopened_and_counted(members: Members, net: Net,
                                                      nodes: Nodes) -> None:
    """KEY envelopes repeated after DATA never reach the handler and are not opened
    again (one key-cache lookup each: ``key_known``)."""
    a, b = net.pair()
    gcs = nodes.node(a, members.gcs)
    uav = nodes.node(b, members.uav)
    inbox = Inbox()
    uav.subscriber(CMD, inbox, suites=[STREAM])
    reach(a, uav, CMD)
    pub = gcs.publisher(CMD, suite=STREAM, key_repeat_seconds=0.02, block=True)
    sent = [b"sp %d" % i for i in range(25)]
    pub.put(sent[0])
    assert wait_for(lambda: inbox.payloads() == sent[:1])
    put_all(pub, sent[1:], period=0.01)
    assert wait_for(lambda: len(inbox.payloads()) == len(sent))
    assert inbox.payloads() == sent
    announced = gcs.metrics.get("key_announced")
    assert announced >= 3
    # all but the first (opened: it brought the key) are dropped before the receiver
    assert wait_for(lambda: uav.metrics.get("key_known") == announced - 1)
