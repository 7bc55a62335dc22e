"""Zenoh transport of envelopes: sessions, secure publish/subscribe, key service.

- :class:`Session` / :class:`SessionConfig`: a Zenoh session (peer, client or
  router), errors translated (:mod:`skyseal.transport.errors`).
- :class:`SecureNode`: seals every sample it publishes and verifies every one it
  receives (docs/transport.md); stream keys recovered without human action.
- :class:`KeyService` / :class:`TrustSync`: certificates, policy and revocation
  served and kept current over Zenoh; :func:`enroll` onboards a new node with a
  one-time token (docs/keyservice.md).
- :class:`Router`: a Zenoh router with mTLS and access control (docs/zenoh-hardening.md).

The only subpackage besides the CLI that imports :mod:`zenoh`.
"""

from skyseal.transport._config import (
    Mode,
    SessionConfig,
    TlsConfig,
    endpoint_host,
    is_loopback,
)
from skyseal.transport._enrollment import Enrollment, enroll
from skyseal.transport._keyservice import KeyService, KeyServiceEvent
from skyseal.transport._ksproto import KE_PREFIX, EnrollmentRefusedError, EnrollStatus
from skyseal.transport._metrics import COUNTERS, Metrics
from skyseal.transport._node import (
    Message,
    NodeOptions,
    SecureNode,
    SecureSubscriber,
    Stamps,
    SteadyClock,
)
from skyseal.transport._publisher import (
    ALERTS_PREFIX,
    KEY_PREFIX,
    METRICS_PREFIX,
    SecurePublisher,
    alerts_keyexpr,
    key_keyexpr,
    metrics_keyexpr,
)
from skyseal.transport._router import Router
from skyseal.transport._session import PRIORITIES, Publisher, Query, Reply, Session
from skyseal.transport._trustsync import TrustSync
from skyseal.transport.errors import (
    BadReplyError,
    ClosedError,
    ConnectError,
    KeyServiceError,
    NoRecipientsError,
    NoReplyError,
    NoTrustSourceError,
    PinMismatchError,
    TransportConfigError,
    TransportError,
)

__all__ = [
    "ALERTS_PREFIX",
    "COUNTERS",
    "KEY_PREFIX",
    "KE_PREFIX",
    "METRICS_PREFIX",
    "PRIORITIES",
    "BadReplyError",
    "ClosedError",
    "ConnectError",
    "EnrollStatus",
    "Enrollment",
    "EnrollmentRefusedError",
    "KeyService",
    "KeyServiceError",
    "KeyServiceEvent",
    "Message",
    "Metrics",
    "Mode",
    "NoRecipientsError",
    "NoReplyError",
    "NoTrustSourceError",
    "NodeOptions",
    "PinMismatchError",
    "Publisher",
    "Query",
    "Reply",
    "Router",
    "SecureNode",
    "SecurePublisher",
    "SecureSubscriber",
    "Session",
    "SessionConfig",
    "Stamps",
    "SteadyClock",
    "TlsConfig",
    "TransportConfigError",
    "TransportError",
    "TrustSync",
    "alerts_keyexpr",
    "endpoint_host",
    "enroll",
    "is_loopback",
    "key_keyexpr",
    "metrics_keyexpr",
]
