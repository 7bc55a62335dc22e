"""Errors of :mod:`skyseal.transport`.

::

    SkysealError
    └── TransportError             anything Zenoh refused, translated in one place
        ├── TransportConfigError   bad configuration or key expression (also ValueError)
        │   └── NoTrustSourceError a node that would not learn revocations (no key service)
        ├── ConnectError           no link could be opened (endpoint down, TLS refused, port busy)
        ├── ClosedError            the session or entity was already closed
        ├── NoRecipientsError      the policy leaves a publisher nobody to encrypt for
        └── KeyServiceError        a key-service exchange failed
            ├── NoReplyError             no key service answered in time
            ├── PinMismatchError         the answering authority is not the pinned one
            ├── BadReplyError            a reply failed verification
            └── EnrollmentRefusedError   the service refused (defined with its status enum
                                         in ``_ksproto``)

Zenoh raises one exception type (``zenoh.ZError``) for nearly everything; the
adapter (:func:`translate`) maps it by message, and nothing from Zenoh leaves
this package untranslated.
"""

from __future__ import annotations

from skyseal.errors import SkysealError

__all__ = [
    "BadReplyError",
    "ClosedError",
    "ConnectError",
    "KeyServiceError",
    "NoRecipientsError",
    "NoReplyError",
    "NoTrustSourceError",
    "PinMismatchError",
    "TransportConfigError",
    "TransportError",
]


class TransportError(SkysealError):
    """Zenoh could not do what was asked."""


class TransportConfigError(ValueError, TransportError):
    """A configuration value or key expression Zenoh does not accept."""


class NoTrustSourceError(TransportConfigError):
    """A :class:`~skyseal.transport.SecureNode` has no trust source: it would never learn a
    revocation or a policy change (no key service answered, or nothing to sync into), and
    the caller did not opt out with ``NodeOptions(static_trust=True)``."""


class ConnectError(TransportError):
    """No link could be opened: endpoint unreachable or TLS handshake refused."""


class ClosedError(TransportError):
    """The session, publisher or subscriber is closed."""


class NoRecipientsError(TransportError):
    """The policy names no trusted, valid subscriber with an encryption key for this key."""


class KeyServiceError(TransportError):
    """A key-service exchange failed (enrollment, certificate fetch)."""


class NoReplyError(KeyServiceError):
    """No key service answered in time."""


class PinMismatchError(KeyServiceError):
    """The answering authority is not the one the enrollment token pins."""


class BadReplyError(KeyServiceError):
    """A reply failed verification (bad MAC, bad certificate, not for this node)."""
