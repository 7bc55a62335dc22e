"""``Receiver.precheck``: ``open``'s cheap steps, with ``open``'s reasons, and nothing else.

An ingress filter drops what ``precheck`` names before any queue, so it must
never name a reason ``open`` would not give, never drop what ``open`` would
accept, change no state, and never hash or verify.
"""

from __future__ import annotations

import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import skyseal.crypto._stream as stream_module
from skyseal.crypto import Opened, Peer, Reason, Receiver, Rejected, Sender, StaticTrust
from tests.conftest import FakeClock, make_node

KE = "fleet/uav1/cmd/setpoint"
DENIED = "fleet/uav1/cmd/denied"
FAST = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
_SEQ = struct.Struct(">Q")


def _authorize(peer: Peer, keyexpr: str) -> bool:
    return keyexpr != DENIED


class World:
    """One receiver, a known sender, an unknown one, and envelopes to mutate."""

    def __init__(self) -> None:
        self.clock = FakeClock()
        gcs, uav = make_node("gcs1", "gcs"), make_node("uav1", "uav")
        stranger = make_node("x", "gcs")
        self.trust = StaticTrust([gcs.peer()])
        self.receiver = Receiver(trust=self.trust, authorize=_authorize, clock=self.clock,
                                 decryption_key=uav.decryption, suites=["ed25519"],
                                 started_at_us=self.clock())
        self.clock.now += 1_000
        rcpt = [uav.decryption.public()]
        self.known = Sender(gcs.signing, clock=self.clock, recipients=rcpt)
        self.unknown = Sender(stranger.signing, clock=self.clock, recipients=rcpt)
        self.other = Sender(gcs.signing, clock=self.clock,  # for another recipient
                            recipients=[make_node("uav2", "uav").decryption.public()])
        self.accepted: list[bytes] = []


def _verdicts(world: World, data: bytes, **kw: object) -> tuple[Reason | None, Reason | None]:
    """``(precheck's, open's)``: precheck first, since open may change the state."""
    pre = world.receiver.precheck(data, **kw)  # type: ignore[arg-type]  # test-only keyword pass-through
    try:
        opened = world.receiver.open(data, **kw)  # type: ignore[arg-type]  # (same)
    except Rejected as exc:
        return pre, exc.reason
    assert isinstance(opened, Opened)
    world.accepted.append(data)
    return pre, None


_MUTATIONS = ("none",) * 5 + ("flip", "truncate", "seq", "ts", "sender")
_OP = st.tuples(
    st.integers(0, 50_000),                                  # µs the clock moves first
    st.sampled_from(["known"] * 4 + ["unknown", "other", "replay", "replay"]),
    st.sampled_from([KE, DENIED]), st.sampled_from(["", "t/a"]), st.booleans(),
    st.binary(max_size=64),
    st.sampled_from(_MUTATIONS), st.integers(0, 2**64 - 1), st.integers(0, 7),
    st.sampled_from([-10**9, -3 * 10**6, -10**3, 10**5, 10**6, 10**9]),
    st.binary(min_size=16, max_size=16),
    st.sampled_from(["same"] * 6 + ["fleet/uav1/x"]),       # where it arrives
    st.sampled_from([None] * 4 + ["same", "t/b"]),           # the route's content type
    st.sampled_from([None] * 6 + [0, 40]),                   # the route's payload cap
    st.sampled_from([0, 0, 0, 2_500_000, 20_000_000]),        # µs between seal and arrival
)


def _mutate(data: bytearray, mutation: str, *, n: int, bit: int, offset: int,
            sid: bytes) -> None:
    if mutation == "flip":
        data[n % len(data)] ^= 1 << bit
    elif mutation == "truncate":
        del data[n % len(data):]
    elif mutation == "seq":
        data[32:40] = _SEQ.pack(n)
    elif mutation == "ts":
        ts = max(0, int.from_bytes(data[40:48], "big") + offset)
        data[40:48] = ts.to_bytes(8, "big")
    elif mutation == "sender":
        data[8:24] = sid


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ops=st.lists(_OP, min_size=1, max_size=40))
def test_precheck_names_only_opens_reasons_and_drops_nothing_open_accepts(
        ops: list[tuple]) -> None:  # type: ignore[type-arg]  # a tuple of many kinds
    w = World()
    for (dt, who, key, ctype, with_key, payload, mutation, n, bit, offset, sid,
         arrived, route_ctype, cap, delay) in ops:
        w.clock.now += dt
        if who == "replay" and w.accepted:
            env = w.accepted[n % len(w.accepted)]
        else:
            sender = {"unknown": w.unknown, "other": w.other}.get(who, w.known)
            env = sender.seal(payload, keyexpr=key, content_type=ctype, include_key=with_key)
        data = bytearray(env)
        _mutate(data, mutation, n=n, bit=bit, offset=offset, sid=sid)
        w.clock.now += delay  # in flight: an authentic envelope may arrive over age
        kw: dict[str, object] = {"keyexpr": key if arrived == "same" else arrived,
                                 "content_type": ctype if route_ctype == "same" else route_ctype}
        if cap is not None:
            kw["max_payload"] = cap
        pre, got = _verdicts(w, bytes(data), **kw)
        if pre is not None:
            assert got is pre, (pre, got)  # a reason precheck names is open's reason
        if got is None:
            assert pre is None  # whatever open accepts, precheck let through


JUNK = World()  # any bytes: nothing here can be accepted, so the state never matters


@FAST
@given(junk=st.binary(max_size=600))
def test_precheck_of_any_bytes_is_a_reason(junk: bytes) -> None:
    reason = JUNK.receiver.precheck(junk, keyexpr=KE)
    assert isinstance(reason, Reason)


def test_each_cheap_step_gives_opens_reason(clock: FakeClock) -> None:
    gcs, uav = make_node("gcs1", "gcs"), make_node("uav1", "uav")
    trust = StaticTrust([gcs.peer()])
    rx = Receiver(trust=trust, authorize=_authorize, clock=clock,
                  decryption_key=uav.decryption, suites=["ed25519"], max_age_seconds=2.0,
                  started_at_us=clock())
    clock.now += 1_000
    s = Sender(gcs.signing, clock=clock, recipients=[uav.decryption.public()])
    ok = s.seal(b"x" * 200, keyexpr=KE)
    cases = {
        Reason.TOO_LARGE: (ok, {"max_payload": 10}),
        Reason.MALFORMED: (b"junk", {}),
        Reason.UNSUPPORTED_VERSION: (b"SKSL\x02" + bytes(200), {}),
        Reason.WRONG_KEYEXPR: (ok, {"keyexpr": "fleet/uav1/other"}),
        Reason.WRONG_CONTENT_TYPE: (ok, {"content_type": "t/b"}),
        Reason.UNKNOWN_SENDER: (ok[:8] + bytes(16) + ok[24:], {}),
        Reason.NOT_AUTHORIZED: (s.seal(b"x", keyexpr=DENIED), {"keyexpr": DENIED}),
    }
    for reason, (data, kw) in cases.items():
        assert rx.precheck(data, **{"keyexpr": KE, **kw}) is reason  # type: ignore[arg-type]  # wrong types on purpose
        with pytest.raises(Rejected) as info:
            rx.open(data, **{"keyexpr": KE, **kw})  # type: ignore[arg-type]  # wrong types on purpose
        assert info.value.reason is reason
    assert rx.precheck(ok, keyexpr=KE) is None
    rx.open(ok, keyexpr=KE)
    assert rx.precheck(ok, keyexpr=KE) is Reason.REPLAYED
    assert rx.precheck(ok, keyexpr=KE, replay=False) is None  # fan-out copies judge it
    future = s.seal(b"f", keyexpr=KE)
    clock.now -= 10_000_000
    # from the future: open judges it (verified within the late budget, then committed)
    assert rx.precheck(future, keyexpr=KE) is None
    clock.now += 20_000_000
    old = rx.precheck(future, keyexpr=KE)
    assert old is None  # over age: open judges it (late or stale), not the precheck
    early = Sender(gcs.signing, clock=lambda: rx.started_at_us - 1,
                   recipients=[uav.decryption.public()])
    # stamped before the receiver's start: STALE at once, without a signature check
    assert rx.precheck(early.seal(b"b", keyexpr=KE), keyexpr=KE) is Reason.STALE


def test_precheck_changes_no_state_and_never_hashes(clock: FakeClock,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    gcs, uav = make_node("gcs1", "gcs"), make_node("uav1", "uav")
    rx = Receiver(trust=StaticTrust([gcs.peer()]), authorize=_authorize, clock=clock,
                  decryption_key=uav.decryption, suites=["ed25519"], started_at_us=clock())
    clock.now += 1_000
    s = Sender(gcs.signing, clock=clock, recipients=[uav.decryption.public()])
    envs = [s.seal(b"%d" % i, keyexpr=KE) for i in range(5)]

    class NoHash:
        def sha256(self, *_a: object) -> object:
            raise AssertionError("precheck hashed")

    with monkeypatch.context() as m:
        m.setattr(stream_module, "hashlib", NoHash())
        for env in envs * 3:
            assert rx.precheck(env, keyexpr=KE) is None
        assert rx.unwraps == 0
    for env in envs:  # the window saw nothing: each opens once, then is a replay
        assert rx.open(env, keyexpr=KE).seq >= 1
        assert rx.precheck(env, keyexpr=KE) is Reason.REPLAYED


def test_caller_errors_are_value_errors() -> None:
    rx = World().receiver
    with pytest.raises(ValueError, match="bytes-like"):
        rx.precheck(object(), keyexpr=KE)  # type: ignore[arg-type]  # wrong types on purpose
    with pytest.raises(ValueError, match="keyexpr"):
        rx.precheck(b"x", keyexpr=object())  # type: ignore[arg-type]  # wrong types on purpose
    with pytest.raises(ValueError, match="max_payload"):
        rx.precheck(b"x", keyexpr=KE, max_payload=-1)
