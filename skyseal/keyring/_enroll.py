"""One-time enrollment tokens (generation, storage, verify-and-consume).

The operator runs ``skyseal keys enroll-token NAME --role ROLE`` and hands the
token string to the new node out of band. The string is::

    sks1-<base32(token id (16 bytes) ‖ secret (32 bytes)), lower case, no padding>-<pin>

where ``pin`` is the first 16 bytes, hex, of SHA-256 over the authority
certificate's DER: the node learns which authority to trust from the token
itself.

**The proof key.** Id and secret determine an Ed25519 key pair, the token's
*proof key* (:attr:`EnrollmentToken.proof_key`)::

    seed = HKDF-SHA256(ikm = id ‖ secret, salt = "" , info = "skyseal/v2/enroll-key" ‖ 0x00,
                       length = 32)
    proof key = the Ed25519 private key with that 32-byte seed (RFC 8032 §5.1.5)

The authority stores only a :class:`TokenRecord`: the id, the proof key's
*public* half (32 bytes, RFC 8032 encoding), name, role, creation and expiry
time and a used flag; never the secret, nor anything from which a proof can
be made. The enrolling node signs its request with the private half
(docs/keyservice.md, "Enrollment"); the service checks the signature with
the record's public key (:attr:`TokenRecord.verify_key`). A leaked record
therefore lets its reader do nothing but check proofs: it cannot enroll. A
secret of 256 random bits needs no slow hash, so a record gives no offline
guessing attack either.

Records of the first format (a ``verifier`` from which the old MAC key was
derived, so whoever read one could enroll) are refused with an
:class:`EnrollmentError` that says so: such a record is as good as the token. There
is no migration (the public key needs the secret, which the authority never
had): delete the record and issue a new token.

:meth:`TokenBook.consume` checks the record is unused and unexpired, runs the
caller's proof check (the enrollment protocol decides what the proof is;
:meth:`TokenRecord.check_secret` compares a presented secret in constant time),
and only then marks the record used, atomically: of two concurrent consumers
with valid proofs exactly one succeeds. A failed proof does not burn the token.
"""

from __future__ import annotations

import base64
import dataclasses
import datetime as dt
import hmac
import json
import os
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Final, Protocol

from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric import ed25519
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

from skyseal.crypto import Random, SigningKey, VerifyKey
from skyseal.keyring._certs import AuthorityCertificate
from skyseal.keyring._common import from_us, resolve_now, to_us, validate_name, validate_role
from skyseal.keyring.errors import EnrollmentError, KeyringValueError

__all__ = [
    "DEFAULT_TOKEN_TTL",
    "EnrollmentToken",
    "MemoryTokenBook",
    "ProofCheck",
    "TokenBook",
    "TokenRecord",
    "new_token",
]

DEFAULT_TOKEN_TTL: Final = dt.timedelta(minutes=10)
_PREFIX: Final = "sks1"
_ID_LEN: Final = 16
_SECRET_LEN: Final = 32
_PIN_HEX: Final = 32
_PROOF_KEY_LEN: Final = 32
_KEY_INFO: Final = b"skyseal/v2/enroll-key\x00"

ProofCheck = Callable[["TokenRecord"], bool]
"""``proof_check(record)``: does the enrolling node's proof hold for this record?"""


def _proof_key(token_id: bytes, secret: bytes) -> SigningKey:
    seed = HKDF(algorithm=hashes.SHA256(), length=32, salt=None,
                info=_KEY_INFO).derive(token_id + secret)
    return SigningKey(ed25519.Ed25519PrivateKey.from_private_bytes(seed))


def _raw_public(key: SigningKey) -> bytes:
    public = key.public().crypto_key
    assert isinstance(public, ed25519.Ed25519PublicKey)
    return public.public_bytes_raw()


def _verify_key(raw: bytes) -> VerifyKey:
    """The Ed25519 public key ``raw`` (32 bytes).

    Raises:
        KeyringValueError: not 32 bytes, or not a valid encoding.
    """
    if not isinstance(raw, bytes) or len(raw) != _PROOF_KEY_LEN:
        raise KeyringValueError("token proof key must be 32 bytes")
    try:
        return VerifyKey(ed25519.Ed25519PublicKey.from_public_bytes(raw))
    except ValueError:
        raise KeyringValueError("token proof key is not an Ed25519 public key") from None


@dataclass(frozen=True, slots=True, kw_only=True)
class EnrollmentToken:
    """The token the node holds: id, secret and the authority pin.

    ``repr`` never shows the secret; :meth:`to_string` does (it is the token).
    """

    token_id: bytes
    secret: bytes = field(repr=False)
    authority_pin: str

    def __post_init__(self) -> None:
        if not isinstance(self.token_id, bytes) or len(self.token_id) != _ID_LEN:
            raise KeyringValueError("token id must be 16 bytes")
        if not isinstance(self.secret, bytes) or len(self.secret) != _SECRET_LEN:
            raise KeyringValueError("token secret must be 32 bytes")
        pin = self.authority_pin
        if not isinstance(pin, str) or len(pin) != _PIN_HEX or pin.strip("0123456789abcdef"):
            raise KeyringValueError("authority pin must be 32 lower-case hex digits")

    @classmethod
    def parse(cls, text: str) -> EnrollmentToken:
        """Parse a token string.

        Raises:
            EnrollmentError: not a ``sks1-…`` token.
        """
        parts = text.strip().split("-")
        if len(parts) != 3 or parts[0] != _PREFIX:
            raise EnrollmentError("not a skyseal enrollment token (expected sks1-...-...)")
        b32 = parts[1].upper()
        try:
            raw = base64.b32decode(b32 + "=" * (-len(b32) % 8))
        except ValueError:
            raise EnrollmentError("enrollment token is corrupt (bad base32)") from None
        if len(raw) != _ID_LEN + _SECRET_LEN:
            raise EnrollmentError("enrollment token is corrupt (wrong length)")
        try:
            return cls(token_id=raw[:_ID_LEN], secret=raw[_ID_LEN:], authority_pin=parts[2].lower())
        except KeyringValueError:
            raise EnrollmentError("enrollment token is corrupt (bad authority pin)") from None

    def to_string(self) -> str:
        """The token string (a secret: show it once, to the operator)."""
        b32 = base64.b32encode(self.token_id + self.secret).decode().rstrip("=").lower()
        return f"{_PREFIX}-{b32}-{self.authority_pin}"

    @property
    def id_hex(self) -> str:
        """The token id, hex (public: it names the record)."""
        return self.token_id.hex()

    def pins(self, authority: AuthorityCertificate) -> bool:
        """Whether this token was made by (and so pins) ``authority``."""
        return hmac.compare_digest(self.authority_pin, authority.pin)

    @property
    def proof_key(self) -> SigningKey:
        """The token's Ed25519 proof key (a secret; see the module docstring)."""
        return _proof_key(self.token_id, self.secret)

    @property
    def proof_public(self) -> bytes:
        """The proof key's public half, 32 bytes: what the record holds."""
        return _raw_public(self.proof_key)


@dataclass(frozen=True, slots=True, kw_only=True)
class TokenRecord:
    """What the authority keeps about a token: never the secret, nothing that makes a proof.

    Attributes:
        token_id: 16-byte id.
        proof_public: the token's Ed25519 proof key, public half (32 bytes).
        name: the node name the token enrolls.
        role: the role it gets.
        created_at: when the token was made.
        expires_at: after this the token is refused.
        used: consumed already.
    """

    token_id: bytes
    proof_public: bytes
    name: str
    role: str
    created_at: dt.datetime
    expires_at: dt.datetime
    used: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.token_id, bytes) or len(self.token_id) != _ID_LEN:
            raise KeyringValueError("token id must be 16 bytes")
        _verify_key(self.proof_public)
        validate_name(self.name)
        validate_role(self.role)

    @property
    def id_hex(self) -> str:
        """The token id, hex."""
        return self.token_id.hex()

    @property
    def verify_key(self) -> VerifyKey:
        """The proof key's public half as a :class:`skyseal.crypto.VerifyKey` (a new object)."""
        return _verify_key(self.proof_public)

    def check_secret(self, secret: bytes) -> bool:
        """Whether ``secret`` is this token's secret (constant-time comparison)."""
        if not isinstance(secret, bytes | bytearray | memoryview) or len(secret) != _SECRET_LEN:
            return False
        got = _raw_public(_proof_key(self.token_id, bytes(secret)))
        return hmac.compare_digest(got, self.proof_public)

    def expired(self, now: dt.datetime) -> bool:
        """Whether the token has expired at ``now``."""
        return now >= self.expires_at

    def to_json(self) -> bytes:
        """A JSON encoding for storage."""
        doc = {
            "id": self.token_id.hex(),
            "proof_public": self.proof_public.hex(),
            "name": self.name,
            "role": self.role,
            "created_us": to_us(self.created_at),
            "expires_us": to_us(self.expires_at),
            "used": self.used,
        }
        return json.dumps(doc, sort_keys=True, indent=1).encode() + b"\n"

    @classmethod
    def from_json(cls, data: bytes) -> TokenRecord:
        """Decode :meth:`to_json`.

        Raises:
            EnrollmentError: not a token record, or one of the first format (with a
                ``verifier``; the message says to issue a new token).
        """
        try:
            doc = json.loads(data)
            if isinstance(doc, dict) and "verifier" in doc:
                ident = str(doc.get("id", "?"))[:32]
                raise EnrollmentError(
                    f"enrollment token record {ident} has the old format (a verifier from "
                    "which proofs could be made: the record is as good as the token); it is "
                    "refused: delete it and issue a new token (skyseal keys enroll-token)"
                )
            return cls(
                token_id=bytes.fromhex(doc["id"]),
                proof_public=bytes.fromhex(doc["proof_public"]),
                name=doc["name"],
                role=doc["role"],
                created_at=from_us(int(doc["created_us"])),
                expires_at=from_us(int(doc["expires_us"])),
                used=bool(doc["used"]),
            )
        except (ValueError, KeyError, TypeError, AttributeError):
            raise EnrollmentError("corrupt enrollment token record") from None


def new_token(
    *,
    name: str,
    role: str,
    authority: AuthorityCertificate,
    ttl: dt.timedelta = DEFAULT_TOKEN_TTL,
    now: dt.datetime | None = None,
    rng: Random | None = None,
) -> tuple[EnrollmentToken, TokenRecord]:
    """A fresh one-time token for ``name``/``role`` and the record the authority keeps.

    Raises:
        KeyringValueError: bad name, role or ttl.
    """
    validate_name(name)
    validate_role(role)
    if not isinstance(ttl, dt.timedelta) or ttl <= dt.timedelta(0):
        raise KeyringValueError("token ttl must be a positive timedelta")
    when = resolve_now(now)
    raw = (rng or os.urandom)(_ID_LEN + _SECRET_LEN)
    token = EnrollmentToken(token_id=raw[:_ID_LEN], secret=raw[_ID_LEN:],
                            authority_pin=authority.pin)
    record = TokenRecord(
        token_id=token.token_id, proof_public=token.proof_public, name=name,
        role=role, created_at=when, expires_at=when + ttl,
    )
    return token, record


def _check(record: TokenRecord | None, proof_check: ProofCheck, now: dt.datetime) -> TokenRecord:
    if record is None:
        raise EnrollmentError("unknown enrollment token")
    if record.used:
        raise EnrollmentError(f"enrollment token {record.id_hex} was already used")
    if record.expired(now):
        raise EnrollmentError(f"enrollment token {record.id_hex} expired at "
                              f"{record.expires_at.isoformat()}")
    if not proof_check(record):
        raise EnrollmentError(f"enrollment proof for token {record.id_hex} is invalid")
    return record


class TokenBook(Protocol):
    """Where an authority keeps token records (memory or the keystore)."""

    def add(self, record: TokenRecord) -> None:
        """Store a new record."""

    def get(self, token_id: bytes) -> TokenRecord | None:
        """The record with this id, or ``None``."""

    def records(self) -> Iterator[TokenRecord]:
        """All records."""

    def consume(self, token_id: bytes, proof_check: ProofCheck, *,
                now: dt.datetime | None = None) -> TokenRecord:
        """Verify a proof and use the token up; returns the (now used) record."""


class MemoryTokenBook:
    """Token records in memory (tests, the in-process :class:`skyseal.keyring.Fleet`)."""

    __slots__ = ("_lock", "_records")

    def __init__(self) -> None:
        """An empty book."""
        self._lock = threading.Lock()
        self._records: dict[bytes, TokenRecord] = {}

    def add(self, record: TokenRecord) -> None:
        """Store a new record.

        Raises:
            KeyringValueError: a record with this id exists.
        """
        with self._lock:
            if record.token_id in self._records:
                raise KeyringValueError(f"token {record.id_hex} exists already")
            self._records[record.token_id] = record

    def get(self, token_id: bytes) -> TokenRecord | None:
        """The record with this id, or ``None``."""
        return self._records.get(bytes(token_id))

    def records(self) -> Iterator[TokenRecord]:
        """All records, oldest first."""
        return iter(sorted(self._records.values(),
                           key=lambda r: (r.created_at, r.name, r.token_id)))

    def consume(self, token_id: bytes, proof_check: ProofCheck, *,
                now: dt.datetime | None = None) -> TokenRecord:
        """Verify-and-consume: unused, unexpired, proof holds; then mark used.

        Args:
            token_id: the id the node presents.
            proof_check: called with the record; ``True`` when the node's proof holds.
            now: the time to check expiry at (default: now).

        Returns:
            The record, marked used: its ``name`` and ``role`` are what to issue.

        Raises:
            EnrollmentError: unknown, used, expired, or the proof fails.
        """
        when = resolve_now(now)
        with self._lock:
            record = _check(self._records.get(bytes(token_id)), proof_check, when)
            used = dataclasses.replace(record, used=True)
            self._records[record.token_id] = used
            return used
