"""Stream-authenticated suites (docs/envelope-v1.md §3.3): signed KEY, AEAD-only DATA.

What they must keep: a DATA envelope is accepted only under a key that a signed
KEY envelope of its sender announced, bound as that KEY envelope says (key
expression, content type, recipients, suite); with two or more recipients no
recipient can forge to another (receiver-specific MACs); replay, freshness and
the cheap checks stay as for every suite. What they give up is stated and
tested too: a recipient can forge messages to itself.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from skyseal.crypto import (
    Family,
    Opened,
    Reason,
    Receiver,
    Rejected,
    Sender,
    StaticTrust,
    allow_all,
    envelope_overhead,
    suite_by_name,
)
from skyseal.crypto._codec import (
    FIXED_LEN,
    FLAG_KEYBLOCK,
    KIND_DATA,
    SIG_LABEL,
    nonce_for,
    pack_header,
    parse,
)
from skyseal.crypto._stream import _mac_digest, receiver_mac
from skyseal.crypto._suites import SUITES
from tests.conftest import FakeClock, Node, make_node

KE = "fleet/uav1/cmd/setpoint"
OTHER_KE = "fleet/uav1/cmd/land"
CT = "ros2:px4_msgs/msg/TrajectorySetpoint"


class Fleet:
    """A ground sender and ``n`` receivers of one stream-suite stream."""

    def __init__(self, clock: FakeClock, n: int, family: Family = Family.ED25519,
                 **receiver_kw: object) -> None:
        self.clock = clock
        self.suite = suite_by_name(f"{family.value}-stream")
        self.gcs = make_node("gcs1", "gcs", family)
        self.uavs = [make_node(f"uav{i}", "uav", family) for i in range(n)]
        self.trust = StaticTrust([self.gcs.peer(), *(u.peer() for u in self.uavs)])
        self.sender = Sender(self.gcs.signing, clock=clock, suite=self.suite,
                             recipients=[u.decryption.public() for u in self.uavs])
        self.receivers = [self.receiver(u, **receiver_kw) for u in self.uavs]

    def receiver(self, node: Node, **kw: object) -> Receiver:
        return Receiver(trust=self.trust, authorize=allow_all, clock=self.clock,
                        decryption_key=node.decryption,
                        suites=[self.suite, suite_by_name(self.suite.family.value)],
                        **{"started_at_us": self.clock(), **kw})  # type: ignore[arg-type]  # test-only keyword pass-through

    def key(self, keyexpr: str = KE) -> bytes:
        env = self.sender.announce(keyexpr=keyexpr, content_type=CT, first=True)
        assert env is not None
        return env

    def seal(self, payload: bytes, keyexpr: str = KE) -> bytes:
        return self.sender.seal(payload, keyexpr=keyexpr, content_type=CT)


def seeded(seed: bytes) -> Callable[[int], bytes]:
    """Deterministic randomness from ``seed``: two senders made with the same seed draw the
    same epoch, content keys and MAC keys."""
    state = {"n": 0}

    def draw(k: int) -> bytes:
        out = b""
        while len(out) < k:
            out += hashlib.sha256(seed + state["n"].to_bytes(4, "big")).digest()
            state["n"] += 1
        return out[:k]
    return draw


def reason(rcv: Receiver, env: bytes, keyexpr: str = KE) -> Reason | Opened:
    try:
        return rcv.open(env, keyexpr=keyexpr, content_type=CT)
    except Rejected as exc:
        return exc.reason


def forge(holder: Receiver, template: bytes, payload: bytes, *, sender: Node,
          keyexpr: str = KE, recipients: bytes | None = None, seq_add: int = 1,
          ctype: bytes | None = None) -> bytes:
    """What a recipient can build with the stream key it holds: a DATA envelope with a valid
    AES-GCM tag under it, and (2+ recipients) the MAC of its own slot; the others random."""
    p = parse(template, {s.id: s for s in SUITES.values()})
    entry = holder._key_cache.get(p.sender_id, p.epoch, p.key_id)
    assert entry is not None, "the holder must hold the key"
    rcpts = bytes(template[p.rcpt_start : p.rcpt_start + 8 * p.rcpt_count]) \
        if recipients is None else recipients
    count = len(rcpts) // 8
    seq = p.seq + seq_add
    nonce = nonce_for(p.key_id, seq)
    header = pack_header(suite=p.suite, kind=KIND_DATA, flags=0, sender_id=p.sender_id,
                         epoch=p.epoch, seq=seq, timestamp=p.timestamp, key_id=p.key_id,
                         nonce=nonce, keyexpr=keyexpr.encode(),
                         ctype=p.ctype if ctype is None else ctype,
                         recipients=rcpts, rcpt_count=count, keyblock=b"",
                         body_len=len(payload) + 16)
    body = entry.aead.encrypt(nonce, payload, header)
    macs = b""
    if count > 1:
        digest = _mac_digest(header, body)
        macs = b"".join(receiver_mac(entry.mac_key, digest) if i == entry.mac_index
                        else os.urandom(16) for i in range(count))
    del sender  # the sender's signing key is NOT needed: that is the point
    return header + body + macs


# --- the round trip -----------------------------------------------------------


@pytest.mark.parametrize("n", [1, 3])
def test_every_recipient_opens_after_the_key(clock: FakeClock, family: Family, n: int) -> None:
    f = Fleet(clock, n, family)
    key, data = f.key(), f.seal(b"setpoint")
    for rcv in f.receivers:
        assert reason(rcv, data) is Reason.UNKNOWN_KEY  # no key yet, and nothing spent
        opened = reason(rcv, key)
        assert isinstance(opened, Opened)
        assert opened.is_key
        got = reason(rcv, data)  # what waited for its key (a transport holds it) opens
        assert isinstance(got, Opened)
        assert got.payload == b"setpoint"
    data2 = f.seal(b"next")
    for rcv in f.receivers:
        opened = reason(rcv, data2)
        assert isinstance(opened, Opened)
        assert opened.payload == b"next"
        assert not opened.is_key


def test_data_has_no_signature_and_one_mac_per_recipient_from_two(clock: FakeClock) -> None:
    one, three = Fleet(clock, 1), Fleet(clock, 3)
    payload = b"p" * 100
    # header + key expression + content type + recipients + body_len + payload + GCM tag
    base = FIXED_LEN + len(KE) + len(CT) + 4 + len(payload) + 16
    assert len(one.seal(payload)) == base + 8
    assert len(three.seal(payload)) == base + 3 * 8 + 3 * 16
    # smaller than the per-message-signed suite's envelope by signature and commitment
    signed = Sender(one.gcs.signing, clock=clock, suite="ed25519",
                    recipients=[one.uavs[0].decryption.public()])
    without_key = signed.seal(payload, keyexpr=KE, content_type=CT, include_key=False)
    assert len(without_key) == base + 8 + 64 + 32


def test_a_key_block_in_data_is_refused(clock: FakeClock) -> None:
    f = Fleet(clock, 1)
    with pytest.raises(Exception, match="KEY envelopes only"):
        f.sender.seal(b"x", keyexpr=KE, content_type=CT, include_key=True)
    rcv = f.receivers[0]
    reason(rcv, f.key())
    data = bytearray(f.seal(b"x"))
    data[7] = FLAG_KEYBLOCK  # claims a key block it does not carry: structure first
    assert reason(rcv, bytes(data)) is Reason.MALFORMED


def test_a_signature_where_the_macs_go_is_malformed(clock: FakeClock) -> None:
    f = Fleet(clock, 1)
    rcv = f.receivers[0]
    reason(rcv, f.key())
    data = f.seal(b"x")
    signed = data + f.gcs.signing.sign(SIG_LABEL + hashlib.sha256(data).digest())
    assert reason(rcv, signed) is Reason.MALFORMED


# --- what a recipient cannot do ------------------------------------------------


def test_a_recipient_cannot_forge_to_another(clock: FakeClock) -> None:
    f = Fleet(clock, 3)
    key, data = f.key(), f.seal(b"genuine")
    for rcv in f.receivers:
        reason(rcv, key)
        assert isinstance(reason(rcv, data), Opened)
    insider, victims = f.receivers[0], f.receivers[1:]
    forged = forge(insider, data, b"land now", sender=f.gcs)
    for rcv in victims:
        assert reason(rcv, forged) is Reason.DECRYPT_FAILED
    # what is given up, stated in the spec: a recipient can forge messages to itself
    got = reason(insider, forged)
    assert isinstance(got, Opened)
    assert got.payload == b"land now"
    # the forgery advanced no window: the sender's next envelope is accepted everywhere
    nxt = f.seal(b"after")
    for rcv in victims:
        assert isinstance(reason(rcv, nxt), Opened)


def test_dropping_the_other_recipients_does_not_drop_the_macs(clock: FakeClock) -> None:
    """The recipient list is the one the signed KEY envelope bound: an insider cannot
    re-address a DATA envelope to the victim alone, where no MAC would be checked."""
    f = Fleet(clock, 2)
    key, data = f.key(), f.seal(b"genuine")
    for rcv in f.receivers:
        reason(rcv, key)
        reason(rcv, data)
    insider, victim = f.receivers
    forged = forge(insider, data, b"land now", sender=f.gcs,
                   recipients=f.uavs[1].decryption.public().rcpt_id)
    assert reason(victim, forged) is Reason.DECRYPT_FAILED


def test_the_key_expression_is_the_one_the_key_envelope_bound(clock: FakeClock) -> None:
    f = Fleet(clock, 1)
    rcv = f.receivers[0]
    key, data = f.key(), f.seal(b"setpoint")
    reason(rcv, key)
    assert isinstance(reason(rcv, data), Opened)
    # a holder of the key re-binds it to another key the sender may also publish on
    moved = forge(rcv, data, b"land", sender=f.gcs, keyexpr=OTHER_KE)
    assert reason(rcv, moved, keyexpr=OTHER_KE) is Reason.DECRYPT_FAILED


def test_the_content_type_is_the_one_the_key_envelope_bound(clock: FakeClock) -> None:
    """Also on an established stream (the receiver's fast path), and on a route that takes
    any content type: same length, valid tag under the key, other type: refused."""
    f = Fleet(clock, 1)
    rcv = f.receivers[0]
    reason(rcv, f.key())
    data = f.seal(b"setpoint")
    assert isinstance(rcv.open(data, keyexpr=KE), Opened)
    assert isinstance(rcv.open(f.seal(b"again"), keyexpr=KE), Opened)
    other = CT.replace("TrajectorySetpoint", "VehicleCommandXXXX").encode()
    assert len(other) == len(CT)
    forged = forge(rcv, data, b"arm", sender=f.gcs, seq_add=5, ctype=other)
    with pytest.raises(Rejected) as info:
        rcv.open(forged, keyexpr=KE)
    assert info.value.reason is Reason.DECRYPT_FAILED


def test_a_key_serves_only_the_suite_that_announced_it(clock: FakeClock) -> None:
    """Same sender, epoch, key id and content key, announced by the per-message-signed
    suite (no MAC keys, nothing bound): a stream DATA envelope under it is refused."""
    seed = os.urandom(32)
    f = Fleet(clock, 1)
    uav = f.uavs[0]
    signed = Sender(f.gcs.signing, clock=clock, suite="ed25519",
                    recipients=[uav.decryption.public()], rng=seeded(seed))
    stream = Sender(f.gcs.signing, clock=clock, suite=f.suite,
                    recipients=[uav.decryption.public()], rng=seeded(seed))
    assert (signed.epoch, signed.key_id) == (stream.epoch, stream.key_id)
    rcv = f.receivers[0]
    assert isinstance(reason(rcv, signed.seal(b"a", keyexpr=KE, content_type=CT)), Opened)
    stream.seal(b"b", keyexpr=KE, content_type=CT)  # seq 1 was the signed one's
    assert reason(rcv, stream.seal(b"c", keyexpr=KE, content_type=CT)) is Reason.DECRYPT_FAILED


def test_a_key_envelope_with_a_wrong_commitment_is_not_cached(clock: FakeClock) -> None:
    f = Fleet(clock, 1)
    rcv = f.receivers[0]
    key = bytearray(f.key())
    sig = f.suite.sig_len
    key[-sig - 1] ^= 1  # the last byte of the body: the commitment
    body = bytes(key[:-sig])
    resigned = body + f.gcs.signing.sign(SIG_LABEL + hashlib.sha256(body).digest())
    assert reason(rcv, resigned) is Reason.DECRYPT_FAILED
    assert reason(rcv, f.seal(b"x")) is Reason.UNKNOWN_KEY
    assert rcv.unwraps == 1


@pytest.mark.parametrize("where", ["timestamp", "ciphertext", "tag"])
def test_tampering_fails_the_tag(clock: FakeClock, where: str) -> None:
    f = Fleet(clock, 1)
    rcv = f.receivers[0]
    reason(rcv, f.key())
    data = bytearray(f.seal(b"payload bytes"))
    at = {"timestamp": 45, "ciphertext": len(data) - 20,
          "tag": len(data) - 1}[where]
    data[at] ^= 1
    assert reason(rcv, bytes(data)) is Reason.DECRYPT_FAILED


# --- freshness and replay --------------------------------------------------------


def test_replay_and_over_age_judged_without_a_signature(clock: FakeClock) -> None:
    f = Fleet(clock, 1, late_checks_burst=0)  # no signature budget at all
    rcv = f.receivers[0]
    reason(rcv, f.key())
    data = f.seal(b"x")
    assert isinstance(reason(rcv, data), Opened)
    assert reason(rcv, data) is Reason.REPLAYED
    late = f.seal(b"late")
    clock.advance(3)  # max_age is 2 s
    # the stream key authenticates it: LATE (authentic, first copy), then REPLAYED
    assert reason(rcv, late) is Reason.LATE
    assert reason(rcv, late) is Reason.REPLAYED
    # an over-age one under a key the receiver does not hold: STALE, unauthenticated
    other = Fleet(clock, 1, late_checks_burst=0)
    other.key()
    old = other.seal(b"old")
    clock.advance(3)
    fresh_receiver = other.receiver(other.uavs[0], started_at_us=clock() - 10_000_000)
    assert reason(fresh_receiver, old) is Reason.STALE


def test_a_forged_high_sequence_number_does_not_move_the_window(clock: FakeClock) -> None:
    f = Fleet(clock, 2)
    key, data = f.key(), f.seal(b"a")
    for rcv in f.receivers:
        reason(rcv, key)
        reason(rcv, data)
    insider, victim = f.receivers
    forged = forge(insider, data, b"jump", sender=f.gcs, seq_add=5000)
    assert reason(victim, forged) is Reason.DECRYPT_FAILED
    assert isinstance(reason(victim, f.seal(b"b")), Opened)


# --- the announcement schedule -------------------------------------------------------


def test_announce_schedule(clock: FakeClock) -> None:
    f = Fleet(clock, 1)
    s = f.sender
    kw = {"keyexpr": KE, "content_type": CT}
    assert s.announce(first=True, **kw) is not None  # a new key: before the first DATA
    assert s.announce(first=True, **kw) is None      # ... once
    s.seal(b"1", keyexpr=KE, content_type=CT)
    # the burst: two more after the data (key_burst 3 in all)
    assert s.announce(first=False, **kw) is not None
    assert s.announce(first=False, **kw) is not None
    assert s.announce(first=False, **kw) is None
    clock.advance(0.25)  # key_repeat_seconds
    assert s.announce(first=False, **kw) is not None
    assert s.announce(first=False, **kw) is None
    clock.advance(600)  # rotate_after_seconds: the next first=True rotates and announces
    kid = s.key_id
    assert s.announce(first=True, **kw) is not None
    assert s.key_id == kid + 1
    # other suites never announce this way
    signed = Sender(f.gcs.signing, clock=clock, suite="ed25519",
                    recipients=[f.uavs[0].decryption.public()])
    assert signed.announce(first=True, **kw) is None


def test_a_rotation_delivers_across_the_boundary(clock: FakeClock) -> None:
    f = Fleet(clock, 3)
    got: list[list[bytes]] = [[] for _ in f.receivers]
    for i in range(6):
        if i == 3:
            clock.advance(601)
        envs = []
        pre = f.sender.announce(keyexpr=KE, content_type=CT, first=True)
        if pre is not None:
            envs.append(pre)
        envs.append(f.seal(b"%d" % i))
        post = f.sender.announce(keyexpr=KE, content_type=CT, first=False)
        if post is not None:
            envs.append(post)
        for rcv, out in zip(f.receivers, got, strict=True):
            for env in envs:
                opened = reason(rcv, env)
                assert isinstance(opened, Opened), opened
                if not opened.is_key:
                    out.append(opened.payload)
    assert all(out == [b"%d" % i for i in range(6)] for out in got)
    assert all(rcv.unwraps == 2 for rcv in f.receivers)
    assert all(rcv.has_key(f.gcs.signing.public().sender_id, f.sender.epoch, f.sender.key_id)
               for rcv in f.receivers)


def test_overhead_of_the_stream_suites() -> None:
    # the KEY envelope is the larger: the signature, the commitment, 64 wraps of 64 bytes
    assert envelope_overhead(suite_by_name("ed25519-stream")) == \
        70 + 1024 + 255 + 4 + 64 + 32 + 64 * (8 + 32 + 64 + 16)
    assert {s.name for s in SUITES.values() if s.stream} == \
        {"ed25519-stream", "p256-stream", "pq-stream"}


# --- the fast path of an established stream ------------------------------------------



class _Twin:
    """Two receivers fed alike; ``slow`` forgets the fast-path state after every open, so
    it always runs the whole procedure: their verdicts must agree."""

    def __init__(self, clock: FakeClock, suite: str = "ed25519-stream") -> None:
        self.fleet = f = Fleet(clock, 2)
        if suite != f.suite.name:  # a per-message-signed suite: its key block in DATA
            f.suite = suite_by_name(suite)
            f.sender = Sender(f.gcs.signing, clock=clock, suite=f.suite,
                              recipients=[u.decryption.public() for u in f.uavs])
        uav = f.uavs[0]
        self.fast = f.receiver(uav)
        self.slow = f.receiver(uav)
        if f.suite.stream:
            self.both(f.key())

    def both(self, env: bytes, keyexpr: str = KE) -> tuple[object, object]:
        out = []
        for rcv in (self.fast, self.slow):
            got = reason(rcv, env, keyexpr)
            out.append(got.payload if isinstance(got, Opened) else got)
        self.slow._fast.clear()
        return out[0], out[1]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.integers(0, 400), st.integers(1, 255),
                          st.sampled_from(["fresh", "mutate", "replay", "age", "revoke"])),
                min_size=1, max_size=12))
def test_fast_path_agrees_with_the_procedure(steps: list[tuple[int, int, str]]) -> None:
    _agree(steps, "ed25519-stream")


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.integers(0, 400), st.integers(1, 255),
                          st.sampled_from(["fresh", "mutate", "replay", "age", "revoke",
                                           "signature", "commitment", "keyblock"])),
                min_size=1, max_size=12))
def test_signed_fast_path_agrees_with_the_procedure(steps: list[tuple[int, int, str]]) -> None:
    """The same for a per-message-signed suite, whose fast path checks the signature and
    the key commitment itself and names their verdicts."""
    _agree(steps, "ed25519")


def _agree(steps: list[tuple[int, int, str]], suite: str) -> None:
    clock = FakeClock()
    twin = _Twin(clock, suite)
    f = twin.fleet
    last = f.seal(b"first")
    assert twin.both(last) == (b"first", b"first")
    for _ in range(3):  # past the key block's burst: the next DATA envelopes carry none
        clock.advance(0.01)
        assert twin.both(f.seal(b"burst")) == (b"burst", b"burst")
    assert twin.fast._fast  # the fast path is what the steps below compare
    for at, flip, what in steps:
        clock.advance(0.01)
        if what == "keyblock":
            clock.advance(0.25)  # key_repeat_seconds: this one carries the key block
        env = f.seal(b"payload %d" % at)
        if what == "signature":
            b = bytearray(env)
            b[len(b) - 1 - at % 64] ^= flip
            env = bytes(b)
        elif what == "commitment":
            # a commitment the sender signed but that does not name the key it used
            env = _resigned(f, env, parse(env, {f.suite.id: f.suite}).aad_end + at % 32, flip)
        elif what == "mutate":
            b = bytearray(env)
            b[at % len(b)] ^= flip
            env = bytes(b)
        elif what == "replay":
            env = last
        elif what == "age":
            clock.advance(2.5)
        elif what == "revoke":
            f.trust = StaticTrust([f.gcs.peer(revoked=True)])
            twin.fast._trust = twin.slow._trust = f.trust
        fast, slow = twin.both(env)
        assert fast == slow, (what, at, flip)
        last = env


def _resigned(f: Fleet, env: bytes, at: int, flip: int) -> bytes:
    """``env`` with byte ``at`` flipped and signed again by its sender (an insider's
    envelope: validly signed, its content wrong)."""
    b = bytearray(env[:-64])
    b[at] ^= flip
    digest = hashlib.sha256(bytes(b)).digest()
    return bytes(b) + f.gcs.signing.sign(SIG_LABEL + digest)


@pytest.mark.parametrize("suite", ["ed25519-stream", "ed25519"])
def test_the_senders_cached_header_makes_the_same_bytes(clock: FakeClock, suite: str) -> None:
    """A sender of an encrypting suite builds the header bytes that cannot change under
    one key once per (key expression, content type) and key; every envelope is byte for
    byte what the whole construction makes (a signed suite's key blocks included: those
    go the whole way), across a rotation and a change of recipients too."""
    seed = os.urandom(16)
    f = Fleet(clock, 2)
    rcpts = [u.decryption.public() for u in f.uavs]
    cached = Sender(f.gcs.signing, clock=clock, suite=suite, recipients=rcpts, rng=seeded(seed))
    whole = Sender(f.gcs.signing, clock=clock, suite=suite, recipients=rcpts, rng=seeded(seed))
    plain = 0
    for i in range(40):
        if i == 5:
            clock.advance(601)  # rotate_after_seconds: both rotate in seal()
        if i == 8:
            for s in (cached, whole):
                s.set_recipients(rcpts[:1])
        clock.advance(0.02)
        whole._fixed.clear()  # always the whole construction
        a = cached.seal(b"sp %d" % i, keyexpr=KE, content_type=CT)
        b = whole.seal(b"sp %d" % i, keyexpr=KE, content_type=CT)
        if a[7] == b[7] == 0:  # flags: no key block (whose HPKE wraps differ between the two)
            plain += 1
            assert a == b, i
        else:
            assert (a[7], len(a)) == (b[7], len(b)), i
    assert cached.key_id == whole.key_id == 3
    assert plain > 20


@pytest.mark.parametrize("n", [1, 3])
def test_seal_next_is_announce_seal_announce_in_one_call(clock: FakeClock, n: int) -> None:
    """A publisher calls ``seal_next`` and, only when it says ``None``, announce / seal /
    announce. Against a sender that always makes the three calls (same seed, same clock),
    every step gives the same DATA bytes and a KEY envelope at the same places: through
    the burst, the repeats, rotations by count and by time and a change of recipients."""
    seed = os.urandom(16)
    f = Fleet(clock, n)
    rcpts = [u.decryption.public() for u in f.uavs]

    def sender() -> Sender:
        return Sender(f.gcs.signing, clock=clock, suite=f.suite, recipients=rcpts,
                      rng=seeded(seed), rotate_after_messages=23)

    fused, three = sender(), sender()
    kw = {"keyexpr": KE, "content_type": CT}
    quiet = 0
    for i in range(240):
        if i == 100:
            clock.advance(601)  # rotate_after_seconds
        if i == 150:
            for s in (fused, three):
                s.set_recipients(rcpts[:1])
        clock.advance(0.017 if i % 11 else 0.19)
        payload = b"sp %d" % i
        env = fused.seal_next(payload, KE, CT)
        if env is None:
            got = (fused.announce(first=True, **kw) is not None,
                   fused.seal(payload, keyexpr=KE, content_type=CT),
                   fused.announce(first=False, **kw) is not None)
        else:
            quiet += 1
            got = (False, env, False)
        want = (three.announce(first=True, **kw) is not None,
                three.seal(payload, keyexpr=KE, content_type=CT),
                three.announce(first=False, **kw) is not None)
        assert got == want, i
        assert (fused.key_id, fused.seq) == (three.key_id, three.seq)
    assert 150 < quiet < 240  # most steps are quiet; the rest went the general way
    assert three.key_id > 5


def test_seal_next_declines_what_it_does_not_cover(clock: FakeClock) -> None:
    f = Fleet(clock, 1)
    s = Sender(f.gcs.signing, clock=clock, suite=f.suite, max_payload=64,
               recipients=[f.uavs[0].decryption.public()])
    assert s.seal_next(b"x", KE, CT) is None  # nothing sealed yet: no cached header
    assert s.announce(first=True, keyexpr=KE, content_type=CT) is not None
    s.seal(b"x", keyexpr=KE, content_type=CT)
    assert s.seal_next(b"x", KE, CT) is None  # the burst is not complete
    assert s.seal_next(b"x", KE, CT, False) is not None  # seal()'s own use: no KEY asked
    for _ in range(3):
        s.announce(first=False, keyexpr=KE, content_type=CT)
    seq = s.seq
    assert s.seal_next(b"x", KE, CT) is not None
    assert s.seal_next(bytearray(b"x"), KE, CT) is None
    assert s.seal_next(b"x", OTHER_KE, CT) is None
    assert s.seal_next(b"x" * 65, KE, CT) is None  # over max_payload: seal() refuses it
    assert s.seq == seq + 1  # only the one that returned an envelope moved on
    signed = Sender(f.gcs.signing, clock=clock, suite="ed25519",
                    recipients=[f.uavs[0].decryption.public()])
    signed.seal(b"x", keyexpr=KE, content_type=CT)
    assert signed.seal_next(b"x", KE, CT) is None


def test_open_next_is_the_fast_path_or_none(clock: FakeClock) -> None:
    """``open_next`` opens only the next envelope of a stream this receiver accepted under
    the same route arguments; anything else is ``None`` with nothing changed, for
    :meth:`Receiver.open` to judge."""
    f = Fleet(clock, 1)
    rcv = f.receivers[0]
    rcv.open(f.key(), keyexpr=KE)
    first = f.seal(b"first")
    assert rcv.open_next(first, KE, CT) is None  # nothing established yet
    assert rcv.open(first, keyexpr=KE, content_type=CT).payload == b"first"
    env = f.seal(b"second")
    for other in ((bytearray(env), KE, CT, None), (env, OTHER_KE, CT, None),
                  (env, KE, None, None), (env, KE, CT, [f.suite]), (env, KE, CT, None, 1024)):
        assert rcv.open_next(*other) is None
    opened = rcv.open_next(env, KE, CT)
    assert opened is not None
    assert (opened.payload, opened.seq) == (b"second", 3)
    with pytest.raises(Rejected) as exc:
        rcv.open_next(env, KE, CT)
    assert exc.value.reason is Reason.REPLAYED
    b = bytearray(f.seal(b"third"))
    b[-1] ^= 1
    assert rcv.open_next(bytes(b), KE, CT) is None  # the tag: the procedure names it
    assert reason(rcv, bytes(b)) is Reason.DECRYPT_FAILED


@pytest.mark.parametrize("suite", ["ed25519-stream", "ed25519"])
def test_fast_path_lengths_agree_with_the_procedure(clock: FakeClock, suite: str) -> None:
    """Envelopes one byte short or long, cut inside the body length, and body lengths one
    off either way (signed again by the sender, so only the structure is wrong): the fast
    path's verdict is the procedure's, every one."""
    twin = _Twin(clock, suite)
    f = twin.fleet
    for _ in range(4):
        clock.advance(0.01)
        twin.both(f.seal(b"warm"))
    assert twin.fast._fast
    for change in ("short", "long", "len+1", "len-1", "len+64", "cut0", "cut1", "cut3"):
        clock.advance(0.01)
        env = f.seal(b"payload")
        if change.startswith("cut"):  # ends inside the body length: nothing to read there
            env = env[: parse(env, {f.suite.id: f.suite}).aad_end - 4 + int(change[3:])]
        elif change == "short":
            env = env[:-1]
        elif change == "long":
            env += b"\x00"
        else:
            at = parse(env, {f.suite.id: f.suite}).aad_end - 4
            n = int.from_bytes(env[at : at + 4], "big") + int(change[3:])
            body = env[:at] + n.to_bytes(4, "big") + env[at + 4 :]
            env = _resigned(f, body, 0, 0) if not f.suite.stream else body
        fast, slow = twin.both(env)
        assert fast == slow, change
        assert not isinstance(fast, bytes), change
        assert twin.both(f.seal(b"next")) == (b"next", b"next")  # the stream goes on
