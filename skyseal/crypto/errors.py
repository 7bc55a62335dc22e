"""Errors of :mod:`skyseal.crypto`.

::

    SkysealError
    ├── Rejected              anything a peer can cause on receive; one ``reason``
    ├── EnvelopeValueError    the caller passed a bad argument (also ValueError)
    └── KeyFormatError        key bytes that cannot be loaded (also ValueError)

``Rejected`` deliberately carries nothing but its reason: no header bytes, no
payload, no key material, and the same message for every envelope that fails
the same way, so rejections cannot serve as an oracle.
"""

from __future__ import annotations

import enum

from skyseal.errors import SkysealError

__all__ = ["EnvelopeValueError", "KeyFormatError", "Reason", "Rejected"]


class Reason(enum.StrEnum):
    """Why an envelope was rejected; the order of the receive checks is in the spec."""

    TOO_LARGE = "too_large"
    MALFORMED = "malformed"
    UNSUPPORTED_VERSION = "unsupported_version"
    UNSUPPORTED_SUITE = "unsupported_suite"
    WRONG_KEYEXPR = "wrong_keyexpr"
    WRONG_CONTENT_TYPE = "wrong_content_type"
    UNKNOWN_SENDER = "unknown_sender"
    REVOKED = "revoked"
    EXPIRED = "expired"
    WRONG_RECIPIENT = "wrong_recipient"
    STALE = "stale"
    LATE = "late"
    REPLAYED = "replayed"
    NOT_AUTHORIZED = "not_authorized"
    BAD_SIGNATURE = "bad_signature"
    UNKNOWN_KEY = "unknown_key"
    DECRYPT_FAILED = "decrypt_failed"


class Rejected(SkysealError):
    """An envelope was refused. ``reason`` says why; nothing else is exposed."""

    __slots__ = ("reason",)

    def __init__(self, reason: Reason) -> None:
        super().__init__(f"envelope rejected: {reason.value}")
        self.reason = reason

    def __reduce__(self) -> tuple[type[Rejected], tuple[Reason]]:
        return (Rejected, (self.reason,))


class EnvelopeValueError(ValueError, SkysealError):
    """The caller passed an argument the envelope format cannot carry."""


class KeyFormatError(ValueError, SkysealError):
    """Key bytes are not a key of the expected suite family or encoding."""
