"""One-time enrollment tokens (generation, storage, verify-and-consume).

The operator runs ``skyseal keys enroll-token NAME --role ROLE`` and hands the
token string to the new node out of band. The string is::

    sks1-<base32(token id (16 bytes) ‖ secret (32 bytes)), lower case, no padding>-<pin>

where ``pin`` is the first 16 bytes, hex, of SHA-256 over the authority
certificate's DER: the node learns which authority to trust from the token
itself. The authority stores only a :class:`TokenRecord`: the id, a verifier
``SHA-256("skyseal/v1/enroll-verifier" ‖ 0x00 ‖ id ‖ secret)``, name, role,
creation and expiry time and a used flag, never the secret. A secret of 256
random bits needs no slow hash.

Both sides can derive the token's MAC key (:attr:`EnrollmentToken.mac_key`,
:attr:`TokenRecord.mac_key`)::

    K = HMAC-SHA256(key = verifier, msg = "skyseal/v1/enroll-mac" ‖ 0x00 ‖ id)

The enrollment protocol (docs/keyservice.md) proves possession of the token
with ``K`` without sending the secret. ``K`` is derived one way from the
verifier, and the verifier one way from the secret: a leaked record does not
reveal the secret, but it does let its reader produce proofs for that token
until it is used or expires (records are 0600 next to the authority key).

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
import hashlib
import hmac
import json
import os
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Final, Protocol

from skyseal.crypto import Random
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
_VERIFIER_LABEL: Final = b"skyseal/v1/enroll-verifier\x00"
_MAC_LABEL: Final = b"skyseal/v1/enroll-mac\x00"

ProofCheck = Callable[["TokenRecord"], bool]
"""``proof_check(record)``: does the enrolling node's proof hold for this record?"""


def _verifier(token_id: bytes, secret: bytes) -> bytes:
    return hashlib.sha256(_VERIFIER_LABEL + token_id + secret).digest()


def _mac_key(token_id: bytes, verifier: bytes) -> bytes:
    return hmac.new(verifier, _MAC_LABEL + token_id, hashlib.sha256).digest()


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
    def mac_key(self) -> bytes:
        """The token's 32-byte enrollment MAC key (a secret; see the module docstring)."""
        return _mac_key(self.token_id, _verifier(self.token_id, self.secret))


@dataclass(frozen=True, slots=True, kw_only=True)
class TokenRecord:
    """What the authority keeps about a token: never the secret.

    Attributes:
        token_id: 16-byte id.
        verifier: SHA-256 over label, id and secret.
        name: the node name the token enrolls.
        role: the role it gets.
        created_at: when the token was made.
        expires_at: after this the token is refused.
        used: consumed already.
    """

    token_id: bytes
    verifier: bytes = field(repr=False)
    name: str
    role: str
    created_at: dt.datetime
    expires_at: dt.datetime
    used: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.token_id, bytes) or len(self.token_id) != _ID_LEN:
            raise KeyringValueError("token id must be 16 bytes")
        if not isinstance(self.verifier, bytes) or len(self.verifier) != 32:
            raise KeyringValueError("token verifier must be 32 bytes")
        validate_name(self.name)
        validate_role(self.role)

    @property
    def id_hex(self) -> str:
        """The token id, hex."""
        return self.token_id.hex()

    @property
    def mac_key(self) -> bytes:
        """The token's 32-byte enrollment MAC key, derived from the verifier (a secret)."""
        return _mac_key(self.token_id, self.verifier)

    def check_secret(self, secret: bytes) -> bool:
        """Whether ``secret`` is this token's secret (constant-time comparison)."""
        return hmac.compare_digest(_verifier(self.token_id, bytes(secret)), self.verifier)

    def expired(self, now: dt.datetime) -> bool:
        """Whether the token has expired at ``now``."""
        return now >= self.expires_at

    def to_json(self) -> bytes:
        """A JSON encoding for storage."""
        doc = {
            "id": self.token_id.hex(),
            "verifier": self.verifier.hex(),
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
            EnrollmentError: not a token record.
        """
        try:
            doc = json.loads(data)
            return cls(
                token_id=bytes.fromhex(doc["id"]),
                verifier=bytes.fromhex(doc["verifier"]),
                name=doc["name"],
                role=doc["role"],
                created_at=from_us(int(doc["created_us"])),
                expires_at=from_us(int(doc["expires_us"])),
                used=bool(doc["used"]),
            )
        except (ValueError, KeyError, TypeError):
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
        token_id=token.token_id, verifier=_verifier(token.token_id, token.secret), name=name,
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
