"""Errors of :mod:`skyseal.transport`.

::

    SkysealError
    └── TransportError             anything Zenoh refused, translated in one place
        ├── TransportConfigError   bad configuration or key expression (also ValueError)
        ├── ConnectError           no link could be opened (endpoint down, TLS refused)
        └── ClosedError            the session or entity was already closed

Zenoh raises one exception type (``zenoh.ZError``) for nearly everything; the
adapter (:func:`translate`) maps it by message, and nothing from Zenoh leaves
this package untranslated.
"""

from __future__ import annotations

from skyseal.errors import SkysealError

__all__ = ["ClosedError", "ConnectError", "TransportConfigError", "TransportError"]


class TransportError(SkysealError):
    """Zenoh could not do what was asked."""


class TransportConfigError(ValueError, TransportError):
    """A configuration value or key expression Zenoh does not accept."""


class ConnectError(TransportError):
    """No link could be opened: endpoint unreachable or TLS handshake refused."""


class ClosedError(TransportError):
    """The session, publisher or subscriber is closed."""
