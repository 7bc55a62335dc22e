"""Bounded cost per input (docs/envelope-v1.md §6 cost rule, §7, §8 totality).

``Receiver.open`` is total: any bytes end as ``Opened`` or ``Rejected``, never
another exception, with O(1) replay work whatever the sequence numbers, and
the whole envelope is judged on its length against the route's cap before
anything is parsed or hashed. Memory bounds are asserted with tracemalloc;
nothing here asserts a wall-clock time.
"""

from __future__ import annotations

import hashlib
import tracemalloc
from collections.abc import Callable
from types import SimpleNamespace
from typing import Final

import pytest
from cryptography.hazmat.primitives.ciphers.aead import AESGCM
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import skyseal.crypto._stream as stream_mod
from skyseal.crypto import (
    SUITES,
    EnvelopeValueError,
    Peer,
    Reason,
    Receiver,
    Rejected,
    Sender,
    StaticTrust,
    Suite,
    allow_all,
    suite_by_name,
)
from skyseal.crypto._codec import (
    FLAG_KEYBLOCK,
    KIND_DATA,
    SIG_LABEL,
    ZERO_NONCE,
    nonce_for,
    pack_header,
)
from skyseal.crypto._replay import ReplayGuard
from skyseal.crypto._stream import (
    COMMIT_LEN,
    MAX_PAYLOAD_LIMIT,
    _wrap_info,
    envelope_overhead,
    key_commitment,
)
from tests.conftest import T0, FakeClock, Node, make_node, make_pair

KE: Final = "fleet/uav1/cmd/setpoint"
U32: Final = 2**32 - 1
U64: Final = 2**64 - 1
EXTREMES: Final = (0, 1, 2**31, 2**32, 2**63, U64)
CONTENT_KEY: Final = bytes(range(32))
FAST = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])

GCS = make_node("gcs1", "gcs")
UAV = make_node("uav1", "uav")
ED25519 = suite_by_name("ed25519")
ED25519_SIGNED = suite_by_name("ed25519-signed")


def craft(node: Node, suite: Suite, *, epoch: int, seq: int, timestamp: int, key_id: int = 1,
          payload: bytes = b"cmd", keyblock: bool = True) -> bytes:
    """A valid envelope with any header values, signed by ``node`` (a member that
    sets its own sequence numbers: what a compromised or buggy sender can send)."""
    sid = node.signing.public().sender_id
    if suite.encrypted:
        rcpt = UAV.decryption.public()
        wrapped = rcpt.wrap(CONTENT_KEY, _wrap_info(suite, sid, epoch, key_id, rcpt.rcpt_id))
        nonce = nonce_for(key_id, seq)
        header = pack_header(
            suite=suite, kind=KIND_DATA, flags=FLAG_KEYBLOCK if keyblock else 0, sender_id=sid,
            epoch=epoch, seq=seq, timestamp=timestamp, key_id=key_id, nonce=nonce,
            keyexpr=KE.encode(), ctype=b"", recipients=rcpt.rcpt_id, rcpt_count=1,
            keyblock=wrapped if keyblock else b"", body_len=COMMIT_LEN + len(payload) + 16,
        )
        body = key_commitment(sid, epoch, key_id, CONTENT_KEY) \
            + AESGCM(CONTENT_KEY).encrypt(nonce, payload, header)
    else:
        header = pack_header(
            suite=suite, kind=KIND_DATA, flags=0, sender_id=sid, epoch=epoch, seq=seq,
            timestamp=timestamp, key_id=0, nonce=ZERO_NONCE, keyexpr=KE.encode(), ctype=b"",
            recipients=b"", rcpt_count=0, keyblock=b"", body_len=len(payload),
        )
        body = payload
    env = header + body
    return env + node.signing.sign(SIG_LABEL + hashlib.sha256(env).digest())


def receiver(clock: Callable[[], int] = lambda: T0, *, started_at_us: int = T0,
             **kw: object) -> Receiver:
    trust = StaticTrust([GCS.peer(not_after_us=U64)])
    return Receiver(trust=trust, authorize=allow_all, clock=clock,
                    decryption_key=UAV.decryption, suites=[ED25519, ED25519_SIGNED],
                    started_at_us=started_at_us, **kw)  # type: ignore[arg-type]  # test-only keyword pass-through


def outcome(rcv: Receiver, env: bytes | bytearray | memoryview, **kw: object) -> Reason | None:
    """``None`` when it opened, else the reason; any other exception fails the test."""
    try:
        rcv.open(env, keyexpr=KE, **kw)  # type: ignore[arg-type]  # test-only keyword pass-through
    except Rejected as exc:
        return exc.reason
    return None


class WindowModel:
    """The §6 rule written as plainly as possible: a set of accepted numbers."""

    def __init__(self, window: int) -> None:
        self.window = window
        self.accepted: dict[int, set[int]] = {}
        self.highest: dict[int, int] = {}

    def is_replay(self, epoch: int, seq: int) -> bool:
        highest = self.highest.get(epoch, 0)
        return seq in self.accepted.get(epoch, set()) or seq <= highest - self.window

    def commit(self, epoch: int, seq: int) -> None:
        self.accepted.setdefault(epoch, set()).add(seq)
        self.highest[epoch] = max(self.highest.get(epoch, 0), seq)


def near(values: tuple[int, ...], lo: int, hi: int, spread: int) -> st.SearchStrategy[int]:
    """Values at and around the extremes, clipped to the field's range."""
    return st.builds(lambda v, d: min(max(v + d, lo), hi), st.sampled_from(values),
                     st.integers(-spread, spread))


# --- the replay window: O(1) whatever the jump (§6) --------------------------------


@FAST
@given(ops=st.lists(st.tuples(st.sampled_from(EXTREMES), near(EXTREMES, 1, U64, 20)),
                    max_size=40))
def test_window_matches_the_rule_and_stays_bounded_at_any_jump(
        ops: list[tuple[int, int]]) -> None:
    g, model, s = ReplayGuard(window=16), WindowModel(16), b"s" * 16
    for epoch, seq in ops:
        replay = g.is_replay(s, epoch, seq, 10)
        assert replay == model.is_replay(epoch, seq)
        if not replay:
            g.commit(s, epoch, seq, 10)
            model.commit(epoch, seq)
    for w in g._senders[s].epochs.values() if ops else ():
        assert w.bitmap.bit_length() <= 16  # memory bounded by the window, not the jump


def test_window_boundary_is_exact() -> None:
    """``highest - window`` is out, ``highest - window + 1`` in (spec §6)."""
    g, s = ReplayGuard(window=8), b"s" * 16
    g.commit(s, 1, 100, 1)
    assert g.is_replay(s, 1, 92, 1)  # 100 - 8
    assert not g.is_replay(s, 1, 93, 1)  # 100 - 8 + 1
    g.commit(s, 1, 93, 1)
    assert g.is_replay(s, 1, 93, 1)


def test_commit_below_the_window_stores_nothing() -> None:
    g, s = ReplayGuard(window=8), b"s" * 16
    g.commit(s, 1, U64, 1)
    g.commit(s, 1, 1, 1)  # a caller that skipped is_replay: no 2**64-bit bitmap
    assert g._senders[s].epochs[1].bitmap == 1


def test_jump_to_the_last_seq_costs_no_memory() -> None:
    """A jump of 2**64 - 2 through ``Receiver.open``, then normal sequence numbers."""
    rcv = receiver()
    seqs = [1, U64, U64 - 1, U64 - 1023, U64 - 1024, 2, U64, U64 - 2]
    envs = [craft(GCS, ED25519, epoch=7, seq=q, timestamp=T0) for q in seqs]
    tracemalloc.start()
    try:
        got = [outcome(rcv, e) for e in envs]
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    r = Reason.REPLAYED
    # U64 - 1023 is highest - window + 1 (in), U64 - 1024 is highest - window (out)
    assert got == [None, None, None, None, r, r, r, None]
    assert peak < 1024 * 1024, f"peak {peak} bytes"
    assert rcv.unwraps == 1


# --- Receiver.open is total --------------------------------------------------------


@FAST
@given(
    ops=st.lists(
        st.tuples(
            st.sampled_from(EXTREMES),  # epoch
            near(EXTREMES, 0, U64, 3),  # seq (0 is malformed)
            st.sampled_from((0, 1, 2**31, U32)),  # key_id: a 4-byte field (0 is malformed)
            st.booleans(),  # encrypted or signed-only
        ),
        min_size=1, max_size=6,
    )
)
def test_valid_envelopes_with_extreme_fields_reach_the_window(
        ops: list[tuple[int, int, int, bool]]) -> None:
    rcv, model = receiver(), WindowModel(1024)
    for epoch, seq, key_id, encrypted in ops:
        suite = ED25519 if encrypted else ED25519_SIGNED
        env = craft(GCS, suite, epoch=epoch, seq=seq, timestamp=T0,
                    key_id=key_id if encrypted else 0)
        got = outcome(rcv, env)
        if seq == 0 or (encrypted and key_id == 0):
            assert got is Reason.MALFORMED
        elif model.is_replay(epoch, seq):
            assert got is Reason.REPLAYED
        else:
            assert got is None
            model.commit(epoch, seq)


@FAST
@given(ts=near(EXTREMES, 0, U64, 2), encrypted=st.booleans())
def test_extreme_timestamps(ts: int, encrypted: bool) -> None:
    suite = ED25519 if encrypted else ED25519_SIGNED
    env = craft(GCS, suite, epoch=5, seq=U64, timestamp=ts, key_id=U32 if encrypted else 0)
    # a receiver whose clock reads that same instant: fresh, so it reaches the window
    at_ts = receiver(lambda: ts, started_at_us=ts)
    assert outcome(at_ts, env) is None
    assert outcome(at_ts, env) is Reason.REPLAYED
    # the usual clock: only a timestamp within max_age / max_skew of now opens
    assert outcome(receiver(), env) is Reason.STALE


@FAST
@given(junk=st.binary(max_size=2000), kind=st.sampled_from(("bytes", "bytearray", "view")),
       cap=st.one_of(st.none(), st.integers(0, 3000)))
def test_any_bytes_only_reject(junk: bytes, kind: str, cap: int | None) -> None:
    data: bytes | bytearray | memoryview = (
        junk if kind == "bytes" else bytearray(junk) if kind == "bytearray" else memoryview(junk))
    assert outcome(receiver(), data, max_payload=cap) is not None


FIELDS: Final = (  # (offset, size) of every integer of the fixed header
    (4, 1), (5, 1), (6, 1), (7, 1), (24, 8), (32, 8), (40, 8), (48, 4),
    (52, 4), (56, 8), (64, 2), (66, 1), (67, 1), (68, 2),
)


@FAST
@given(data=st.data(), encrypted=st.booleans(), sid=st.booleans())
def test_header_fields_at_extremes_only_reject(data: st.DataObject, encrypted: bool,
                                               sid: bool) -> None:
    """Header integers (and body_len) overwritten with extremes, not re-signed."""
    suite = ED25519 if encrypted else ED25519_SIGNED
    genuine = craft(GCS, suite, epoch=3, seq=9, timestamp=T0, key_id=1 if encrypted else 0)
    env = bytearray(genuine)
    body_len_at = len(env) - 64 - (3 + 16 if encrypted else 3) - 4
    fields = (*FIELDS, (body_len_at, 4))
    for _ in range(data.draw(st.integers(1, 3))):
        off, size = data.draw(st.sampled_from(fields))
        value = data.draw(near((0, 1, 2**31, 2**32, 2**63, U64), 0, 2 ** (8 * size) - 1, 2))
        env[off:off + size] = value.to_bytes(size, "big")
    if not sid:
        env[8:24] = bytes(16)  # unknown sender
    env += data.draw(st.binary(max_size=8))  # trailing bytes sometimes
    got = outcome(receiver(), bytes(env))
    assert got is None if env == genuine else got is not None  # a no-op overwrite still opens


# --- the route's cap: judged on the length alone (§7, §8 step 1) -------------------


def test_oversized_envelope_is_rejected_before_parse_or_hash(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A known sender id and a junk signature over 1 MiB: no SHA-256, no parse."""
    clock = FakeClock()
    p = make_pair(clock)
    big = Sender(p.gcs.signing, clock=clock, recipients=[p.uav.decryption.public()])
    env = big.seal(b"x" * (1 << 20), keyexpr=KE)
    forged = env[:-64] + bytes(64) + b"trailing junk: MALFORMED once parsed"

    def forbidden(*_a: object, **_k: object) -> object:
        raise AssertionError("the envelope was parsed or hashed")

    monkeypatch.setattr(stream_mod, "parse", forbidden)
    monkeypatch.setattr(stream_mod, "hashlib", SimpleNamespace(sha256=forbidden))
    for e in (env, forged):
        with pytest.raises(Rejected) as info:
            p.receiver.open(e, keyexpr=KE, max_payload=64 * 1024)
        assert info.value.reason is Reason.TOO_LARGE


@pytest.mark.parametrize("suites", [["ed25519"], ["ed25519-signed"], ["pq", "pq-signed"],
                                    ["p256", "p256-signed"]])
def test_whole_envelope_limit_is_exact(suites: list[str]) -> None:
    """``max_payload + O`` bytes are parsed (here: malformed); one more is TOO_LARGE."""
    accepted = [suite_by_name(s) for s in suites]
    overhead = max(envelope_overhead(s) for s in accepted)
    fam = accepted[0].family
    node = make_node("u", "uav", fam)
    rcv = Receiver(trust=StaticTrust(), authorize=allow_all, clock=lambda: T0,
                   decryption_key=node.decryption, suites=accepted, max_payload=4096)
    for cap, route_cap in ((4096, None), (100, 100), (4096, 5000)):  # 5000 does not widen
        limit = cap + overhead
        at = b"SKSL\x01" + bytes([accepted[0].id]) + bytes(limit - 6)  # kind 0: malformed
        assert outcome(rcv, at, max_payload=route_cap) is Reason.MALFORMED
        assert outcome(rcv, at + b"\x00", max_payload=route_cap) is Reason.TOO_LARGE


def test_overhead_covers_the_largest_envelope_a_sender_makes() -> None:
    """O is exact: a 64-recipient, key-block envelope with the longest key
    expression and content type is exactly ``payload + O``."""
    for suite in SUITES.values():
        node = make_node("g", "gcs", suite.family)
        rcpts = [] if not suite.encrypted else [
            make_node(f"r{i}", "uav", suite.family).decryption.public() for i in range(64)]
        s = Sender(node.signing, clock=lambda: T0, suite=suite, recipients=rcpts)
        if suite.stream:
            # the largest is the KEY envelope (no payload); DATA, with its 64 MACs, is smaller
            env = s.key_envelope(keyexpr="k" * 1024, content_type="c" * 255)
            assert len(env) == envelope_overhead(suite), suite.name
            env = s.seal(b"p" * 10, keyexpr="k" * 1024, content_type="c" * 255)
            assert len(env) == 10 + 70 + 1024 + 255 + 4 + 16 + 64 * (8 + 16), suite.name
            continue
        env = s.seal(b"p" * 10, keyexpr="k" * 1024, content_type="c" * 255,
                     include_key=suite.encrypted)
        assert len(env) == 10 + envelope_overhead(suite), suite.name


def test_route_cap_narrows_the_payload() -> None:
    clock = FakeClock()
    p = make_pair(clock)
    env = p.sender.seal(b"x" * 200, keyexpr=KE, include_key=True)
    assert outcome(p.receiver, env, max_payload=199) is Reason.TOO_LARGE
    assert outcome(p.receiver, env, max_payload=200) is None


@pytest.mark.parametrize("bad", [-1, MAX_PAYLOAD_LIMIT + 1, True, 1.5, "10", object()])
def test_caps_are_checked(bad: object) -> None:
    rcv = receiver()
    with pytest.raises(EnvelopeValueError):
        rcv.open(b"", keyexpr=KE, max_payload=bad)  # type: ignore[arg-type]  # the wrong type is the test
    with pytest.raises(EnvelopeValueError):
        receiver(max_payload=bad)
    with pytest.raises(EnvelopeValueError):
        Sender(GCS.signing, clock=lambda: T0, suite="ed25519-signed",
               max_payload=bad)  # type: ignore[arg-type]  # the wrong type is the test


def test_caller_arguments_that_cannot_match_are_caller_errors() -> None:
    rcv = receiver()
    env = craft(GCS, ED25519_SIGNED, epoch=1, seq=1, timestamp=T0, key_id=0)
    with pytest.raises(EnvelopeValueError):
        rcv.open(env, keyexpr=KE, content_type="caf\u00e9")
    with pytest.raises(EnvelopeValueError):
        rcv.open(env, keyexpr="fleet/\ud800")
    with pytest.raises(EnvelopeValueError):
        rcv.open(env, keyexpr=KE, content_type=object())  # type: ignore[arg-type]  # the wrong type is the test
    with pytest.raises(EnvelopeValueError):
        rcv.open(memoryview(env + env)[::2], keyexpr=KE)  # not contiguous
    assert rcv.open(memoryview(bytearray(env)), keyexpr=KE).seq == 1


def test_peer_validity_at_the_top_of_the_clock() -> None:
    """A peer valid to 2**64 - 1 µs and a clock reading it: nothing overflows."""
    peer = Peer(name="g", role="gcs", verify_key=GCS.signing.public(), not_after_us=U64)
    rcv = Receiver(trust=StaticTrust([peer]), authorize=allow_all, clock=lambda: U64,
                   suites=[ED25519_SIGNED], started_at_us=0)
    env = craft(GCS, ED25519_SIGNED, epoch=U64, seq=U64, timestamp=U64, key_id=0)
    assert rcv.open(env, keyexpr=KE).timestamp_us == U64
