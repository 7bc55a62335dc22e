"""The one place that imports :mod:`zenoh` and translates its exceptions.

Everything Zenoh-typed (``Any`` from the extension module) stays inside this
adapter and :mod:`skyseal.transport._session`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import zenoh

from skyseal.transport.errors import (
    ClosedError,
    ConnectError,
    TransportConfigError,
    TransportError,
)

__all__ = ["translate", "translating", "zenoh"]

_CONNECT = ("Unable to connect", "Timeout", "No peer specified", "Address already in use",
            "Can not create a new TCP listener")
_CLOSED = ("session closed", "Undeclared", "closed")
_CONFIG = ("Invalid Key Expr", "unknown key", "unknown variant", "Json5", "invalid socket",
           "forbidden", "canon-form", "may only be preceded", "Missing TLS", "Invalid TLS",
           "not supported", "No such file", "does not exist", "does not intersect",
           "Access control")


def translate(exc: BaseException) -> TransportError:
    """The skyseal error for an exception raised by Zenoh."""
    text = str(exc)
    if isinstance(exc, TypeError | ValueError):
        return TransportConfigError(f"zenoh: {text}")
    if any(k in text for k in _CONNECT):
        return ConnectError(f"zenoh: {text}")
    if any(k in text for k in _CLOSED):
        return ClosedError(f"zenoh: {text}")
    if any(k in text for k in _CONFIG):
        return TransportConfigError(f"zenoh: {text}")
    return TransportError(f"zenoh: {text}")


@contextlib.contextmanager
def translating() -> Iterator[None]:
    """Run a block of Zenoh calls; re-raise anything Zenoh raised as a :class:`TransportError`."""
    try:
        yield
    except (zenoh.ZError, TypeError, ValueError) as exc:
        raise translate(exc) from exc
