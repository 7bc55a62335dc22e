"""The receive core without any network: bytes and a clock in, actions out.

Real envelopes (``skyseal.crypto.Sender``) from an in-memory fleet, a real
``Receiver``, an injected wall clock for the receiver and explicit monotonic
``now`` values for the core. Nothing here opens a Zenoh session or a thread.
"""

from __future__ import annotations

import hashlib
import itertools
import os
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import pytest

import skyseal.crypto._stream as stream_module
import skyseal.transport._core as core_module
from skyseal.crypto import Opened, Reason, Receiver, Sender, suite_by_name
from skyseal.keyring import FleetTrust, NodeIdentity
from skyseal.transport import Metrics
from skyseal.transport._core import (
    Action,
    AskKey,
    AskSender,
    Deliver,
    ReceiveCore,
    Reject,
    Route,
)
from skyseal.transport._hold import (
    TRANSITIONS,
    Effect,
    HoldBook,
    HoldStateError,
    SlotEvent,
    SlotState,
    transition,
)

if TYPE_CHECKING:
    from conftest import Members

CMD = "fleet/uav1/cmd/setpoint"
OTHER = "fleet/uav1/cmd/land"


class WallClock:
    """µs since the Unix epoch, moved only by the test (starts just after the certificates)."""

    def __init__(self) -> None:
        self.us = time.time_ns() // 1000 + 1_000_000

    def __call__(self) -> int:
        return self.us


@dataclass
class Rig:
    """A core over the fleet's uav1 receiver, and what a test needs around it."""

    members: Members
    wall: WallClock
    core: ReceiveCore
    metrics: Metrics
    now: float = 1000.0
    ids: itertools.count[int] = field(default_factory=lambda: itertools.count(1))

    def sub(self, keyexpr: str = "fleet/uav1/cmd/**", *, inline: bool = False,
            queue_size: int = 256, content_type: str | None = None,
            max_payload: int | None = None) -> int:
        route = Route(id=next(self.ids), keyexpr=keyexpr, content_type=content_type,
                      suites=(suite_by_name("ed25519"),), queue_size=queue_size,
                      inline=inline, max_payload=max_payload)
        self.core.add(route)
        return route.id

    def sender(self, identity: NodeIdentity | None = None) -> Sender:
        who = identity or self.members.gcs
        return Sender(who.signing_key, clock=self.wall,
                      recipients=[self.members.uav.decryption_key.public()])

    def feed(self, sub: int, data: bytes, keyexpr: str = CMD) -> list[Action]:
        self.now += 0.001
        self.wall.us += 1000
        return self.core.feed(sub, keyexpr, data, self.now)

    def drain(self, limit: int = 10_000) -> list[Action]:
        """Every action the worker's steps give until it has nothing left."""
        out: list[Action] = []
        for _ in range(limit):
            got = self.core.step(self.now)
            if got is None:
                return out
            out += got
            self.core.done()
        raise AssertionError("the core never ran out of work")


def make_rig(members: Members, *, look_up: bool = False,
             trust: FleetTrust | None = None,
             suites: tuple[str, ...] = ("ed25519", "ed25519-signed")) -> Rig:
    wall = WallClock()
    fleet = members.fleet
    store = trust if trust is not None else fleet.trust
    receiver = Receiver(trust=store, authorize=fleet.authorizer, clock=wall, started_at_us=wall(),
                        decryption_key=members.uav.decryption_key,
                        suites=suites)
    metrics = Metrics()
    core = ReceiveCore(receiver, store, metrics=metrics, hold_seconds=1.0,
                       key_query_interval=0.25, fanout_seconds=2.5,
                       look_up_senders=look_up, now=1000.0)
    return Rig(members, wall, core, metrics)


@pytest.fixture
def rig(members: Members) -> Rig:
    return make_rig(members)


def payloads(actions: Sequence[Action], sub: int | None = None) -> list[bytes]:
    return [a.opened.payload for a in actions
            if isinstance(a, Deliver) and (sub is None or a.sub == sub)]


def reasons(actions: Sequence[Action]) -> list[Reason]:
    return [a.reason for a in actions if isinstance(a, Reject)]


# --- the basic paths -------------------------------------------------------------------


def test_inline_sample_is_delivered_by_feed_worker_sample_by_step(rig: Rig) -> None:
    inline = rig.sub(CMD, inline=True)
    s = rig.sender()
    # a stream's first sample has not verified: the worker opens it, within its budget
    assert rig.feed(inline, s.seal(b"zero", keyexpr=CMD)) == []
    assert payloads(rig.drain()) == [b"zero"]
    assert rig.core.verified(rig.members.gcs.sender_id, s.epoch)
    got = rig.feed(inline, s.seal(b"one", keyexpr=CMD))
    assert payloads(got) == [b"one"]  # a verified stream: opened right where it arrived
    assert rig.core.step(rig.now) is None  # nothing was queued

    queued = rig.sub(OTHER)
    t = rig.sender()
    assert rig.feed(queued, t.seal(b"two", keyexpr=OTHER), OTHER) == []
    assert payloads(rig.drain()) == [b"two"]


def test_junk_is_rejected_with_the_receivers_reason(rig: Rig) -> None:
    sub = rig.sub(CMD, inline=True)
    assert reasons(rig.feed(sub, b"junk")) == [Reason.MALFORMED]
    assert reasons(rig.feed(sub, b"SKSL\x02" + bytes(200))) == [Reason.UNSUPPORTED_VERSION]
    env = rig.sender().seal(b"x", keyexpr=OTHER)
    assert reasons(rig.feed(sub, env)) == [Reason.WRONG_KEYEXPR]


def test_unknown_key_is_held_asked_for_and_released_in_order(rig: Rig) -> None:
    sub = rig.sub(CMD, inline=True)
    s = rig.sender()
    first = s.seal(b"first", keyexpr=CMD, include_key=False)
    second = s.seal(b"second", keyexpr=CMD, include_key=True)
    sid = rig.members.gcs.sender_id
    assert rig.feed(sub, first) == []
    assert rig.drain() == [AskKey(sid, CMD)]  # its signature verified: the stream too
    assert rig.core.verified(sid, s.epoch)
    assert rig.core.holds.state_of(sid, CMD) is SlotState.KEY_WAIT
    assert rig.metrics.get("held") == 1
    # the stream is the worker's now: the next sample is not opened inline
    assert rig.feed(sub, second) == []
    assert payloads(rig.drain()) == [b"first", b"second"]
    assert rig.core.holds.state_of(sid, CMD) is SlotState.FREE
    third = s.seal(b"third", keyexpr=CMD)
    assert payloads(rig.feed(sub, third)) == [b"third"]  # inline again


def test_a_key_reply_releases_what_waited(rig: Rig) -> None:
    sub = rig.sub(CMD)
    s = rig.sender()
    sid = rig.members.gcs.sender_id
    rig.feed(sub, s.seal(b"held", keyexpr=CMD, include_key=False))
    assert rig.drain() == [AskKey(sid, CMD)]
    rig.core.post_key_reply(sid, CMD, s.key_envelope(keyexpr=CMD))
    assert payloads(rig.drain()) == [b"held"]
    rig.core.post_key_reply(sid, CMD, b"junk from a rogue responder")
    assert reasons(rig.drain()) == [Reason.MALFORMED]


def test_a_data_envelope_as_a_key_reply_does_not_spend_its_sequence_number(rig: Rig) -> None:
    """A rogue responder answers a key query with a genuine DATA envelope it captured
    before it reached this receiver: opening it as a reply would commit its sequence
    number, and the real copy would then be REPLAYED (a lost command)."""
    sub = rig.sub(CMD)
    s = rig.sender()
    sid = rig.members.gcs.sender_id
    rig.feed(sub, s.seal(b"held", keyexpr=CMD, include_key=False))
    assert rig.drain() == [AskKey(sid, CMD)]
    captured = s.seal(b"land", keyexpr=CMD, include_key=True)
    rig.core.post_key_reply(sid, CMD, captured)
    assert reasons(rig.drain()) == [Reason.MALFORMED]
    assert payloads(rig.feed(sub, captured) + rig.drain()) == [b"held", b"land"]


def test_a_sample_released_by_a_key_reply_is_not_overtaken_inline(rig: Rig) -> None:
    """The worker delivers released samples outside the node's lock: until it says done(),
    a newer sample of that stream must queue behind them, not open inline."""
    sub = rig.sub(CMD, inline=True)
    s = rig.sender()
    sid = rig.members.gcs.sender_id
    rig.feed(sub, s.seal(b"held", keyexpr=CMD, include_key=False))
    assert rig.drain() == [AskKey(sid, CMD)]
    rig.core.post_key_reply(sid, CMD, s.key_envelope(keyexpr=CMD))
    got = rig.core.step(rig.now)  # the release: its Deliver not yet carried out
    assert payloads(got or []) == [b"held"]
    assert rig.feed(sub, s.seal(b"newer", keyexpr=CMD)) == []  # queued, not inline
    rig.core.done()
    assert payloads(rig.drain()) == [b"newer"]
    assert payloads(rig.feed(sub, s.seal(b"inline", keyexpr=CMD))) == [b"inline"]


def test_held_samples_expire_and_are_re_queried(rig: Rig) -> None:
    sub = rig.sub(CMD)
    s = rig.sender()
    sid = rig.members.gcs.sender_id
    rig.feed(sub, s.seal(b"orphan", keyexpr=CMD, include_key=False))
    assert rig.drain() == [AskKey(sid, CMD)]
    rig.now += 0.3
    assert rig.drain() == [AskKey(sid, CMD)]  # re-queried
    rig.now += 1.0
    assert reasons(rig.drain()) == [Reason.UNKNOWN_KEY]
    assert rig.core.holds.state_of(sid, CMD) is SlotState.FREE
    assert rig.core.next_deadline() is None


def test_unknown_sender_is_looked_up_then_delivered(members: Members) -> None:
    fleet = members.fleet
    known = [c for c in (members.uav.certificate,) if c is not None]
    local = FleetTrust(fleet.authority.certificate, certificates=known)  # gcs1 unknown
    rig = make_rig(members, look_up=True, trust=local)
    sub = rig.sub(CMD, inline=True)
    sid = members.gcs.sender_id
    assert rig.feed(sub, rig.sender().seal(b"who?", keyexpr=CMD)) == [AskSender(sid)]
    assert rig.core.holds.state_of(sid) is SlotState.SENDER_WAIT
    cert = fleet.trust.certificate(sid)
    assert cert is not None
    local.add(cert)
    rig.core.post_sender_result(sid, True)
    assert payloads(rig.drain()) == [b"who?"]


def test_unknown_sender_answered_no_is_rejected(members: Members) -> None:
    local = FleetTrust(members.fleet.authority.certificate)
    rig = make_rig(members, look_up=True, trust=local)
    sub = rig.sub(CMD)
    sid = members.gcs.sender_id
    # held by the ingress filter itself: nothing for the worker to open
    assert rig.feed(sub, rig.sender().seal(b"who?", keyexpr=CMD)) == [AskSender(sid)]
    assert rig.drain() == []
    rig.core.post_sender_result(sid, False)
    assert reasons(rig.drain()) == [Reason.UNKNOWN_SENDER]


def test_overlapping_subscriptions_each_get_one_copy(rig: Rig) -> None:
    wide = rig.sub("fleet/uav1/cmd/**", inline=True)
    exact = rig.sub(CMD, inline=True)
    env = rig.sender().seal(b"both", keyexpr=CMD)
    assert rig.feed(wide, env) == []  # two subscriptions match: never inline
    assert rig.feed(exact, env) == []
    got = rig.drain()
    assert sorted((a.sub, a.opened.payload) for a in got if isinstance(a, Deliver)) == [
        (wide, b"both"), (exact, b"both")]
    rig.feed(wide, env)  # a replay of the same bytes, to each
    rig.feed(exact, env)
    assert reasons(rig.drain()) == [Reason.REPLAYED, Reason.REPLAYED]


def test_a_full_queue_overflows_and_a_removed_subscription_gets_nothing(rig: Rig) -> None:
    sub = rig.sub(CMD, queue_size=2)
    s = rig.sender()
    rig.feed(sub, s.seal(b"first", keyexpr=CMD))
    assert payloads(rig.drain()) == [b"first"]
    for i in range(4):
        rig.feed(sub, s.seal(b"%d" % i, keyexpr=CMD))
    route = rig.core.route(sub)
    assert route is not None
    assert route.overflow == 2
    assert rig.metrics.get("overflow") == 2
    assert payloads(rig.drain()) == [b"2", b"3"]  # the oldest went first
    for i in range(2):
        rig.feed(sub, s.seal(b"%d" % i, keyexpr=CMD))
    rig.core.remove(sub)
    assert rig.drain() == []
    assert rig.core.idle()


def test_opened_values_are_those_of_the_receiver(rig: Rig) -> None:
    sub = rig.sub(CMD, inline=True)
    s = rig.sender()
    rig.feed(sub, s.seal(b"first", keyexpr=CMD, content_type="t/x"))
    rig.drain()
    (action,) = rig.feed(sub, s.seal(b"v", keyexpr=CMD, content_type="t/x"))
    assert isinstance(action, Deliver)
    opened: Opened = action.opened
    assert (opened.seq, opened.epoch, opened.content_type) == (s.seq, s.epoch, "t/x")


# --- the ingress filter -------------------------------------------------------------


class HashCounter:
    """Stands in for ``hashlib`` in the receiver and the core: counts SHA-256 calls."""

    def __init__(self) -> None:
        self.calls = 0

    def sha256(self, data: object = b"") -> object:
        self.calls += 1
        return hashlib.sha256(data)  # type: ignore[arg-type]  # whatever the caller passed


@pytest.fixture
def hashes(monkeypatch: pytest.MonkeyPatch) -> HashCounter:
    counter = HashCounter()
    monkeypatch.setattr(stream_module, "hashlib", counter)
    monkeypatch.setattr(core_module, "hashlib", counter)
    return counter


def junk_of_each_kind(rig: Rig, captured: bytes) -> dict[str, tuple[Reason, bytes]]:
    """One sample of every kind the ingress filter must drop, from a plain attacker or an
    insider, keyed by kind: ``(reason, bytes on CMD)``."""
    m = rig.members
    gcs = rig.sender()
    stranger = NodeIdentity.generate("stranger", role="gcs")  # valid keys, no certificate
    random_id = bytearray(gcs.seal(b"r", keyexpr=CMD))
    random_id[8:24] = os.urandom(16)
    other = Sender(m.gcs.signing_key, clock=rig.wall,
                   recipients=[m.gcs2.decryption_key.public()])
    return {
        "garbage": (Reason.MALFORMED, os.urandom(300)),
        "bad magic": (Reason.MALFORMED, b"XKSL" + captured[4:]),
        "version": (Reason.UNSUPPORTED_VERSION, b"SKSL\x02" + captured[5:]),
        "suite": (Reason.UNSUPPORTED_SUITE, b"SKSL\x01\x7f" + captured[6:]),
        "uncertified sender": (Reason.UNKNOWN_SENDER,
                               rig.sender(stranger).seal(b"u", keyexpr=CMD)),
        "random sender id": (Reason.UNKNOWN_SENDER, bytes(random_id)),
        "oversized, known sender": (Reason.TOO_LARGE, gcs.seal(b"x" * 5000, keyexpr=CMD)),
        "replay": (Reason.REPLAYED, captured),
        "another key's envelope": (Reason.WRONG_KEYEXPR, gcs.seal(b"o", keyexpr=OTHER)),
        "insider without a grant": (Reason.NOT_AUTHORIZED,
                                    rig.sender(m.rogue).seal(b"n", keyexpr=CMD)),
        "for another recipient": (Reason.WRONG_RECIPIENT, other.seal(b"w", keyexpr=CMD)),
        # (an envelope from the future or over age goes on to open: its signature is
        # checked within the late budget and, if authentic, its replay state committed)
    }


def test_ingress_filter_drops_each_kind_before_any_queue_or_hash(
        rig: Rig, hashes: HashCounter) -> None:
    sub = rig.sub(CMD, max_payload=1024)  # a worker route: anything let through is queued
    captured = rig.sender().seal(b"legit", keyexpr=CMD)
    rig.feed(sub, captured)
    assert payloads(rig.drain()) == [b"legit"]
    kinds = junk_of_each_kind(rig, captured)
    hashes.calls = 0
    for kind, (reason, data) in kinds.items():
        got = rig.feed(sub, data)
        assert got == [Reject(sub, CMD, reason)], kind
        assert rig.core.idle(), kind  # nothing queued, held or in hand
    assert hashes.calls == 0
    assert rig.metrics.get("filtered") == len(kinds)
    assert rig.core.step(rig.now) is None


def test_an_inline_verified_stream_skips_no_check(rig: Rig, hashes: HashCounter) -> None:
    """On the inline path a verified stream's sample goes straight to open(), whose own
    cheap checks come first: junk of that stream is still rejected at feed, counted as
    filtered, never queued and never hashed."""
    sub = rig.sub(CMD, inline=True, max_payload=1024)
    s = rig.sender()
    first = s.seal(b"first", keyexpr=CMD)
    rig.feed(sub, first)
    assert payloads(rig.drain()) == [b"first"]
    big = s.seal(b"x" * 5000, keyexpr=CMD)
    moved = s.seal(b"m", keyexpr=OTHER)
    hashes.calls = 0
    assert rig.feed(sub, first) == [Reject(sub, CMD, Reason.REPLAYED)]
    assert rig.feed(sub, big) == [Reject(sub, CMD, Reason.TOO_LARGE)]
    assert rig.feed(sub, moved) == [Reject(sub, CMD, Reason.WRONG_KEYEXPR)]
    assert hashes.calls == 0
    assert rig.metrics.get("filtered") == 3
    assert rig.core.idle()


def test_an_unknown_sender_is_held_from_ingress_within_the_look_up_budget(
        members: Members, hashes: HashCounter) -> None:
    rig = make_rig(members, look_up=True)
    sub = rig.sub(CMD)
    ids = [os.urandom(16) for _ in range(50)]
    env = bytearray(rig.sender().seal(b"r", keyexpr=CMD))
    hashes.calls = 0
    asks = rejects = 0
    for sid in ids:
        env[8:24] = sid
        got = rig.feed(sub, bytes(env))
        asks += sum(isinstance(a, AskSender) for a in got)
        rejects += len(reasons(got))
    assert asks == 8  # pending look-ups at once (then 10 a second overall)
    assert rejects == 42
    assert rig.metrics.get("filtered") == 42
    assert hashes.calls == 0
    assert rig.core.step(rig.now) is None  # held, not queued for opening


def test_the_filter_judges_the_window_on_one_route_and_the_fan_out_on_several(
        rig: Rig) -> None:
    exact = rig.sub(CMD)
    env = rig.sender().seal(b"once", keyexpr=CMD)
    rig.feed(exact, env)
    rig.drain()
    assert rig.feed(exact, env) == [Reject(exact, CMD, Reason.REPLAYED)]  # at ingress
    wide = rig.sub("fleet/**")
    both = rig.sender().seal(b"both", keyexpr=CMD)
    assert rig.feed(exact, both) == []
    assert rig.feed(wide, both) == []  # the second copy is not a replay by the window
    assert sorted(a.sub for a in rig.drain() if isinstance(a, Deliver)) == [exact, wide]
    assert rig.feed(exact, both) == []  # with two routes, copies are judged on the worker
    assert rig.feed(wide, both) == []
    assert reasons(rig.drain()) == [Reason.REPLAYED, Reason.REPLAYED]


# --- fair scheduling -------------------------------------------------------------------


class Flood:
    """Junk of one kind, cheap per sample (a pool, header fields patched, as a flooder does)."""

    def __init__(self, rig: Rig, kind: str, captures: list[bytes]) -> None:
        m = rig.members
        self.kind, self.rig, self.captures, self.n = kind, rig, captures, 0
        stranger = NodeIdentity.generate("stranger", role="gcs")
        if kind == "insider stream":  # a granted fleet member flooding genuine envelopes
            self.insider = rig.sender(m.gcs2)
        pool_sender = rig.sender(stranger)
        self.pool = [pool_sender.seal(b"j" * 40, keyexpr=CMD) for _ in range(16)]
        self.big = rig.sender().seal(b"x" * 5000, keyexpr=CMD)
        self.gcs_id = m.gcs.sender_id

    def next(self) -> bytes:
        self.n += 1
        kind = self.kind
        if kind == "garbage":
            return os.urandom(16 + self.n % 500)
        if kind == "oversized":
            return self.big
        if kind == "replay":
            return self.captures[self.n % len(self.captures)]
        if kind == "insider stream":
            return self.insider.seal(b"i", keyexpr=CMD)
        base = bytearray(self.pool[self.n % len(self.pool)])
        base[32:40] = base[56:64] = (self.n + 1).to_bytes(8, "big")  # seq, and the nonce's
        base[40:48] = self.rig.wall.us.to_bytes(8, "big")  # fresh: meets the check it aims at
        if kind == "random sender ids":
            base[8:24] = os.urandom(16)
        elif kind == "known sender, bad signature":  # passes the filter: only a signature fails
            base[8:24] = self.gcs_id
        elif kind == "known sender, random epochs":  # ... each forgery a stream of its own
            base[8:24] = self.gcs_id
            base[24:32] = os.urandom(8)
        return bytes(base)  # "uncertified sender": as signed by a key nobody certified


FLOOD_KINDS = {  # kind: the reasons its samples end with (besides unverified_dropped)
    "garbage": {Reason.MALFORMED},
    "uncertified sender": {Reason.UNKNOWN_SENDER},
    "random sender ids": {Reason.UNKNOWN_SENDER},
    "known sender, bad signature": {Reason.BAD_SIGNATURE},
    "oversized": {Reason.TOO_LARGE},
    "replay": {Reason.REPLAYED},
    # genuine and granted, in a verified stream of its own: what the worker cannot keep up
    # with is dropped from that stream's queue, key blocks too (then unknown_key)
    "insider stream": {Reason.UNKNOWN_KEY},
}


@pytest.mark.parametrize("kind", FLOOD_KINDS)
def test_a_flood_of_any_kind_never_delays_a_verified_stream(members: Members,
                                                            kind: str) -> None:
    """50 Hz of genuine setpoints through a worker route, 400 junk samples between two of
    them, and a worker that only gets 10 steps per setpoint (far fewer than the junk):
    every setpoint is delivered, by the very next step after it arrives. Look-ups and key
    queries stay within their rate limits whatever the junk."""
    rig = make_rig(members, look_up=True)  # unknown senders may even be looked up
    sub = rig.sub(CMD, max_payload=1024)
    legit = rig.sender()
    captures: list[bytes] = []
    first = legit.seal(b"establish", keyexpr=CMD)
    rig.feed(sub, first)
    assert payloads(rig.drain()) == [b"establish"]
    captures.append(first)
    flood = Flood(rig, kind, captures)
    delivered: list[bytes] = []
    waits: list[int] = []
    rejected: Counter[Reason] = Counter()
    asks: Counter[type] = Counter()  # type: ignore[type-arg]  # action classes
    for i in range(60):
        for _ in range(400):
            got = rig.core.feed(sub, CMD, flood.next(), rig.now)
            rejected.update(reasons(got))
            asks.update(type(a) for a in got if isinstance(a, AskKey | AskSender))
        rig.now += 0.02  # 50 Hz
        rig.wall.us += 20_000
        data = legit.seal(b"sp %d" % i, keyexpr=CMD)
        captures.append(data)
        assert rig.core.feed(sub, CMD, data, rig.now) == []  # queued behind nothing
        for step in range(10):
            got = rig.core.step(rig.now) or []
            rig.core.done()
            rejected.update(reasons(got))
            asks.update(type(a) for a in got if isinstance(a, AskKey | AskSender))
            mine = [p for p in payloads(got) if p.startswith(b"sp ")]
            if mine:
                delivered += mine
                waits.append(step)
    assert delivered == [b"sp %d" % i for i in range(60)]
    # the verified stream went first; only another verified stream may take one turn
    assert max(waits) <= (1 if kind == "insider stream" else 0), waits
    snap = rig.metrics.snapshot()
    assert snap["internal_error"] == 0
    # at most 8 look-ups pending, 10 a second overall: 1.2 s of flood, whatever its rate
    assert asks[AskSender] <= 8 + 10 * 1.2
    if kind != "insider stream":  # key queries only for signatures that checked
        assert asks[AskKey] == 0
    assert set(rejected) <= FLOOD_KINDS[kind], rejected  # each kind met its own check
    assert set(rejected) == FLOOD_KINDS[kind] or kind == "insider stream", rejected
    if kind == "known sender, bad signature":
        # the only kind that reaches a signature check: within the budget (200/s, a
        # quarter second's burst), the rest waits in the small shared queue, oldest dropped
        assert 0 < rejected[Reason.BAD_SIGNATURE] <= 200 * 60 * 0.02 + 50
        assert snap["unverified_dropped"] > 0
    elif kind != "insider stream":
        # all at ingress, none queued; a few unknown senders held for a look-up (within
        # its budget) expire as unknown_sender later
        still_held = len(rig.core.holds)
        assert snap["filtered"] + snap["held"] - still_held == sum(rejected.values())


@pytest.mark.parametrize("kind", ["known sender, bad signature",
                                  "known sender, random epochs"])
def test_a_new_stream_of_a_flooded_sender_id_is_verified_within_a_few_turns(
        rig: Rig, kind: str) -> None:
    """A ground station restarts (a new epoch) while forgeries under its own sender id
    arrive 400 per setpoint, 100 times the unverified budget: its stream still wins a
    turn of the shared budget within a few setpoints, then is served first."""
    sub = rig.sub(CMD)
    flood = Flood(rig, kind, [])
    restarted = rig.sender()
    delivered: list[int] = []
    for i in range(50):
        for _ in range(400):
            rig.core.feed(sub, CMD, flood.next(), rig.now)
        rig.now += 0.02
        rig.wall.us += 20_000
        rig.core.feed(sub, CMD, restarted.seal(b"sp %d" % i, keyexpr=CMD), rig.now)
        for _ in range(10):
            got = rig.core.step(rig.now) or []
            rig.core.done()
            delivered += [int(p.split()[1]) for p in payloads(got)]
    assert delivered, "never verified"
    assert delivered[0] <= 5  # verified within a few setpoints (0.1 s) of its first
    assert delivered == list(range(delivered[0], 50))  # then every one, in order
    assert rig.core.verified(rig.members.gcs.sender_id, restarted.epoch)


def test_the_unverified_class_is_bounded_whatever_the_junk(rig: Rig) -> None:
    sub = rig.sub(CMD)
    flood = Flood(rig, "known sender, random epochs", [])
    for _ in range(5000):
        rig.core.feed(sub, CMD, flood.next(), rig.now)
        assert rig.core._unverified_n <= 64
    assert len(rig.core._unverified) <= 64
    assert len(rig.core._seen) <= 1024
    assert sum(rig.core._pending.values()) == rig.core._unverified_n
    assert rig.metrics.get("unverified_dropped") == 5000 - 64


def test_a_new_stream_is_verified_through_the_shared_budget_then_served_first(
        rig: Rig) -> None:
    sub = rig.sub(CMD)
    flood = Flood(rig, "known sender, bad signature", [])
    for _ in range(100):  # the shared queue is full of forgeries
        rig.core.feed(sub, CMD, flood.next(), rig.now)
    new = rig.sender()
    rig.feed(sub, new.seal(b"first", keyexpr=CMD))
    rig.feed(sub, new.seal(b"second", keyexpr=CMD))
    delivered: list[bytes] = []
    for _ in range(40):  # a second of budget: enough for the queue's 64
        rig.now += 0.025
        delivered += payloads(rig.drain())
    assert delivered == [b"first", b"second"]  # its turn came, in order
    assert rig.core.verified(rig.members.gcs.sender_id, new.epoch)
    rig.core.feed(sub, CMD, flood.next(), rig.now)
    rig.feed(sub, new.seal(b"third", keyexpr=CMD))
    assert payloads(rig.core.step(rig.now) or []) == [b"third"]  # verified: served first


# --- the hold transition table -----------------------------------------------------


def test_every_missing_pair_of_the_table_is_an_error() -> None:
    for state in SlotState:
        for event in SlotEvent:
            if (state, event) in TRANSITIONS:
                assert transition(state, event) == TRANSITIONS[(state, event)]
            else:
                with pytest.raises(HoldStateError, match=state.value):
                    transition(state, event)


def test_table_shape() -> None:
    # a key slot is never asked to look a sender up, nor a sender slot to re-query
    assert (SlotState.KEY_WAIT, SlotEvent.HOLD_SENDER) not in TRANSITIONS
    assert (SlotState.SENDER_WAIT, SlotEvent.QUERY_DUE) not in TRANSITIONS
    assert (SlotState.FREE, SlotEvent.QUERY_DUE) not in TRANSITIONS
    # release and denial always free the slot; expiry frees a key slot only when empty
    for (state, event), (after, effect) in TRANSITIONS.items():
        if event in (SlotEvent.RESOLVED, SlotEvent.DENIED):
            assert after is SlotState.FREE
        if effect is Effect.REFUSE:
            assert after is state


def test_the_book_walks_the_table() -> None:
    t = [100.0]
    book = HoldBook(ttl=1.0, query_interval=0.25, clock=lambda: t[0])
    from skyseal.transport._hold import Held  # noqa: PLC0415 - only this test builds items

    def item(reason: Reason = Reason.UNKNOWN_KEY) -> Held:
        return Held(1, "k", b"d", t[0], reason)

    assert book.state_of(b"s", "k") is SlotState.FREE
    book.hold_for_key(b"s", item())
    assert book.state_of(b"s", "k") is SlotState.KEY_WAIT
    assert len(book.take_key(b"s", "k")) == 1
    assert book.state_of(b"s", "k") is SlotState.FREE
    book.hold_for_sender(b"x", item(Reason.UNKNOWN_SENDER))
    t[0] += 2.0
    assert len(book.expired()) == 1
    assert book.state_of(b"x") is SlotState.SENDER_WAIT  # until the look-up answers
    assert book.take_sender(b"x", known=False) == []
    assert book.state_of(b"x") is SlotState.FREE


def test_a_new_publishers_first_burst_waits_whole_and_a_full_stream_keeps_its_first(
        rig: Rig, monkeypatch: pytest.MonkeyPatch) -> None:
    """A new stream's first samples arrive before the worker opens any: a burst of 16 is
    kept whole (the first carries the key block); past that, what arrives is dropped
    before it is parsed (a flood under one stream id costs a lookup each)."""
    sub = rig.sub(CMD)
    burst = rig.sender()
    for i in range(16):
        rig.core.feed(sub, CMD, burst.seal(b"b %d" % i, keyexpr=CMD), rig.now)
    assert payloads(rig.drain()) == [b"b %d" % i for i in range(16)]
    assert rig.metrics.get("unverified_dropped") == 0
    late = rig.sender()
    parsed: list[int] = []
    real_parse = stream_module.parse
    for i in range(20):  # 4 too many: the last 4 go, unparsed
        if i == 16:
            monkeypatch.setattr(stream_module, "parse",
                                lambda *a: parsed.append(1) or real_parse(*a))
        rig.core.feed(sub, CMD, late.seal(b"l %d" % i, keyexpr=CMD), rig.now)
    assert parsed == []
    monkeypatch.undo()
    assert payloads(rig.drain()) == [b"l %d" % i for i in range(16)]
    assert rig.metrics.get("unverified_dropped") == 4


def test_a_stream_faster_than_its_inline_budget_is_queued_for_the_worker(rig: Rig) -> None:
    """An inline route opens a verified stream's samples on Zenoh's thread up to the
    stream's budget (200/s, burst 50); past it they queue for the worker, in order, so
    a flooding stream (an insider's) never makes that thread verify at its rate."""
    sub = rig.sub(CMD, inline=True)
    fast = rig.sender()
    rig.feed(sub, fast.seal(b"first", keyexpr=CMD))
    assert payloads(rig.drain()) == [b"first"]  # verified through the worker
    inline: list[bytes] = []
    for i in range(100):  # 100 samples in 0.1 s: 1000/s
        inline += payloads(rig.feed(sub, fast.seal(b"f %d" % i, keyexpr=CMD)))
    assert 45 <= len(inline) <= 75  # the burst, and what 0.1 s at 200/s adds
    queued = payloads(rig.drain())
    assert inline + queued == [b"f %d" % i for i in range(100)]  # every one, in order
    slow = rig.sender(rig.members.gcs2)  # another stream keeps its own budget
    rig.feed(sub, slow.seal(b"s0", keyexpr=CMD))
    rig.drain()
    assert payloads(rig.feed(sub, slow.seal(b"s1", keyexpr=CMD))) == [b"s1"]


def test_a_copy_of_an_accepted_envelope_is_rejected_without_parsing(
        rig: Rig, monkeypatch: pytest.MonkeyPatch) -> None:
    sub = rig.sub(CMD, inline=True)
    genuine = rig.sender().seal(b"legit", keyexpr=CMD)
    rig.feed(sub, genuine)
    assert payloads(rig.drain()) == [b"legit"]
    parsed: list[int] = []
    real_parse = stream_module.parse
    monkeypatch.setattr(stream_module, "parse", lambda *a: parsed.append(1) or real_parse(*a))
    filtered = rig.metrics.get("filtered")
    for _ in range(50):
        assert rig.feed(sub, genuine) == [Reject(sub, CMD, Reason.REPLAYED)]
    assert parsed == []
    assert rig.metrics.get("filtered") == filtered + 50
    assert rig.core.idle()
    # the same bytes on another key are judged there, by the receiver's own steps
    other = rig.sub(OTHER, inline=True)
    assert rig.feed(other, genuine, keyexpr=OTHER) == [Reject(other, OTHER,
                                                              Reason.WRONG_KEYEXPR)]
    assert parsed


def test_an_unknown_sender_is_rejected_by_its_id_without_parsing(
        rig: Rig, monkeypatch: pytest.MonkeyPatch) -> None:
    sub = rig.sub(CMD)
    stranger = rig.sender(NodeIdentity.generate("stranger", role="gcs"))
    flood = [stranger.seal(b"u %d" % i, keyexpr=CMD) for i in range(50)]
    parsed: list[int] = []
    real_parse = stream_module.parse
    monkeypatch.setattr(stream_module, "parse", lambda *a: parsed.append(1) or real_parse(*a))
    for data in flood:
        assert rig.feed(sub, data) == [Reject(sub, CMD, Reason.UNKNOWN_SENDER)]
    assert parsed == []
    assert rig.core.idle()


@pytest.mark.parametrize("inline", [True, False], ids=["inline", "worker"])
def test_copies_of_a_streams_envelopes_do_not_spend_its_rate_budget(rig: Rig,
                                                                     inline: bool) -> None:
    """The attack runner's finding: delayed replays, copies moved to another key and
    copies from before a restart charged the genuine stream's bucket before their cheap
    rejection, so 200/s of them (no key needed) made gcs1's next setpoints rate_dropped."""
    route = Route(id=next(rig.ids), keyexpr="fleet/uav1/cmd/**", content_type=None,
                  suites=(suite_by_name("ed25519"),), queue_size=256, inline=inline,
                  max_rate=100.0, max_burst=10.0)
    rig.core.add(route)
    gcs = rig.sender()
    captured = [gcs.seal(b"c %d" % i, keyexpr=CMD) for i in range(5)]
    for env in captured:
        rig.feed(route.id, env)
    assert payloads(rig.drain()) == [b"c %d" % i for i in range(5)]
    rig.now += 1.0  # 10 tokens again, whatever the five took
    rig.wall.us += 1_000_000
    got: list[Action] = []
    for i in range(300):  # 1000/s of copies: replays, and copies put on another key
        env = captured[i % 5]
        got += rig.feed(route.id, env, keyexpr=OTHER if i % 2 else CMD)
    got += rig.drain()
    assert payloads(got) == []
    assert set(reasons(got)) <= {Reason.REPLAYED, Reason.WRONG_KEYEXPR}
    fresh = [gcs.seal(b"f %d" % i, keyexpr=CMD) for i in range(10)]
    out: list[Action] = []
    for env in fresh:
        out += rig.feed(route.id, env)
    out += rig.drain()
    assert payloads(out) == [b"f %d" % i for i in range(10)]
    assert rig.metrics.get("rate_dropped") == 0


def test_a_verified_stream_over_its_routes_max_rate_is_dropped_once_verified(
        rig: Rig, monkeypatch: pytest.MonkeyPatch) -> None:
    route = Route(id=next(rig.ids), keyexpr=CMD, content_type=None,
                  suites=(suite_by_name("ed25519"),), queue_size=256, inline=True,
                  max_rate=100.0, max_burst=10.0)
    rig.core.add(route)
    insider = rig.sender()
    rig.feed(route.id, insider.seal(b"first", keyexpr=CMD))
    assert payloads(rig.drain()) == [b"first"]
    opened: set[bytes] = set()  # the envelopes the receiver was asked to open
    real_open, real_next = Receiver.open, Receiver.open_next
    monkeypatch.setattr(Receiver, "open",
                        lambda *a, **k: opened.add(a[1]) or real_open(*a, **k))
    monkeypatch.setattr(Receiver, "open_next",
                        lambda *a, **k: opened.add(a[1]) or real_next(*a, **k))
    got: list[Action] = []
    for i in range(200):  # 200 in 0.2 s: 1000/s against 100/s, burst 10
        got += rig.feed(route.id, insider.seal(b"f %d" % i, keyexpr=CMD))
    got += rig.drain()
    delivered = payloads(got)
    assert 20 <= len(delivered) <= 40  # the burst and 0.2 s at 100/s
    # every one was verified before its excess was dropped: only what is accepted spends
    # the budget (forgeries under the stream's id cannot, the test below)
    assert len(opened) == 200
    assert rig.metrics.get("rate_dropped") == 200 - len(delivered)


def _forged_at(env: bytes, seq: int) -> bytes:
    """A live envelope's header with another (fresh) sequence number and nonce, and a
    signature that does not verify: what anyone on the link can make of a capture."""
    b = bytearray(env)
    b[32:40] = seq.to_bytes(8, "big")
    b[52:64] = env[48:52] + seq.to_bytes(8, "big")  # nonce = key_id ‖ seq
    b[-1] ^= 0x01
    return bytes(b)


@pytest.mark.parametrize("inline", [True, False], ids=["inline", "worker"])
def test_forgeries_under_a_live_streams_id_do_not_spend_its_rate_budget(rig: Rig,
                                                                        inline: bool) -> None:
    """1000/s of envelopes forged on gcs1's live stream id (its header from the link, fresh
    sequence numbers, a bad signature) against a 100/s budget: each costs a signature
    check, none a token, and every genuine setpoint is delivered."""
    route = Route(id=next(rig.ids), keyexpr=CMD, content_type=None,
                  suites=(suite_by_name("ed25519"),), queue_size=256, inline=inline,
                  max_rate=100.0, max_burst=10.0)
    rig.core.add(route)
    gcs = rig.sender()
    rig.feed(route.id, gcs.seal(b"first", keyexpr=CMD))
    assert payloads(rig.drain()) == [b"first"]
    got: list[Action] = []
    for i in range(40):  # ~48 genuine/s, 20 forgeries between each two
        genuine = gcs.seal(b"g %d" % i, keyexpr=CMD)
        for k in range(20):
            got += rig.feed(route.id, _forged_at(genuine, gcs.seq + 1000 + 20 * i + k))
        got += rig.feed(route.id, genuine)
        got += rig.drain()
    assert payloads(got) == [b"g %d" % i for i in range(40)]
    assert reasons(got).count(Reason.BAD_SIGNATURE) == 800
    assert rig.metrics.get("rate_dropped") == 0


def test_held_forgeries_under_a_stream_suite_id_do_not_hold_the_genuine_stream_back(
        members: Members) -> None:
    """The attack runner's unknown_key_flood on ed25519-stream: DATA under gcs1's live
    stream id with key ids it never announced is held for a key (nothing about it is
    authenticated), and while it waited, gcs1's genuine setpoints left the inline path and
    every one of them reopened all that waited: p99 14 ms instead of 3 ms. Held samples of
    a stream suite hold nothing back, and only a KEY envelope releases them."""
    rig = make_rig(members, suites=("ed25519-stream",))
    route = Route(id=next(rig.ids), keyexpr=CMD, content_type=None,
                  suites=(suite_by_name("ed25519-stream"),), queue_size=256, inline=True)
    rig.core.add(route)
    gcs = Sender(members.gcs.signing_key, clock=rig.wall, suite="ed25519-stream",
                 recipients=[members.uav.decryption_key.public()])
    key = gcs.announce(keyexpr=CMD, first=True)
    assert key is not None
    rig.feed(route.id, key)
    rig.feed(route.id, gcs.seal(b"first", keyexpr=CMD))
    assert payloads(rig.drain()) == [b"first"]
    for i in range(40):  # 50 Hz, two forgeries between each two (within the inline rate)
        rig.now += 0.017
        genuine = gcs.seal(b"g %d" % i, keyexpr=CMD)
        for k in range(2):  # same sender and epoch, a key id never announced
            b = bytearray(_forged_at(genuine, gcs.seq + 1000 + 4 * i + k))
            b[48:52] = (7 + k).to_bytes(4, "big")
            b[52:56] = b[48:52]
            got = rig.feed(route.id, bytes(b))  # held (or dropped), never delivered
            assert payloads(got) == []
        # the genuine sample is opened where it arrived, not queued behind the held ones
        assert payloads(rig.feed(route.id, genuine)) == [b"g %d" % i]
    assert rig.metrics.get("held") > 0
    assert payloads(rig.drain()) == []
