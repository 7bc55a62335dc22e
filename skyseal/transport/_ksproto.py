"""The key-distribution service's wire protocol: key expressions, enrollment messages, limits.

Specified in docs/keyservice.md; this module is that specification as code.
Everything here is pure (bytes in, objects out) except :func:`iter_replies`,
the one query helper both sides use.

Enrollment request (the payload of a query on ``@skyseal/ks/enroll/<id hex>``)::

    offset size  field
         0    4  magic "SKEQ"
         4    1  version 0x02
         5   16  token id (must equal the id in the key expression)
        21   16  nonce (fresh random bytes per attempt)
        37    4  C = length of the CSR, big-endian, 1 ... 16384
        41    C  the node's PKCS#10 certificate request, DER
      41+C   64  proof = Ed25519 signature by the token's proof key P over
                 "skyseal/v2/enroll-proof" ‖ 0x00 ‖ bytes 0 ... 41+C

Enrollment reply (a reply on the same key)::

         0    4  magic "SKEP"
         4    1  version 0x02
         5    1  status (:class:`EnrollStatus`); anything but OK ends here (6 bytes)
         6    …  four fields, each a 4-byte big-endian length and that many bytes:
                 node certificate DER, authority certificate DER,
                 policy document (length 0: none), CRL DER (length 0: none)
       end    4  S = signature length, big-endian, 1 ... 3309
     end+4    S  signature by the authority key over
                 "skyseal/v2/enroll-reply" ‖ 0x00 ‖ SHA-256(request) ‖ SHA-256(bytes 0 ... end)

``P`` is the token's proof key (:attr:`skyseal.keyring.EnrollmentToken.proof_key`);
the service holds only its public half (:class:`skyseal.keyring.TokenRecord`),
which checks a proof but cannot make one. Version 1 (an HMAC proof under a key
the record yielded) is refused as malformed.
"""

from __future__ import annotations

import enum
import hashlib
import math
import struct
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Final

from skyseal.crypto import SigningKey, VerifyKey
from skyseal.transport._session import Session
from skyseal.transport.errors import (
    BadReplyError,
    KeyServiceError,
    NoReplyError,
    PinMismatchError,
)

__all__ = [
    "KE_AUTHORITY",
    "KE_CERT_ID",
    "KE_CERT_NAME",
    "KE_CRL",
    "KE_ENROLL",
    "KE_POLICY",
    "KE_PREFIX",
    "KE_UPDATES",
    "KE_UPDATE_CERT",
    "KE_UPDATE_CRL",
    "KE_UPDATE_POLICY",
    "MAX_CERT",
    "MAX_CRL",
    "MAX_CSR",
    "MAX_POLICY",
    "BadReplyError",
    "EnrollReply",
    "EnrollRequest",
    "EnrollStatus",
    "EnrollmentRefusedError",
    "KeyServiceError",
    "KeyedLimiter",
    "NoReplyError",
    "PinMismatchError",
    "ProtocolError",
    "TokenBucket",
    "decode_reply",
    "decode_request",
    "encode_reply",
    "encode_request",
    "encode_status",
    "iter_replies",
]

KE_PREFIX: Final = "@skyseal/ks"
"""Every key of the service. ``@`` makes the first chunk verbatim: ``**`` does not match it."""
KE_CERT_ID: Final = f"{KE_PREFIX}/cert/id"
KE_CERT_NAME: Final = f"{KE_PREFIX}/cert/name"
KE_AUTHORITY: Final = f"{KE_PREFIX}/authority"
KE_POLICY: Final = f"{KE_PREFIX}/policy"
KE_CRL: Final = f"{KE_PREFIX}/crl"
KE_ENROLL: Final = f"{KE_PREFIX}/enroll"
KE_UPDATES: Final = f"{KE_PREFIX}/updates"
KE_UPDATE_CRL: Final = f"{KE_UPDATES}/crl"
KE_UPDATE_POLICY: Final = f"{KE_UPDATES}/policy"
KE_UPDATE_CERT: Final = f"{KE_UPDATES}/cert"

MAX_CSR: Final = 16 << 10
MAX_CERT: Final = 16 << 10
MAX_POLICY: Final = (1 << 20) + 44 + 3309
MAX_CRL: Final = 4 << 20
MAX_SIGNATURE: Final = 3309  # ML-DSA-65; Ed25519 and P-256 (r ‖ s) are 64
MAX_REQUEST: Final = 41 + MAX_CSR + 64
MAX_REPLY: Final = 6 + 16 + 2 * MAX_CERT + MAX_POLICY + MAX_CRL + 4 + MAX_SIGNATURE

_REQ_MAGIC: Final = b"SKEQ"
_REP_MAGIC: Final = b"SKEP"
_VERSION: Final = 2
_REQ_HEAD: Final = struct.Struct(">4sB16s16sI")
_REP_HEAD: Final = struct.Struct(">4sBB")
_LEN: Final = struct.Struct(">I")
_PROOF_LEN: Final = 64
_ID_LEN: Final = 16
_NONCE_LEN: Final = 16
_PROOF_LABEL: Final = b"skyseal/v2/enroll-proof\x00"
_REPLY_LABEL: Final = b"skyseal/v2/enroll-reply\x00"


# --- errors -------------------------------------------------------------------------


class EnrollmentRefusedError(KeyServiceError):
    """The key service refused the enrollment (an unauthenticated, advisory answer).

    Attributes:
        status: why, as the service put it.
    """

    def __init__(self, message: str, *, status: EnrollStatus) -> None:
        """An error for ``status``."""
        super().__init__(message)
        self.status = status


class ProtocolError(ValueError):
    """Internal: bytes are not a well-formed protocol message; callers translate it."""


# --- enrollment messages ---------------------------------------------------------------


class EnrollStatus(enum.IntEnum):
    """The status byte of an enrollment reply."""

    OK = 0
    REFUSED = 1  # unknown token or invalid proof: nothing more is said
    USED = 2  # (after a valid proof) the token was used already
    EXPIRED = 3  # (after a valid proof) the token has expired
    MISMATCH = 4  # (after a valid proof) not the token's name or role, or the name is taken
    MALFORMED = 5  # not a well-formed request
    BUSY = 6  # rate limited or overloaded: try again later
    UNAVAILABLE = 7  # this service does not enroll, or failed to


def _reply_digest(request: bytes, signed: bytes) -> bytes:
    return (_REPLY_LABEL + hashlib.sha256(request).digest()
            + hashlib.sha256(signed).digest())


@dataclass(frozen=True, slots=True)
class EnrollRequest:
    """A decoded enrollment request (proof not yet checked)."""

    token_id: bytes
    nonce: bytes
    csr_der: bytes
    signed: bytes
    proof: bytes
    raw: bytes

    def proof_ok(self, proof_key: VerifyKey) -> bool:
        """Whether the proof is ``proof_key``'s signature over this request (the token's public
        proof key, from its record)."""
        return proof_key.verify(self.proof, _PROOF_LABEL + self.signed)


def encode_request(*, token_id: bytes, proof_key: SigningKey, nonce: bytes,
                   csr_der: bytes) -> bytes:
    """An enrollment request carrying ``csr_der``, signed with the token's ``proof_key``.

    Raises:
        ValueError: wrong lengths, or a proof key that is not Ed25519.
    """
    if len(token_id) != _ID_LEN or len(nonce) != _NONCE_LEN or not 0 < len(csr_der) <= MAX_CSR:
        raise ValueError("bad token id, nonce or CSR length")
    signed = _REQ_HEAD.pack(_REQ_MAGIC, _VERSION, token_id, nonce, len(csr_der)) + csr_der
    proof = proof_key.sign(_PROOF_LABEL + signed)
    if len(proof) != _PROOF_LEN:
        raise ValueError("the proof key must be an Ed25519 key")
    return signed + proof


def decode_request(data: bytes) -> EnrollRequest:
    """Parse an enrollment request (exact lengths; no crypto).

    Raises:
        ProtocolError: not a well-formed version-2 request.
    """
    data = bytes(data)
    if len(data) < _REQ_HEAD.size + 1 + _PROOF_LEN or len(data) > MAX_REQUEST:
        raise ProtocolError("bad length")
    magic, version, token_id, nonce, csr_len = _REQ_HEAD.unpack_from(data)
    if magic != _REQ_MAGIC or version != _VERSION:
        raise ProtocolError("bad magic or version")
    end = _REQ_HEAD.size + csr_len
    if not 0 < csr_len <= MAX_CSR or len(data) != end + _PROOF_LEN:
        raise ProtocolError("bad CSR length")
    return EnrollRequest(token_id=token_id, nonce=nonce, csr_der=data[_REQ_HEAD.size:end],
                         signed=data[:end], proof=data[end:], raw=data)


@dataclass(frozen=True, slots=True)
class EnrollReply:
    """A decoded enrollment reply (signature not yet checked)."""

    status: EnrollStatus
    cert_der: bytes = b""
    authority_der: bytes = b""
    policy: bytes = b""
    crl_der: bytes = b""
    signed: bytes = b""
    signature: bytes = b""

    def signature_ok(self, authority_key: VerifyKey, request: bytes) -> bool:
        """Whether the reply is signed by ``authority_key`` for this exact ``request``."""
        if self.status is not EnrollStatus.OK:
            return False
        return authority_key.verify(self.signature, _reply_digest(request, self.signed))


def encode_status(status: EnrollStatus) -> bytes:
    """A 6-byte reply with a status other than OK."""
    if status is EnrollStatus.OK:
        raise ValueError("an OK reply carries a certificate: use encode_reply")
    return _REP_HEAD.pack(_REP_MAGIC, _VERSION, int(status))


def encode_reply(*, authority_key: SigningKey, request: bytes, cert_der: bytes,
                 authority_der: bytes, policy: bytes, crl_der: bytes) -> bytes:
    """An OK reply, signed with the authority's key and bound to ``request``."""
    parts = [_REP_HEAD.pack(_REP_MAGIC, _VERSION, int(EnrollStatus.OK))]
    for field in (cert_der, authority_der, policy, crl_der):
        parts += [_LEN.pack(len(field)), field]
    signed = b"".join(parts)
    signature = authority_key.sign(_reply_digest(request, signed))
    return signed + _LEN.pack(len(signature)) + signature


_FIELD_MAX: Final = (MAX_CERT, MAX_CERT, MAX_POLICY, MAX_CRL)


def decode_reply(data: bytes) -> EnrollReply:
    """Parse an enrollment reply (exact lengths; no crypto).

    Raises:
        ProtocolError: not a well-formed version-2 reply.
    """
    data = bytes(data)
    if len(data) < _REP_HEAD.size or len(data) > MAX_REPLY:
        raise ProtocolError("bad length")
    magic, version, status_byte = _REP_HEAD.unpack_from(data)
    if magic != _REP_MAGIC or version != _VERSION:
        raise ProtocolError("bad magic or version")
    try:
        status = EnrollStatus(status_byte)
    except ValueError:
        raise ProtocolError("unknown status") from None
    if status is not EnrollStatus.OK:
        if len(data) != _REP_HEAD.size:
            raise ProtocolError("trailing bytes")
        return EnrollReply(status=status)
    pos = _REP_HEAD.size
    fields: list[bytes] = []
    for limit in (*_FIELD_MAX, MAX_SIGNATURE):
        if pos + _LEN.size > len(data):
            raise ProtocolError("truncated")
        (n,) = _LEN.unpack_from(data, pos)
        pos += _LEN.size
        if n > limit or pos + n > len(data):
            raise ProtocolError("bad field length")
        fields.append(data[pos:pos + n])
        pos += n
    if len(data) != pos or not fields[0] or not fields[1] or not fields[4]:
        raise ProtocolError("bad length")
    end = pos - _LEN.size - len(fields[4])
    return EnrollReply(status=status, cert_der=fields[0], authority_der=fields[1],
                       policy=fields[2], crl_der=fields[3], signed=data[:end],
                       signature=fields[4])


# --- rate limiting -------------------------------------------------------------------


Clock = Callable[[], float]


class TokenBucket:
    """``burst`` tokens, refilled at ``rate`` per second; thread-safe."""

    __slots__ = ("_clock", "_last", "_lock", "_tokens", "burst", "rate")

    def __init__(self, rate: float, burst: int, *, clock: Clock = time.monotonic) -> None:
        """A full bucket.

        Raises:
            ValueError: a negative rate or a burst below 1.
        """
        if not (rate >= 0 and math.isfinite(rate)) or burst < 1:
            raise ValueError("rate must be >= 0 and burst >= 1")
        self.rate = float(rate)
        self.burst = int(burst)
        self._clock = clock
        self._tokens = float(burst)
        self._last = clock()
        self._lock = threading.Lock()

    def take(self) -> bool:
        """Take one token if there is one."""
        with self._lock:
            now = self._clock()
            self._tokens = min(self.burst, self._tokens + (now - self._last) * self.rate)
            self._last = now
            if self._tokens >= 1:
                self._tokens -= 1
                return True
            return False

    def full(self) -> bool:
        """Whether the bucket has refilled completely (so forgetting it changes nothing)."""
        with self._lock:
            now = self._clock()
            return self._tokens + (now - self._last) * self.rate >= self.burst


class KeyedLimiter:
    """One :class:`TokenBucket` per key, at most ``max_keys`` of them (oldest dropped first).

    When the table is full, refilled buckets are forgotten first; if none is,
    the least recently used is. A flood of fresh keys therefore costs memory
    proportional to ``max_keys`` only; the global bucket bounds its rate.
    """

    __slots__ = ("_buckets", "_clock", "_lock", "burst", "max_keys", "rate")

    def __init__(self, rate: float, burst: int, *, max_keys: int = 1024,
                 clock: Clock = time.monotonic) -> None:
        """An empty table."""
        TokenBucket(rate, burst, clock=clock)  # validates
        self.rate, self.burst, self.max_keys = rate, burst, max_keys
        self._clock = clock
        self._buckets: OrderedDict[bytes, TokenBucket] = OrderedDict()
        self._lock = threading.Lock()

    def take(self, key: bytes) -> bool:
        """Take one token from ``key``'s bucket."""
        with self._lock:
            bucket = self._buckets.get(key)
            if bucket is None:
                if len(self._buckets) >= self.max_keys:
                    for old in [k for k, b in self._buckets.items() if b.full()]:
                        del self._buckets[old]
                    while len(self._buckets) >= self.max_keys:
                        self._buckets.popitem(last=False)
                bucket = TokenBucket(self.rate, self.burst, clock=self._clock)
                self._buckets[key] = bucket
            else:
                self._buckets.move_to_end(key)
        return bucket.take()

    def __len__(self) -> int:
        return len(self._buckets)


# --- querying -------------------------------------------------------------------------


def iter_replies(session: Session, selector: str, *, payload: bytes | None = None,
                 timeout: float = 1.0) -> Iterator[bytes]:
    """The payload of each successful reply, from *every* queryable, as it arrives
    (:meth:`Session.replies`): stop iterating as soon as one answer verifies.

    Raises:
        ClosedError: the session is closed.
        TransportError: Zenoh refused the query.
    """
    for reply in session.replies(selector, payload=payload, timeout=timeout):
        yield reply.payload
