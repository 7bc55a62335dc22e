"""Property tests: round trip, tamper detection, total decoding."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from skyseal.crypto import Reason, Rejected
from tests.conftest import FakeClock, make_pair

KE = "fleet/uav1/cmd/setpoint"
CLOCK = FakeClock()
PAIR = make_pair(CLOCK)
SIGNED = make_pair(CLOCK, signed=True)
FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@FAST
@given(payload=st.binary(max_size=4096), ctype=st.text(
    alphabet=st.characters(min_codepoint=0x20, max_codepoint=0x7E), max_size=40))
def test_round_trip_any_payload(payload: bytes, ctype: str) -> None:
    for p in (PAIR, SIGNED):
        env = p.sender.seal(payload, keyexpr=KE, content_type=ctype, include_key=True)
        opened = p.receiver.open(env, keyexpr=KE, content_type=ctype)
        assert opened.payload == payload


@FAST
@given(payload=st.binary(max_size=256), data=st.data())
def test_flipping_any_byte_is_rejected(payload: bytes, data: st.DataObject) -> None:
    for p in (PAIR, SIGNED):
        env = p.sender.seal(payload, keyexpr=KE, include_key=True)
        i = data.draw(st.integers(0, len(env) - 1))
        bit = data.draw(st.integers(0, 7))
        bad = env[:i] + bytes([env[i] ^ (1 << bit)]) + env[i + 1:]
        with pytest.raises(Rejected) as info:
            p.receiver.open(bad, keyexpr=KE)
        assert isinstance(info.value.reason, Reason)
        # the untouched envelope still opens: the tamper did not poison state
        assert p.receiver.open(env, keyexpr=KE).payload == payload


@FAST
@given(junk=st.binary(max_size=600))
def test_decoding_any_bytes_only_rejects(junk: bytes) -> None:
    for p in (PAIR, SIGNED):
        try:
            p.receiver.open(junk, keyexpr=KE)
        except Rejected:
            pass
        else:
            raise AssertionError("junk accepted")


@FAST
@given(prefix=st.binary(min_size=0, max_size=80), tail=st.binary(max_size=200))
def test_decoding_junk_with_a_valid_prefix_only_rejects(prefix: bytes, tail: bytes) -> None:
    env = PAIR.sender.seal(b"payload", keyexpr=KE)
    junk = env[: len(prefix)] + tail
    try:
        PAIR.receiver.open(junk, keyexpr=KE)
    except Rejected:
        pass
    else:
        assert junk == env  # only the genuine envelope may open
