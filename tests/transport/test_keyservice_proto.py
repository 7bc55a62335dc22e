"""The key service's wire formats and rate limits, without Zenoh (docs/keyservice.md)."""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skyseal.keyring import Authority, NodeIdentity, new_token
from skyseal.transport._ksproto import (
    MAX_CSR,
    EnrollStatus,
    KeyedLimiter,
    ProtocolError,
    TokenBucket,
    decode_reply,
    decode_request,
    encode_reply,
    encode_request,
    encode_status,
)

NOW = dt.datetime(2026, 6, 1, 12, tzinfo=dt.UTC)
KEY = bytes(range(32))
TID = bytes(range(16))
NONCE = b"\xaa" * 16
CSR = b"\x30\x03\x02\x01\x01"  # any bytes: the codec does not parse the CSR


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_mac_key_is_shared_by_token_and_record_and_hides_the_secret() -> None:
    authority = Authority.create(now=NOW)
    token, record = new_token(name="uav7", role="uav", authority=authority.certificate, now=NOW)
    assert token.mac_key == record.mac_key
    assert len(token.mac_key) == 32
    assert token.secret not in token.mac_key
    # K = HMAC-SHA256(verifier, label || 0x00 || id), verifier = SHA-256(label || id || secret)
    verifier = hashlib.sha256(b"skyseal/v1/enroll-verifier\x00" + token.token_id
                              + token.secret).digest()
    want = hmac.new(verifier, b"skyseal/v1/enroll-mac\x00" + token.token_id,
                    hashlib.sha256).digest()
    assert token.mac_key == want
    other, _ = new_token(name="uav7", role="uav", authority=authority.certificate, now=NOW)
    assert other.mac_key != token.mac_key


def test_request_round_trip_and_proof() -> None:
    data = encode_request(token_id=TID, mac_key=KEY, nonce=NONCE, csr_der=CSR)
    assert data[:5] == b"SKEQ\x01"
    assert len(data) == 41 + len(CSR) + 32
    req = decode_request(data)
    assert (req.token_id, req.nonce, req.csr_der, req.raw) == (TID, NONCE, CSR, data)
    assert req.proof_ok(KEY)
    assert not req.proof_ok(b"\x00" * 32)


def test_every_flipped_request_byte_breaks_it() -> None:
    data = encode_request(token_id=TID, mac_key=KEY, nonce=NONCE, csr_der=CSR)
    for i in range(len(data)):
        bad = bytearray(data)
        bad[i] ^= 0x01
        try:
            req = decode_request(bytes(bad))
        except ProtocolError:
            continue  # header fields: refused as malformed
        assert not req.proof_ok(KEY), f"byte {i} is not covered by the proof"


def test_proof_binds_the_csr() -> None:
    """A captured proof does not fit another request (another CSR, token or nonce)."""
    data = encode_request(token_id=TID, mac_key=KEY, nonce=NONCE, csr_der=CSR)
    proof = data[-32:]
    other = encode_request(token_id=TID, mac_key=KEY, nonce=NONCE, csr_der=CSR + b"\x00")
    assert not decode_request(other[:-32] + proof).proof_ok(KEY)


@pytest.mark.parametrize("cut", [0, 1, 5, 40, 41, 45, 46 + 31])
def test_truncated_requests_are_malformed(cut: int) -> None:
    data = encode_request(token_id=TID, mac_key=KEY, nonce=NONCE, csr_der=CSR)
    with pytest.raises(ProtocolError):
        decode_request(data[:cut])
    with pytest.raises(ProtocolError):
        decode_request(data + b"\x00")


def test_request_limits() -> None:
    with pytest.raises(ValueError, match="length"):
        encode_request(token_id=TID, mac_key=KEY, nonce=NONCE, csr_der=b"")
    with pytest.raises(ValueError, match="length"):
        encode_request(token_id=TID, mac_key=KEY, nonce=NONCE, csr_der=b"x" * (MAX_CSR + 1))
    with pytest.raises(ValueError, match="length"):
        encode_request(token_id=TID[:15], mac_key=KEY, nonce=NONCE, csr_der=CSR)
    big = encode_request(token_id=TID, mac_key=KEY, nonce=NONCE, csr_der=b"x" * MAX_CSR)
    assert decode_request(big).proof_ok(KEY)
    wrong_version = bytearray(big)
    wrong_version[4] = 2
    with pytest.raises(ProtocolError):
        decode_request(bytes(wrong_version))


def test_reply_round_trip_mac_bound_to_the_request() -> None:
    request = encode_request(token_id=TID, mac_key=KEY, nonce=NONCE, csr_der=CSR)
    data = encode_reply(mac_key=KEY, request=request, cert_der=b"cert", authority_der=b"ca",
                        policy=b"", crl_der=b"crl")
    reply = decode_reply(data)
    assert reply.status is EnrollStatus.OK
    assert (reply.cert_der, reply.authority_der, reply.policy, reply.crl_der) == (
        b"cert", b"ca", b"", b"crl")
    assert reply.mac_ok(KEY, request)
    assert not reply.mac_ok(b"\x01" * 32, request)
    # a reply to an earlier attempt (other nonce) does not authenticate this one
    again = encode_request(token_id=TID, mac_key=KEY, nonce=b"\xbb" * 16, csr_der=CSR)
    assert not reply.mac_ok(KEY, again)
    for i in range(len(data)):
        bad = bytearray(data)
        bad[i] ^= 0x80
        try:
            flipped = decode_reply(bytes(bad))
        except ProtocolError:
            continue
        assert not flipped.mac_ok(KEY, request), f"byte {i} is not covered by the MAC"


def test_status_replies() -> None:
    for status in EnrollStatus:
        if status is EnrollStatus.OK:
            with pytest.raises(ValueError, match="OK"):
                encode_status(status)
            continue
        data = encode_status(status)
        assert len(data) == 6
        reply = decode_reply(data)
        assert reply.status is status
        assert not reply.mac_ok(KEY, b"anything")  # a refusal is never authenticated
        with pytest.raises(ProtocolError):
            decode_reply(data + b"\x00")
    with pytest.raises(ProtocolError):
        decode_reply(b"SKEP\x01\x63")  # unknown status
    with pytest.raises(ProtocolError):
        decode_reply(b"SKEP\x01\x00")  # OK without fields


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_decoders_return_or_raise_protocol_error(data: bytes) -> None:
    for decode in (decode_request, decode_reply):
        try:
            decode(data)
        except ProtocolError:
            continue  # the one error a decoder may raise


@settings(max_examples=50, deadline=None)
@given(st.binary(min_size=1, max_size=300), st.binary(min_size=16, max_size=16))
def test_request_round_trip_any_csr(csr: bytes, nonce: bytes) -> None:
    data = encode_request(token_id=TID, mac_key=KEY, nonce=nonce, csr_der=csr)
    req = decode_request(data)
    assert req.csr_der == csr
    assert req.proof_ok(KEY)


def test_token_bucket() -> None:
    clock = Clock()
    bucket = TokenBucket(2.0, 3, clock=clock)
    assert [bucket.take() for _ in range(4)] == [True, True, True, False]
    clock.t += 0.5  # one token back
    assert bucket.take()
    assert not bucket.take()
    clock.t += 100
    assert bucket.full()
    assert [bucket.take() for _ in range(4)] == [True, True, True, False]
    with pytest.raises(ValueError, match="rate"):
        TokenBucket(-1, 1)
    with pytest.raises(ValueError, match="burst"):
        TokenBucket(1, 0)


def test_keyed_limiter_is_per_key_and_bounded() -> None:
    clock = Clock()
    limiter = KeyedLimiter(0.1, 2, max_keys=8, clock=clock)
    assert [limiter.take(b"a") for _ in range(3)] == [True, True, False]
    assert limiter.take(b"b")  # another key has its own bucket
    for i in range(1000):
        limiter.take(i.to_bytes(4, "big"))
    assert len(limiter) <= 8


def test_csr_of_every_family_fits() -> None:
    for family in ("ed25519", "p256", "pq"):
        der = NodeIdentity.generate("uav1", role="uav", family=family).request().to_der()
        assert len(der) <= MAX_CSR
