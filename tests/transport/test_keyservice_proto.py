"""The key service's wire formats and rate limits, without Zenoh (docs/keyservice.md)."""

from __future__ import annotations

import datetime as dt
import hashlib

import pytest
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric import ed25519
from cryptography.hazmat.primitives.kdf.hkdf import HKDF
from hypothesis import given, settings
from hypothesis import strategies as st

from skyseal.crypto import Family, SigningKey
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
KEY = SigningKey.generate(Family.ED25519, rng=lambda n: bytes(range(n)))
PUB = KEY.public()
OTHER = SigningKey.generate(Family.ED25519, rng=lambda n: b"\x01" * n).public()
CA = Authority.create(now=NOW)
TID = bytes(range(16))
NONCE = b"\xaa" * 16
CSR = b"\x30\x03\x02\x01\x01"  # any bytes: the codec does not parse the CSR


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_proof_key_is_derived_from_the_token_and_the_record_holds_only_its_public_half() -> None:
    authority = Authority.create(now=NOW)
    token, record = new_token(name="uav7", role="uav", authority=authority.certificate, now=NOW)
    # seed = HKDF-SHA256(ikm = id || secret, salt = "", info = label || 0x00), 32 bytes
    seed = HKDF(algorithm=hashes.SHA256(), length=32, salt=None,
                info=b"skyseal/v2/enroll-key\x00").derive(token.token_id + token.secret)
    public = ed25519.Ed25519PrivateKey.from_private_bytes(seed).public_key().public_bytes_raw()
    assert record.proof_public == token.proof_public == public
    assert record.verify_key == token.proof_key.public()
    # nothing in the record is the secret or the private seed
    stored = record.to_json()
    for secret in (token.secret, seed):
        assert secret.hex().encode() not in stored
    other, _ = new_token(name="uav7", role="uav", authority=authority.certificate, now=NOW)
    assert other.proof_public != token.proof_public


def test_request_round_trip_and_proof() -> None:
    data = encode_request(token_id=TID, proof_key=KEY, nonce=NONCE, csr_der=CSR)
    assert data[:5] == b"SKEQ\x02"
    assert len(data) == 41 + len(CSR) + 64
    req = decode_request(data)
    assert (req.token_id, req.nonce, req.csr_der, req.raw) == (TID, NONCE, CSR, data)
    assert req.proof_ok(PUB)
    assert not req.proof_ok(OTHER)
    # the proof is an Ed25519 signature over label || the request up to it
    raw = PUB.crypto_key
    assert isinstance(raw, ed25519.Ed25519PublicKey)
    raw.verify(req.proof, b"skyseal/v2/enroll-proof\x00" + data[:-64])


def test_a_proof_key_of_another_family_is_refused() -> None:
    with pytest.raises(ValueError, match="Ed25519"):
        encode_request(token_id=TID, proof_key=SigningKey.generate(Family.PQ), nonce=NONCE,
                       csr_der=CSR)


def test_every_flipped_request_byte_breaks_it() -> None:
    data = encode_request(token_id=TID, proof_key=KEY, nonce=NONCE, csr_der=CSR)
    for i in range(len(data)):
        bad = bytearray(data)
        bad[i] ^= 0x01
        try:
            req = decode_request(bytes(bad))
        except ProtocolError:
            continue  # header fields: refused as malformed
        assert not req.proof_ok(PUB), f"byte {i} is not covered by the proof"


def test_proof_binds_the_csr() -> None:
    """A captured proof does not fit another request (another CSR, token or nonce)."""
    data = encode_request(token_id=TID, proof_key=KEY, nonce=NONCE, csr_der=CSR)
    proof = data[-64:]
    other = encode_request(token_id=TID, proof_key=KEY, nonce=NONCE, csr_der=CSR + b"\x00")
    assert not decode_request(other[:-64] + proof).proof_ok(PUB)


@pytest.mark.parametrize("cut", [0, 1, 5, 40, 41, 45, 46 + 63])
def test_truncated_requests_are_malformed(cut: int) -> None:
    data = encode_request(token_id=TID, proof_key=KEY, nonce=NONCE, csr_der=CSR)
    with pytest.raises(ProtocolError):
        decode_request(data[:cut])
    with pytest.raises(ProtocolError):
        decode_request(data + b"\x00")


def test_request_limits() -> None:
    with pytest.raises(ValueError, match="length"):
        encode_request(token_id=TID, proof_key=KEY, nonce=NONCE, csr_der=b"")
    with pytest.raises(ValueError, match="length"):
        encode_request(token_id=TID, proof_key=KEY, nonce=NONCE, csr_der=b"x" * (MAX_CSR + 1))
    with pytest.raises(ValueError, match="length"):
        encode_request(token_id=TID[:15], proof_key=KEY, nonce=NONCE, csr_der=CSR)
    big = encode_request(token_id=TID, proof_key=KEY, nonce=NONCE, csr_der=b"x" * MAX_CSR)
    assert decode_request(big).proof_ok(PUB)
    for version in (1, 3):  # version 1 (an HMAC proof) is gone
        wrong_version = bytearray(big)
        wrong_version[4] = version
        with pytest.raises(ProtocolError):
            decode_request(bytes(wrong_version))


def test_a_version_1_request_is_malformed() -> None:
    """The first format: the same header with version 1 and a 32-byte HMAC proof."""
    v1 = b"SKEQ\x01" + TID + NONCE + len(CSR).to_bytes(4, "big") + CSR + b"\x00" * 32
    with pytest.raises(ProtocolError):
        decode_request(v1)


@pytest.mark.parametrize("family", ["ed25519", "p256", "pq"])
def test_reply_round_trip_signed_by_the_authority_and_bound_to_the_request(family: str) -> None:
    ca = CA if family == "ed25519" else Authority.create(family=family, now=NOW)
    key = ca.certificate.verify_key
    request = encode_request(token_id=TID, proof_key=KEY, nonce=NONCE, csr_der=CSR)
    data = encode_reply(authority_key=ca.signing_key, request=request, cert_der=b"cert",
                        authority_der=b"ca", policy=b"", crl_der=b"crl")
    reply = decode_reply(data)
    assert reply.status is EnrollStatus.OK
    assert (reply.cert_der, reply.authority_der, reply.policy, reply.crl_der) == (
        b"cert", b"ca", b"", b"crl")
    assert reply.signature_ok(key, request)
    digest = (b"skyseal/v2/enroll-reply\x00" + hashlib.sha256(request).digest()
              + hashlib.sha256(reply.signed).digest())
    assert key.verify(reply.signature, digest)
    assert not reply.signature_ok(Authority.create(now=NOW).certificate.verify_key, request)
    # a reply to an earlier attempt (other nonce) does not authenticate this one
    again = encode_request(token_id=TID, proof_key=KEY, nonce=b"\xbb" * 16, csr_der=CSR)
    assert not reply.signature_ok(key, again)
    if family == "pq":
        return  # 3309-byte signatures: the flip loop below is for the short ones
    for i in range(len(data)):
        bad = bytearray(data)
        bad[i] ^= 0x80
        try:
            flipped = decode_reply(bytes(bad))
        except ProtocolError:
            continue
        assert not flipped.signature_ok(key, request), f"byte {i} is not covered"


def test_status_replies() -> None:
    key = CA.certificate.verify_key
    for status in EnrollStatus:
        if status is EnrollStatus.OK:
            with pytest.raises(ValueError, match="OK"):
                encode_status(status)
            continue
        data = encode_status(status)
        assert data[:5] == b"SKEP\x02"
        assert len(data) == 6
        reply = decode_reply(data)
        assert reply.status is status
        assert not reply.signature_ok(key, b"anything")  # a refusal is never authenticated
        with pytest.raises(ProtocolError):
            decode_reply(data + b"\x00")
    with pytest.raises(ProtocolError):
        decode_reply(b"SKEP\x02\x63")  # unknown status
    with pytest.raises(ProtocolError):
        decode_reply(b"SKEP\x02\x00")  # OK without fields
    with pytest.raises(ProtocolError):
        decode_reply(b"SKEP\x01\x01")  # version 1


def test_an_ok_reply_without_a_signature_is_malformed() -> None:
    request = encode_request(token_id=TID, proof_key=KEY, nonce=NONCE, csr_der=CSR)
    data = encode_reply(authority_key=CA.signing_key, request=request, cert_der=b"cert",
                        authority_der=b"ca", policy=b"", crl_der=b"")
    unsigned = data[:-(4 + 64)] + b"\x00\x00\x00\x00"
    with pytest.raises(ProtocolError):
        decode_reply(unsigned)
    with pytest.raises(ProtocolError):
        decode_reply(data[:-1])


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
    data = encode_request(token_id=TID, proof_key=KEY, nonce=nonce, csr_der=csr)
    req = decode_request(data)
    assert req.csr_der == csr
    assert req.proof_ok(PUB)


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
