"""``Receiver.check_ahead``: the signature checked before ``open``, outside a lock.

A node's worker checks a queued envelope's signature without holding the node's
lock (libsodium runs without the GIL meanwhile) and hands the result to
``open``. That must change no verdict: ``open`` runs every step in order, and a
check counts only for the very bytes and the very verify key it was made with,
by the receiver that made it.
"""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from skyseal.crypto import Opened, Peer, Reason, Receiver, Rejected, Sender, StaticTrust, _stream
from skyseal.crypto._keys import VerifyKey
from skyseal.crypto._stream import SignatureCheck
from tests.conftest import FakeClock, make_node

KE = "fleet/uav1/cmd/setpoint"


def _allow(peer: Peer, keyexpr: str) -> bool:
    return True


class Pair:
    """Two receivers of one node over one trust store and clock: one opens with
    checks made ahead, the other without."""

    def __init__(self, clock: FakeClock, suites: tuple[str, ...] = ("ed25519",)) -> None:
        self.clock = clock
        gcs, self.uav = make_node("gcs1", "gcs"), make_node("uav1", "uav")
        self.gcs_peer = gcs.peer()
        self.trust = StaticTrust([self.gcs_peer])
        self.ahead, self.plain = (
            Receiver(trust=self.trust, authorize=_allow, clock=clock,
                     decryption_key=self.uav.decryption, suites=suites,
                     started_at_us=clock())
            for _ in range(2))
        clock.now += 1_000
        self.sender = {s: Sender(gcs.signing, clock=clock, suite=s,
                                 recipients=[self.uav.decryption.public()])
                       for s in suites}


def _verdict(rx: Receiver, data: bytes, check: SignatureCheck | None = None) -> object:
    try:
        opened = rx.open(data, keyexpr=KE, signature=check)
    except Rejected as exc:
        return exc.reason
    assert isinstance(opened, Opened)
    return (opened.payload, opened.seq)


def _count_verifies(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    calls = [0]
    real = VerifyKey.verify

    def counting(self: VerifyKey, signature: bytes, data: bytes) -> bool:
        calls[0] += 1
        return real(self, signature, data)

    monkeypatch.setattr(VerifyKey, "verify", counting)
    return calls


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ops=st.lists(st.tuples(
    st.sampled_from(["ed25519", "ed25519-stream"]),
    st.sampled_from(["new", "new", "announce", "replay", "flip-sig", "flip-body",
                     "truncate"]),
    st.integers(0, 2**16), st.integers(0, 3_000_000)), min_size=1, max_size=30))
def test_opening_with_a_check_made_ahead_gives_the_same_verdicts(
        ops: list[tuple[str, str, int, int]]) -> None:
    p = Pair(FakeClock(), ("ed25519", "ed25519-stream"))
    sent: list[bytes] = []
    for suite, kind, n, dt in ops:
        p.clock.now += dt
        if kind == "replay" and sent:
            data = sent[n % len(sent)]
        elif kind == "announce":
            key = p.sender[suite].announce(keyexpr=KE, first=True)
            if key is None:  # a signed suite's key travels in its DATA envelopes
                continue
            data = key
            sent.append(data)
        else:
            env = bytearray(p.sender[suite].seal(b"%d" % n, keyexpr=KE))
            if kind == "flip-sig":
                env[-1 - n % 32] ^= 1
            elif kind == "flip-body":
                env[len(env) // 2] ^= 1 << (n % 8)
            elif kind == "truncate":
                del env[n % len(env):]
            data = bytes(env)
            sent.append(data)
        check = p.ahead.check_ahead(data)
        assert _verdict(p.ahead, data, check) == _verdict(p.plain, data)


def test_a_valid_check_spares_the_second_verification(
        clock: FakeClock, monkeypatch: pytest.MonkeyPatch) -> None:
    p = Pair(clock)
    data = p.sender["ed25519"].seal(b"sp", keyexpr=KE)
    calls = _count_verifies(monkeypatch)
    check = p.ahead.check_ahead(data)
    assert check is not None
    assert check.valid
    assert calls[0] == 1
    assert p.ahead.open(data, keyexpr=KE, signature=check).payload == b"sp"
    assert calls[0] == 1  # open used the check
    flipped = bytearray(p.sender["ed25519"].seal(b"sq", keyexpr=KE))
    flipped[-1] ^= 1
    forged = bytes(flipped)
    bad = p.ahead.check_ahead(forged)
    assert bad is not None
    assert not bad.valid
    assert calls[0] == 2
    with pytest.raises(Rejected) as info:
        p.ahead.open(forged, keyexpr=KE, signature=bad)
    assert info.value.reason is Reason.BAD_SIGNATURE
    assert calls[0] == 2  # a forgery costs one check, not two


def test_a_check_counts_only_for_its_bytes_its_key_and_its_receiver(
        clock: FakeClock, monkeypatch: pytest.MonkeyPatch) -> None:
    p = Pair(clock)
    good = p.sender["ed25519"].seal(b"ok", keyexpr=KE)
    forged = bytearray(p.sender["ed25519"].seal(b"no", keyexpr=KE))
    forged[-5] ^= 0x10
    check = p.ahead.check_ahead(good)
    assert check is not None
    assert check.valid
    calls = _count_verifies(monkeypatch)
    # the check of other bytes: open verifies these itself, and refuses them
    with pytest.raises(Rejected) as info:
        p.ahead.open(bytes(forged), keyexpr=KE, signature=check)
    assert info.value.reason is Reason.BAD_SIGNATURE
    assert calls[0] == 1
    # equal bytes but another object: checked again (identity, not equality)
    assert p.ahead.open(bytes(bytearray(good)), keyexpr=KE, signature=check).payload == b"ok"
    assert calls[0] == 2
    # made by another receiver: ignored
    again = p.sender["ed25519"].seal(b"2", keyexpr=KE)
    foreign = p.plain.check_ahead(again)
    assert foreign is not None
    assert foreign.valid
    calls[0] = 0
    p.ahead.open(again, keyexpr=KE, signature=foreign)
    assert calls[0] == 1


def test_a_check_made_with_a_key_the_sender_no_longer_has_is_ignored(
        clock: FakeClock) -> None:
    p = Pair(clock)
    data = p.sender["ed25519"].seal(b"x", keyexpr=KE)
    check = SignatureCheck(p.ahead, data, make_node("old", "gcs").peer().verify_key, True)
    forged = bytearray(data)
    forged[-1] ^= 1
    lie = SignatureCheck(p.ahead, bytes(forged), make_node("old", "gcs").peer().verify_key,
                         True)
    with pytest.raises(Rejected) as info:  # "valid" under another key proves nothing
        p.ahead.open(lie._data, keyexpr=KE, signature=lie)
    assert info.value.reason is Reason.BAD_SIGNATURE
    assert p.ahead.open(data, keyexpr=KE, signature=check).payload == b"x"


def test_nothing_to_check_ahead(clock: FakeClock, monkeypatch: pytest.MonkeyPatch) -> None:
    p = Pair(clock, ("ed25519", "ed25519-stream"))
    data = p.sender["ed25519"].seal(b"a", keyexpr=KE)
    stranger = Sender(make_node("x", "gcs").signing, clock=clock,
                      recipients=[p.uav.decryption.public()]).seal(b"s", keyexpr=KE)
    key = p.sender["ed25519-stream"].announce(keyexpr=KE, first=True)
    assert key is not None
    p.ahead.open(key, keyexpr=KE)
    stream_data = p.sender["ed25519-stream"].seal(b"d", keyexpr=KE)
    p.ahead.open(data, keyexpr=KE)
    calls = _count_verifies(monkeypatch)
    assert p.ahead.check_ahead(data) is None           # a replay by the window now
    assert p.ahead.check_ahead(stranger) is None       # an unknown sender
    assert p.ahead.check_ahead(b"SKSL\x01junk") is None
    assert p.ahead.check_ahead(bytearray(data)) is None  # type: ignore[arg-type]  # not bytes on purpose
    assert p.ahead.check_ahead(stream_data) is None     # stream DATA: no signature
    assert calls[0] == 0


def test_no_check_ahead_where_open_would_not_reach_the_signature(
        clock: FakeClock, monkeypatch: pytest.MonkeyPatch) -> None:
    """Over age or from the future (``open`` spends a signature on those only within
    its late budget), revoked, expired or not granted: nothing is checked ahead, so
    a flood of such envelopes costs the worker no public-key operation."""
    p = Pair(clock)
    sender = p.sender["ed25519"]
    old = sender.seal(b"old", keyexpr=KE)
    clock.now += 4_000_000
    ahead = sender.seal(b"ahead", keyexpr=KE)
    clock.now -= 1_000_000  # "old" 3 s old (max_age 2 s), "ahead" 1 s in the future
    calls = _count_verifies(monkeypatch)
    assert p.ahead.check_ahead(old) is None
    assert p.ahead.check_ahead(ahead) is None
    assert calls[0] == 0
    clock.now += 1_000_000
    fresh = sender.seal(b"fresh", keyexpr=KE)
    denied = Receiver(trust=p.trust, authorize=lambda peer, ke: False, clock=clock,
                      decryption_key=p.uav.decryption, suites=["ed25519"], started_at_us=0)
    assert denied.check_ahead(fresh) is None
    p.trust.add(Peer(name="gcs1", role="gcs", verify_key=p.gcs_peer.verify_key, revoked=True))
    assert p.ahead.check_ahead(fresh) is None
    p.trust.add(Peer(name="gcs1", role="gcs", verify_key=p.gcs_peer.verify_key,
                     not_after_us=clock.now - 1))
    assert p.ahead.check_ahead(fresh) is None
    assert calls[0] == 0
    p.trust.add(p.gcs_peer)
    assert p.ahead.check_ahead(fresh) is not None
    assert calls[0] == 1


def test_an_established_streams_next_envelope_is_checked_ahead_without_parsing(
        clock: FakeClock, monkeypatch: pytest.MonkeyPatch) -> None:
    """The next envelope of a stream ``open_next`` would open is recognised by its
    header: checked ahead without a parse, with the same gates before the signature."""
    p = Pair(clock)
    sender = p.sender["ed25519"]
    for i in range(5):  # past the key block's burst: the next ones carry none
        clock.now += 1_000
        data = sender.seal(b"%d" % i, keyexpr=KE)
        assert p.ahead.open(data, keyexpr=KE).payload == b"%d" % i
    assert p.ahead._fast
    parses = [0]
    real_parse = _stream.parse

    def counting_parse(*args: object, **kw: object) -> object:
        parses[0] += 1
        return real_parse(*args, **kw)  # type: ignore[arg-type]  # passed through

    monkeypatch.setattr(_stream, "parse", counting_parse)
    calls = _count_verifies(monkeypatch)
    clock.now += 1_000
    nxt = sender.seal(b"next", keyexpr=KE)
    check = p.ahead.check_ahead(nxt)
    assert check is not None
    assert check.valid
    assert (parses[0], calls[0]) == (0, 1)
    assert p.ahead.open(nxt, keyexpr=KE, signature=check).payload == b"next"
    assert calls[0] == 1
    flipped = bytearray(sender.seal(b"forged", keyexpr=KE))
    flipped[-1] ^= 1
    bad = p.ahead.check_ahead(bytes(flipped))
    assert bad is not None
    assert not bad.valid
    assert p.ahead.check_ahead(nxt) is None  # a replay: nothing to check
    old = sender.seal(b"old", keyexpr=KE)
    clock.now += 3_000_000  # over age
    assert p.ahead.check_ahead(old) is None
    assert (parses[0], calls[0]) == (0, 2)
    clock.now -= 3_000_000
    fresh = sender.seal(b"fresh", keyexpr=KE)
    p.trust.add(Peer(name="gcs1", role="gcs", verify_key=p.gcs_peer.verify_key, revoked=True))
    assert p.ahead.check_ahead(fresh) is None
    assert calls[0] == 2
