"""Envelope v1 round trips and every MUST-reject rule of docs/envelope-v1.md §9."""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Callable

import pytest
from cryptography.hazmat.primitives.ciphers.aead import AESGCM

from skyseal.crypto import (
    DecryptionKey,
    EnvelopeValueError,
    Family,
    Peer,
    Reason,
    Receiver,
    Rejected,
    Sender,
    SigningKey,
    StaticTrust,
    allow_all,
    suite_by_name,
)
from skyseal.crypto._codec import (
    FIXED_LEN,
    FLAG_KEYBLOCK,
    KIND_DATA,
    SIG_LABEL,
    nonce_for,
    pack_header,
)
from skyseal.crypto._stream import COMMIT_LEN, _wrap_info, key_commitment
from tests.conftest import FakeClock, Node, Pair, make_node, make_pair

KE = "fleet/uav1/cmd/setpoint"
CT = "ros2:px4_msgs/msg/TrajectorySetpoint"


def reason_of(pair: Pair, data: bytes, *, keyexpr: str = KE, **kw: object) -> Reason:
    with pytest.raises(Rejected) as info:
        pair.receiver.open(data, keyexpr=keyexpr, **kw)  # type: ignore[arg-type]  # test-only keyword pass-through
    return info.value.reason


def test_round_trip_each_suite(clock: FakeClock, family: Family) -> None:
    for signed in (False, True):
        p = make_pair(clock, family, signed=signed)
        env = p.sender.seal(b"hello drone", keyexpr=KE, content_type=CT)
        opened = p.receiver.open(env, keyexpr=KE, content_type=CT)
        assert opened.payload == b"hello drone"
        assert opened.sender.name == "gcs1"
        assert (opened.seq, opened.epoch) == (1, p.sender.epoch)
        assert opened.timestamp_us == clock.now
        assert opened.content_type == CT
        assert opened.suite.encrypted is not signed
        if not signed:
            assert b"hello drone" not in env


def test_bytearray_and_memoryview_inputs(pair: Pair) -> None:
    env = pair.sender.seal(bytearray(b"abc"), keyexpr=KE)
    assert pair.receiver.open(memoryview(env), keyexpr=KE).payload == b"abc"
    env = pair.sender.seal(memoryview(b"xyz"), keyexpr=KE)
    assert pair.receiver.open(bytearray(env), keyexpr=KE).payload == b"xyz"


def _counter_rng() -> Callable[[int], bytes]:
    state = [0]

    def rng(n: int) -> bytes:
        state[0] += 1
        return hashlib.sha256(b"rng%d" % state[0]).digest()[:n].ljust(n, b"\x01")
    return rng


@pytest.mark.parametrize("signed", [False, True], ids=["encrypted", "signed-only"])
def test_seal_into_builds_the_same_envelope_in_a_reused_buffer(
        clock: FakeClock, family: Family, signed: bool) -> None:
    p = make_pair(clock, family, signed=signed)
    suite = p.sender.suite
    recipients = p.sender.recipients
    a = Sender(p.gcs.signing, clock=clock, suite=suite, recipients=recipients,
               rng=_counter_rng())
    b = Sender(p.gcs.signing, clock=clock, suite=suite, recipients=recipients,
               rng=_counter_rng())
    out = bytearray(b"left over from before" * 10_000)  # longer than any envelope below
    payloads = [b"x" * 70_000, b"", bytes(range(256)) * 300, b"y" * 70_000]
    for payload in payloads:
        clock.now += 1_000
        env = a.seal(payload, keyexpr=KE, content_type=CT)
        got = b.seal_into(out, bytearray(payload), keyexpr=KE, content_type=CT)
        assert got is out
        assert len(out) == len(env)
        assert p.receiver.open(out, keyexpr=KE, content_type=CT).payload == payload
        if signed:  # HPKE wraps and ML-DSA signatures are randomized; nothing else is
            body_end = len(env) - suite.sig_len
            assert out[:body_end] == env[:body_end]
            if family is not Family.PQ:
                assert bytes(out) == env
    with pytest.raises(EnvelopeValueError):
        b.seal_into(b"not a bytearray", b"x", keyexpr=KE)  # type: ignore[arg-type]  # a wrong type on purpose
    seq = b.seq
    with memoryview(out), pytest.raises(EnvelopeValueError):
        b.seal_into(out, b"x", keyexpr=KE)  # a live view: refused before the stream moves on
    assert b.seq == seq


def test_empty_payload(pair: Pair) -> None:
    env = pair.sender.seal(b"", keyexpr=KE)
    assert pair.receiver.open(env, keyexpr=KE).payload == b""


@pytest.mark.parametrize("bad", [object(), "text", 3, None])
def test_wrong_types_are_caller_errors(pair: Pair, bad: object) -> None:
    with pytest.raises(EnvelopeValueError):
        pair.sender.seal(bad, keyexpr=KE)  # type: ignore[arg-type]  # a wrong type on purpose
    with pytest.raises(EnvelopeValueError):
        pair.receiver.open(bad, keyexpr=KE)  # type: ignore[arg-type]  # a wrong type on purpose


@pytest.mark.parametrize("keyexpr", ["", "fleet/*/cmd", "fleet/**", "a$b", "x" * 1025])
def test_sender_refuses_bad_keyexpr(pair: Pair, keyexpr: str) -> None:
    with pytest.raises(EnvelopeValueError):
        pair.sender.seal(b"x", keyexpr=keyexpr)


def test_sender_refuses_bad_content_type_and_size(clock: FakeClock) -> None:
    p = make_pair(clock)
    with pytest.raises(EnvelopeValueError):
        p.sender.seal(b"x", keyexpr=KE, content_type="caf\u00e9")
    with pytest.raises(EnvelopeValueError):
        p.sender.seal(b"x", keyexpr=KE, content_type="a\nb")
    small = Sender(p.gcs.signing, clock=clock, recipients=[p.uav.decryption.public()],
                   max_payload=10)
    with pytest.raises(EnvelopeValueError):
        small.seal(b"x" * 11, keyexpr=KE)


def test_sender_argument_checks(clock: FakeClock) -> None:
    ed, p256 = make_node("a", "gcs"), make_node("b", "uav", Family.P256)
    with pytest.raises(EnvelopeValueError, match="cannot sign"):
        Sender(ed.signing, clock=clock, suite="p256", recipients=[p256.decryption.public()])
    with pytest.raises(EnvelopeValueError, match="cannot receive"):
        Sender(ed.signing, clock=clock, recipients=[p256.decryption.public()])
    with pytest.raises(EnvelopeValueError, match="at least one"):
        Sender(ed.signing, clock=clock)
    with pytest.raises(EnvelopeValueError, match="no recipients"):
        Sender(ed.signing, clock=clock, suite="ed25519-signed",
               recipients=[ed.decryption.public()])
    with pytest.raises(EnvelopeValueError, match="unknown suite"):
        Sender(ed.signing, clock=clock, suite="rsa")


# --- structural rejections -------------------------------------------------


def test_malformed_inputs(pair: Pair) -> None:
    env = pair.sender.seal(b"payload", keyexpr=KE)
    assert reason_of(pair, b"") is Reason.MALFORMED
    assert reason_of(pair, env[:FIXED_LEN - 1]) is Reason.MALFORMED
    assert reason_of(pair, env[:-1]) is Reason.MALFORMED
    assert reason_of(pair, env + b"\x00") is Reason.MALFORMED
    assert reason_of(pair, b"XXXX" + env[4:]) is Reason.MALFORMED


def test_unknown_version_rejected_first(pair: Pair) -> None:
    env = pair.sender.seal(b"p", keyexpr=KE)
    bad = env[:4] + b"\x02" + b"\xff" + env[6:]  # unknown suite too: version wins
    assert reason_of(pair, bad) is Reason.UNSUPPORTED_VERSION


def _patch(env: bytes, offset: int, value: bytes) -> bytes:
    return env[:offset] + value + env[offset + len(value):]


@pytest.mark.parametrize(
    ("offset", "value"),
    [
        (6, b"\x03"),  # unknown kind
        (7, b"\x02"),  # reserved flag bit
        (68, b"\x00\x01"),  # reserved bytes
        (32, struct.pack(">Q", 0)),  # seq 0
        (52, bytes(12)),  # nonce not key_id || seq
        (64, b"\x00\x00"),  # keyexpr length 0
        (67, b"\x00"),  # encrypting suite without recipients
        (67, b"\x41"),  # more than 64 recipients
    ],
)
def test_structural_rules(pair: Pair, offset: int, value: bytes) -> None:
    env = pair.sender.seal(b"p", keyexpr=KE)
    assert reason_of(pair, _patch(env, offset, value)) is Reason.MALFORMED


def test_recipients_must_ascend(clock: FakeClock) -> None:
    gcs, a, b = make_node("g", "gcs"), make_node("a", "uav"), make_node("b", "uav")
    sender = Sender(gcs.signing, clock=clock,
                    recipients=[a.decryption.public(), b.decryption.public()])
    env = sender.seal(b"p", keyexpr=KE, include_key=False)
    start = FIXED_LEN + len(KE)
    ids = env[start:start + 16]
    swapped = env[:start] + ids[8:] + ids[:8] + env[start + 16:]
    rcv = Receiver(trust=StaticTrust([gcs.peer()]), authorize=allow_all, clock=clock,
                   decryption_key=a.decryption)
    with pytest.raises(Rejected) as info:
        rcv.open(swapped, keyexpr=KE)
    assert info.value.reason is Reason.MALFORMED


def test_too_large(clock: FakeClock) -> None:
    p = make_pair(clock, max_payload=1000)
    big = Sender(p.gcs.signing, clock=clock, recipients=[p.uav.decryption.public()])
    env = big.seal(b"x" * 200_000, keyexpr=KE)
    assert reason_of(p, env) is Reason.TOO_LARGE


def test_too_large_exact_limit(clock: FakeClock) -> None:
    p = make_pair(clock, max_payload=1000)
    env = p.sender.seal(b"x" * 1000, keyexpr=KE)
    assert p.receiver.open(env, keyexpr=KE).payload == b"x" * 1000
    env = p.sender.seal(b"x" * 1001, keyexpr=KE)
    assert reason_of(p, env) is Reason.TOO_LARGE


# --- policy and identity rejections ----------------------------------------


def test_suite_not_accepted_is_no_downgrade(clock: FakeClock) -> None:
    p = make_pair(clock)
    signed = Sender(p.gcs.signing, clock=clock, suite="ed25519-signed")
    env = signed.seal(b"arm", keyexpr=KE)
    assert reason_of(p, env) is Reason.UNSUPPORTED_SUITE
    # a route may narrow further
    env = p.sender.seal(b"arm", keyexpr=KE)
    assert reason_of(p, env, suites=["ed25519-signed"]) is Reason.UNSUPPORTED_SUITE


def test_key_expression_swap(pair: Pair) -> None:
    env = pair.sender.seal(b"land", keyexpr="fleet/uav1/cmd/land")
    assert reason_of(pair, env, keyexpr="fleet/uav1/cmd/arm") is Reason.WRONG_KEYEXPR


def test_content_type_bound(pair: Pair) -> None:
    env = pair.sender.seal(b"x", keyexpr=KE, content_type="ros2:px4_msgs/msg/VehicleCommand")
    assert reason_of(pair, env, content_type=CT) is Reason.WRONG_CONTENT_TYPE


def test_unknown_sender(clock: FakeClock, pair: Pair) -> None:
    outsider = make_node("evil", "gcs")
    sender = Sender(outsider.signing, clock=clock, recipients=[pair.uav.decryption.public()])
    assert reason_of(pair, sender.seal(b"x", keyexpr=KE)) is Reason.UNKNOWN_SENDER


def test_revoked_sender(pair: Pair) -> None:
    env = pair.sender.seal(b"x", keyexpr=KE)
    pair.trust.add(pair.gcs.peer(revoked=True))
    assert reason_of(pair, env) is Reason.REVOKED


def test_expired_and_not_yet_valid(clock: FakeClock, pair: Pair) -> None:
    env = pair.sender.seal(b"x", keyexpr=KE)
    pair.trust.add(pair.gcs.peer(not_after_us=clock.now - 1))
    assert reason_of(pair, env) is Reason.EXPIRED
    pair.trust.add(pair.gcs.peer(not_before_us=clock.now + 1))
    assert reason_of(pair, env) is Reason.EXPIRED


def test_wrong_recipient_costs_no_unwrap(clock: FakeClock, pair: Pair) -> None:
    other = make_node("uav2", "uav")
    sender = Sender(pair.gcs.signing, clock=clock, recipients=[other.decryption.public()])
    assert reason_of(pair, sender.seal(b"x", keyexpr=KE)) is Reason.WRONG_RECIPIENT
    assert pair.receiver.unwraps == 0


def test_not_authorized_checked_before_signature(clock: FakeClock) -> None:
    def only_telemetry(peer: Peer, keyexpr: str) -> bool:
        return keyexpr.startswith("fleet/uav1/telemetry/")

    p = make_pair(clock, authorize=only_telemetry)
    env = p.sender.seal(b"x", keyexpr=KE)
    assert reason_of(p, env) is Reason.NOT_AUTHORIZED
    forged = env[:-1] + bytes([env[-1] ^ 0xFF])
    assert reason_of(p, forged) is Reason.NOT_AUTHORIZED
    tel = p.sender.seal(b"x", keyexpr="fleet/uav1/telemetry/odom", include_key=True)
    assert p.receiver.open(tel, keyexpr="fleet/uav1/telemetry/odom").payload == b"x"


def test_different_family_for_known_sender(clock: FakeClock) -> None:
    """A trust store that maps a sender id to a peer of another family is not trusted blindly."""
    ed = make_node("g", "gcs")
    p256 = make_node("g", "gcs", Family.P256)
    confused = StaticTrust()
    confused._by_id[p256.signing.public().sender_id] = ed.peer()  # deliberately wrong entry
    me = DecryptionKey.generate(Family.P256)
    sender = Sender(p256.signing, clock=clock, suite="p256", recipients=[me.public()])
    rcv = Receiver(trust=confused, authorize=allow_all, clock=clock, decryption_key=me,
                   suites=["p256"])
    with pytest.raises(Rejected) as info:
        rcv.open(sender.seal(b"x", keyexpr=KE), keyexpr=KE)
    assert info.value.reason is Reason.UNSUPPORTED_SUITE


# --- signatures, keys, decryption -------------------------------------------


def test_signature_cannot_move_to_other_ciphertext(clock: FakeClock, pair: Pair) -> None:
    """The earlier scheme's flaw: here the signature covers the ciphertext."""
    env1 = pair.sender.seal(b"goto 1", keyexpr=KE, include_key=True)
    env2 = pair.sender.seal(b"goto 2", keyexpr=KE, include_key=True)
    sig_len = pair.sender.suite.sig_len
    spliced = env2[:-sig_len] + env1[-sig_len:]
    assert reason_of(pair, spliced) is Reason.BAD_SIGNATURE
    assert pair.receiver.open(env2, keyexpr=KE).payload == b"goto 2"


def test_every_signed_byte_is_covered(clock: FakeClock, pair: Pair) -> None:
    env = pair.sender.seal(b"body!", keyexpr=KE, include_key=True)
    # bytes whose change leaves a structurally valid, fresh, addressed envelope
    # must fail the signature; others fail earlier with their own reason
    reasons = set()
    for i in range(len(env)):
        bad = env[:i] + bytes([env[i] ^ 0x01]) + env[i + 1:]
        with pytest.raises(Rejected) as info:
            pair.receiver.open(bad, keyexpr=KE)
        reasons.add(info.value.reason)
    assert Reason.BAD_SIGNATURE in reasons
    assert pair.receiver.open(env, keyexpr=KE).payload == b"body!"


def lose_key_burst(pair: Pair) -> None:
    """Seal (and "lose") the envelopes that carry the key block after a rotation."""
    for _ in range(3):  # key_burst: the first three carry the key block
        assert pair.sender.seal(b"lost", keyexpr=KE)[7] & 1  # KEYBLOCK flag


def test_late_joiner_recovers_from_repeated_key_block(clock: FakeClock, pair: Pair) -> None:
    lose_key_burst(pair)
    clock.advance(0.01)
    env = pair.sender.seal(b"2", keyexpr=KE)
    assert reason_of(pair, env) is Reason.UNKNOWN_KEY
    clock.advance(0.25)
    env = pair.sender.seal(b"3", keyexpr=KE)  # repeat interval passed: key block again
    assert pair.receiver.open(env, keyexpr=KE).payload == b"3"
    clock.advance(0.01)
    assert pair.receiver.open(pair.sender.seal(b"4", keyexpr=KE), keyexpr=KE).payload == b"4"
    assert pair.receiver.unwraps == 1


def test_key_envelope_recovers_at_once(clock: FakeClock, pair: Pair) -> None:
    lose_key_burst(pair)
    env = pair.sender.seal(b"x", keyexpr=KE)
    assert reason_of(pair, env) is Reason.UNKNOWN_KEY
    key_env = pair.sender.key_envelope(keyexpr=KE)
    opened = pair.receiver.open(key_env, keyexpr=KE)
    assert opened.is_key
    assert opened.payload == b""
    assert pair.receiver.open(pair.sender.seal(b"y", keyexpr=KE), keyexpr=KE).payload == b"y"


def test_one_unwrap_per_rotation(clock: FakeClock) -> None:
    p = make_pair(clock)
    s = Sender(p.gcs.signing, clock=clock, recipients=[p.uav.decryption.public()],
               rotate_after_messages=10, key_repeat_seconds=0.001)
    for i in range(35):
        clock.advance(0.002)  # every envelope carries the key block
        assert p.receiver.open(s.seal(b"%d" % i, keyexpr=KE), keyexpr=KE).payload == b"%d" % i
    assert s.key_id == 4
    assert p.receiver.unwraps == 4


def test_rotation_by_time(clock: FakeClock, pair: Pair) -> None:
    s = Sender(pair.gcs.signing, clock=clock, recipients=[pair.uav.decryption.public()],
               rotate_after_seconds=1.0)
    pair.receiver.open(s.seal(b"a", keyexpr=KE), keyexpr=KE)
    clock.advance(1.0)
    pair.receiver.open(s.seal(b"b", keyexpr=KE), keyexpr=KE)
    assert s.key_id == 2
    assert pair.receiver.unwraps == 2


def test_recipient_change_rotates(clock: FakeClock, pair: Pair) -> None:
    other = make_node("uav2", "uav")
    pair.receiver.open(pair.sender.seal(b"a", keyexpr=KE), keyexpr=KE)
    pair.sender.set_recipients([pair.uav.decryption.public(), other.decryption.public()])
    assert pair.sender.key_id == 2
    rcv2 = Receiver(trust=pair.trust, authorize=allow_all, clock=clock,
                    decryption_key=other.decryption, started_at_us=clock())
    env = pair.sender.seal(b"both", keyexpr=KE)
    assert pair.receiver.open(env, keyexpr=KE).payload == b"both"
    assert rcv2.open(env, keyexpr=KE).payload == b"both"


def test_malicious_sender_bad_wrap_is_decrypt_failed(clock: FakeClock, pair: Pair) -> None:
    """A validly signed envelope whose key block is not for us: DECRYPT_FAILED."""
    env = bytearray(pair.sender.seal(b"x", keyexpr=KE))
    kb = FIXED_LEN + len(KE) + 8
    env[kb + 40] ^= 0xFF  # damage the wrapped key ...
    sig_len = pair.sender.suite.sig_len
    import hashlib  # noqa: PLC0415 - imported where the test needs it

    from skyseal.crypto._codec import SIG_LABEL  # noqa: PLC0415 - imported where the test needs it

    digest = hashlib.sha256(bytes(env[:-sig_len])).digest()
    env[-sig_len:] = pair.gcs.signing.sign(SIG_LABEL + digest)  # ... and re-sign it
    assert reason_of(pair, bytes(env)) is Reason.DECRYPT_FAILED


def test_malicious_sender_bad_ciphertext_is_decrypt_failed(clock: FakeClock, pair: Pair) -> None:
    import hashlib  # noqa: PLC0415 - imported where the test needs it

    from skyseal.crypto._codec import SIG_LABEL  # noqa: PLC0415 - imported where the test needs it

    pair.receiver.open(pair.sender.seal(b"warm up the key", keyexpr=KE), keyexpr=KE)
    env = bytearray(pair.sender.seal(b"xxxx", keyexpr=KE))
    sig_len = pair.sender.suite.sig_len
    env[-sig_len - 1] ^= 0x01  # last tag byte
    digest = hashlib.sha256(bytes(env[:-sig_len])).digest()
    env[-sig_len:] = pair.gcs.signing.sign(SIG_LABEL + digest)
    assert reason_of(pair, bytes(env)) is Reason.DECRYPT_FAILED


def test_rejected_carries_only_the_reason(pair: Pair) -> None:
    env = pair.sender.seal(b"SECRET-PAYLOAD", keyexpr=KE)
    with pytest.raises(Rejected) as info:
        pair.receiver.open(env, keyexpr="fleet/uav9/cmd")
    text = str(info.value) + repr(info.value)
    assert "SECRET" not in text
    assert text.count("wrong_keyexpr") >= 1
    assert info.value.__cause__ is None


def test_family_mismatch_receiver_config(clock: FakeClock) -> None:
    with pytest.raises(EnvelopeValueError):
        Receiver(trust=StaticTrust(), authorize=allow_all, clock=clock,
                 decryption_key=DecryptionKey.generate(Family.P256))
    with pytest.raises(EnvelopeValueError):
        Receiver(trust=StaticTrust(), authorize=allow_all, clock=clock)
    signed_only = Receiver(trust=StaticTrust(), authorize=allow_all, clock=clock,
                           suites=["pq-signed"])
    assert signed_only.unwraps == 0


@pytest.mark.parametrize("bound", ["fleet/uav*/cmd/setpoint", "fleet/uav1/cmd/set#oint",
                                   "fleet/uav1/cmd/setp\x00int", "fleet/uav1/cmd/setp\x7fint",
                                   "fleet/uav1/cmd//etpoint", "/leet/uav1/cmd/setpoint",
                                   "fleet/uav1/cmd/setpoin/"])
def test_a_signed_key_expression_that_is_not_concrete_is_malformed_even_on_its_own_key(
        pair: Pair, bound: str) -> None:
    """An insider signs an envelope bound to a wildcard (or control-character) key and
    puts it on that very key (Zenoh delivers a put on fleet/*/cmd/... to every matching
    subscriber with that key): envelope-v1 §2 says MALFORMED, whatever the arrival key."""
    import hashlib  # noqa: PLC0415 - imported where the test needs it

    from skyseal.crypto._codec import SIG_LABEL  # noqa: PLC0415 - imported where the test needs it

    assert len(bound.encode()) == len(KE)
    env = bytearray(pair.sender.seal(b"land", keyexpr=KE))
    env[FIXED_LEN:FIXED_LEN + len(KE)] = bound.encode()
    sig_len = pair.sender.suite.sig_len
    digest = hashlib.sha256(bytes(env[:-sig_len])).digest()
    env[-sig_len:] = pair.gcs.signing.sign(SIG_LABEL + digest)  # the insider's own signature
    assert reason_of(pair, bytes(env), keyexpr=bound) is Reason.MALFORMED
    assert pair.receiver.precheck(bytes(env), keyexpr=bound) is Reason.MALFORMED


def test_p256_signatures_are_low_s_and_the_twin_is_refused() -> None:
    """ECDSA's (r, n - s) verifies in plain ECDSA: a second valid encoding of every
    p256 signature. skyseal signs low-S and refuses the high twin (envelope-v1 §3)."""
    n = 0xFFFFFFFF00000000FFFFFFFFFFFFFFFFBCE6FAADA7179E84F3B9CAC2FC632551
    key = SigningKey.generate(Family.P256)
    for i in range(64):  # half of plain ECDSA's signatures would be high-S
        data = b"message %d" % i
        sig = key.sign(data)
        s = int.from_bytes(sig[32:], "big")
        assert 0 < s <= n // 2
        assert key.public().verify(sig, data)
        twin = sig[:32] + (n - s).to_bytes(32, "big")
        assert not key.public().verify(twin, data)
    assert not key.public().verify(bytes(32) + sig[32:], b"message 63")  # r = 0


# --- key commitment (spec §5) -----------------------------------------------------------


def _two_keys_envelope(clock: FakeClock, *, commit_to: int, encrypt_with: int) -> tuple[
        bytes, list[Node], Node]:
    """What a malicious sender (a member, signing validly) can build: one envelope whose
    key block wraps a *different* content key for each of two recipients. The body is
    encrypted under key ``encrypt_with`` and commits to key ``commit_to``."""
    gcs = make_node("gcs1", "gcs")
    rcpts = sorted((make_node("uav1", "uav"), make_node("uav2", "uav")),
                   key=lambda n: n.decryption.public().rcpt_id)
    keys = [bytes([1]) * 32, bytes([2]) * 32]
    suite, sid, epoch, key_id, seq = suite_by_name("ed25519"), gcs.signing.public().sender_id, \
        7, 1, 1
    wraps = b"".join(
        r.decryption.public().wrap(k, _wrap_info(suite, sid, epoch, key_id,
                                                 r.decryption.public().rcpt_id))
        for r, k in zip(rcpts, keys, strict=True))
    nonce = nonce_for(key_id, seq)
    payload = b"land"
    header = pack_header(
        suite=suite, kind=KIND_DATA, flags=FLAG_KEYBLOCK, sender_id=sid, epoch=epoch, seq=seq,
        timestamp=clock(), key_id=key_id, nonce=nonce, keyexpr=KE.encode(), ctype=b"",
        recipients=b"".join(r.decryption.public().rcpt_id for r in rcpts), rcpt_count=2,
        keyblock=wraps, body_len=COMMIT_LEN + len(payload) + 16)
    body = key_commitment(sid, epoch, key_id, keys[commit_to]) \
        + AESGCM(keys[encrypt_with]).encrypt(nonce, payload, header)
    env = header + body
    return env + gcs.signing.sign(SIG_LABEL + hashlib.sha256(env).digest()), rcpts, gcs


def _open_as(clock: FakeClock, env: bytes, me: Node, sender: Node) -> Reason | bytes:
    rcv = Receiver(trust=StaticTrust([sender.peer()]), authorize=allow_all, clock=clock,
                   decryption_key=me.decryption, started_at_us=clock())
    try:
        return rcv.open(env, keyexpr=KE).payload
    except Rejected as exc:
        return exc.reason


def test_one_envelope_never_opens_under_a_key_it_does_not_commit_to(clock: FakeClock) -> None:
    """AES-GCM alone does not commit to its key: a sender that wraps different content
    keys for two recipients could (with a crafted ciphertext) show each a different
    plaintext. The body's key commitment is signed with the envelope, so a recipient
    whose unwrapped key is not the committed one refuses it, even when GCM would open."""
    env, (first, second), gcs = _two_keys_envelope(clock, commit_to=0, encrypt_with=1)
    # the second recipient's key opens the ciphertext, but it is not the committed key
    assert _open_as(clock, env, second, gcs) is Reason.DECRYPT_FAILED
    assert _open_as(clock, env, first, gcs) is Reason.DECRYPT_FAILED  # GCM fails for it
    honest, (a, b), g = _two_keys_envelope(clock, commit_to=0, encrypt_with=0)
    assert _open_as(clock, honest, a, g) == b"land"
    assert _open_as(clock, honest, b, g) is Reason.DECRYPT_FAILED
