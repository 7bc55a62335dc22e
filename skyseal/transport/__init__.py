"""Zenoh transport of envelopes: sessions, secure publishers and subscribers.

The only subpackage besides the CLI that imports :mod:`zenoh`; every Zenoh
exception is translated into :mod:`skyseal.transport.errors`.
"""

from skyseal.transport._config import Mode, SessionConfig, TlsConfig
from skyseal.transport._router import Router
from skyseal.transport._session import Publisher, Query, Reply, Session
from skyseal.transport.errors import ClosedError, ConnectError, TransportConfigError, TransportError

__all__ = [
    "ClosedError",
    "ConnectError",
    "Mode",
    "Publisher",
    "Query",
    "Reply",
    "Router",
    "Session",
    "SessionConfig",
    "TlsConfig",
    "TransportConfigError",
    "TransportError",
]
