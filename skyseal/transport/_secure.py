"""Secure publish/subscribe over a :class:`~skyseal.transport.Session`: envelopes on the wire.

A :class:`SecureNode` is one fleet member on one Zenoh session. Its
:class:`SecurePublisher` objects seal every payload into an envelope v1
(``skyseal.crypto.Sender``, one per exact key expression) and serve key
recovery on ``@skyseal/key/<sender id>/<keyexpr>``. Its
:class:`SecureSubscriber` objects hand what Zenoh delivers to the node's one
worker thread, which opens it with the node's one
:class:`~skyseal.crypto.Receiver` and delivers a :class:`Message`.

Threads (all the node's own, named ``skyseal-*-<node name>``):

* Zenoh's callback threads only append ``(keyexpr, bytes)`` to a bounded
  per-subscription queue (drop and count ``overflow`` when full). They never
  block and never call Zenoh.
* the **worker** opens envelopes, holds samples whose key or sender is not
  known yet, and runs handlers. It never waits on the network.
* the **recovery** thread sends key queries and calls ``on_unknown_sender``,
  one at a time, and posts the results back to the worker.
* the **ticker** publishes alerts (rate-limited) and periodic metrics, and
  re-resolves every publisher's recipients when the trust or policy store
  changed (a revoked recipient's stream key is rotated even if nothing is put).

Trust: unless told ``NodeOptions(static_trust=True)``, a node follows its key
service through a :class:`~skyseal.transport.TrustSync` (its own, or the
caller's via ``trust_sync=``) and refuses to start when none answers
(:class:`~skyseal.transport.NoTrustSourceError`).

The key expressions, formats and rates are in docs/transport.md.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sized
from dataclasses import dataclass, field, fields
from types import TracebackType
from typing import Any, Final, Protocol, runtime_checkable

from skyseal.crypto import (
    Authorizer,
    Clock,
    EncryptionKey,
    EnvelopeValueError,
    Opened,
    Peer,
    Reason,
    Receiver,
    Rejected,
    Sender,
    Suite,
    TrustStore,
    suite_by_name,
)
from skyseal.keyring import (
    FleetTrust,
    KeyringValueError,
    NodeIdentity,
    PolicyAuthorizer,
    PolicyStore,
    matches,
    validate_key,
    validate_keyexpr,
)
from skyseal.transport._fanout import FanOut
from skyseal.transport._hold import Held, HoldBook
from skyseal.transport._ksproto import iter_replies
from skyseal.transport._metrics import AlertBuffer, Metrics
from skyseal.transport._session import Publisher, Query, Session
from skyseal.transport._trustsync import TrustSync
from skyseal.transport.errors import (
    ClosedError,
    NoRecipientsError,
    NoTrustSourceError,
    TransportConfigError,
    TransportError,
)

__all__ = [
    "ALERTS_PREFIX",
    "KEY_PREFIX",
    "METRICS_PREFIX",
    "Message",
    "NoRecipientsError",
    "NodeOptions",
    "SecureNode",
    "SecurePublisher",
    "SecureSubscriber",
    "alerts_keyexpr",
    "key_keyexpr",
    "metrics_keyexpr",
]

_log = logging.getLogger("skyseal.transport")

KEY_PREFIX: Final = "@skyseal/key"
"""Key recovery: ``@skyseal/key/<sender id hex>/<keyexpr>`` (a queryable per publisher)."""
ALERTS_PREFIX: Final = "@skyseal/alerts"
"""Alerts: ``@skyseal/alerts/<node name>``, JSON sealed for the readers the policy grants."""
METRICS_PREFIX: Final = "@skyseal/metrics"
"""Metrics: ``@skyseal/metrics/<node name>``, JSON sealed for the readers the policy grants."""

_JSON: Final = "application/json"
_MAGIC: Final = b"SKSL"
_KEY_REPLY_CACHE_S: Final = 0.1     # one KEY envelope answers every query for this long
_MAX_KEY_REPLIES: Final = 16        # replies to one key query that are opened
_RECIPIENTS_REFRESH_S: Final = 1.0  # full re-resolution of recipients at least this often
_RECOVERY_BACKLOG: Final = 64       # pending key queries and look-ups
_TICK_S: Final = 0.1
_JOIN_S: Final = 2.0
_MATCH_CACHE: Final = 1024
_IN_PLACE: Final = 16 * 1024  # payloads from this size are sealed into a reused buffer

UnknownSenderHook = Callable[[bytes], bool]
"""``on_unknown_sender(sender_id) -> bool``: make the trust store know ``sender_id``
(e.g. fetch its certificate); ``True`` if it now does."""

Handler = Callable[["Message"], None]
"""A subscription callback; runs on the node's worker thread, or for an ``inline``
subscription on Zenoh's callback thread; never on two threads at once."""


def key_keyexpr(sender_id: bytes, keyexpr: str) -> str:
    """The key-recovery key expression of ``sender_id``'s stream on ``keyexpr``."""
    return f"{KEY_PREFIX}/{bytes(sender_id).hex()}/{keyexpr}"


def alerts_keyexpr(name: str) -> str:
    """Where the node called ``name`` publishes its alerts."""
    return f"{ALERTS_PREFIX}/{name}"


def metrics_keyexpr(name: str) -> str:
    """Where the node called ``name`` publishes its metrics."""
    return f"{METRICS_PREFIX}/{name}"


def _sender_id_of(data: bytes) -> bytes | None:
    """The (unauthenticated) sender id of an envelope's fixed header (envelope-v1 §2.1)."""
    if len(data) < 24 or data[:4] != _MAGIC or data[4] != 1:
        return None
    return bytes(data[8:24])


def _wall_clock() -> int:
    return time.time_ns() // 1000


def _check_ctype(content_type: object) -> str:
    if not isinstance(content_type, str):
        raise TransportConfigError("content_type must be a str")
    raw = content_type.encode("utf-8")
    if len(raw) > 255 or any(b < 0x20 or b > 0x7E for b in raw):
        raise TransportConfigError("content_type must be printable ASCII of at most 255 bytes")
    return content_type


@dataclass(frozen=True, slots=True, kw_only=True)
class Message:
    """A verified, fresh, authorized and decrypted sample.

    Attributes:
        payload: the plaintext (never in ``repr``).
        keyexpr: the key expression it was published on.
        sender: the sender's node name (from its certificate).
        role: the sender's role.
        sender_id: the sender's 16-byte id.
        seq: sequence number in the sender's stream epoch.
        epoch: the sender's stream epoch.
        timestamp_us: the sender's timestamp, µs since the Unix epoch.
        content_type: the content type bound into the envelope.
        suite: the suite name (``ed25519``, ``ed25519-signed``, ...).
    """

    payload: bytes = field(repr=False)
    keyexpr: str
    sender: str
    role: str
    sender_id: bytes
    seq: int
    epoch: int
    timestamp_us: int
    content_type: str
    suite: str

    @classmethod
    def _from(cls, opened: Opened) -> Message:
        return cls(payload=opened.payload, keyexpr=opened.keyexpr, sender=opened.sender.name,
                   role=opened.sender.role, sender_id=opened.sender.sender_id, seq=opened.seq,
                   epoch=opened.epoch, timestamp_us=opened.timestamp_us,
                   content_type=opened.content_type, suite=opened.suite.name)


@dataclass(frozen=True, slots=True, kw_only=True)
class NodeOptions:
    """Tunables of a :class:`SecureNode`; the defaults suit a radio link.

    Attributes:
        max_age_seconds: oldest envelope timestamp accepted (receiver ``max_age``).
        max_skew_seconds: furthest future timestamp accepted.
        hold_seconds: how long a sample may wait for its key or sender certificate.
        key_query_timeout: seconds a key-recovery query waits for replies.
        key_query_interval: least seconds between key queries per (sender, keyexpr).
        queue_size: default per-subscription queue (and channel) length.
        alerts: publish alerts on ``@skyseal/alerts/<name>``.
        alert_rate: alerts per second at most (counts aggregate meanwhile).
        metrics_period: seconds between metrics on ``@skyseal/metrics/<name>``; 0 disables.
        static_trust: follow no key service: the trust store, policy and CRL change only
            when the caller changes them, so a revocation published by the key service
            never reaches this node. The explicit opt-out for in-process fleets, tests
            and benches; without it the node needs a trust source (docs/transport.md §1).
        trust_wait_seconds: how long the node waits at start for its key service to
            answer (a policy or CRL) before it refuses to start.
        key_cache_size: unwrapped content keys the receiver keeps, all senders
            together (fair between senders, docs/envelope-v1.md §5); size it for the
            streams the node receives.
    """

    max_age_seconds: float = 2.0
    max_skew_seconds: float = 0.5
    hold_seconds: float = 1.0
    key_query_timeout: float = 0.5
    key_query_interval: float = 0.25
    queue_size: int = 256
    alerts: bool = True
    alert_rate: float = 5.0
    metrics_period: float = 5.0
    static_trust: bool = False
    trust_wait_seconds: float = 5.0
    key_cache_size: int = 1024

    def __post_init__(self) -> None:
        for name in ("max_age_seconds", "max_skew_seconds", "hold_seconds",
                     "key_query_timeout", "key_query_interval", "alert_rate",
                     "trust_wait_seconds"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or value <= 0:
                raise TransportConfigError(f"node option {name} must be a positive number")
        if isinstance(self.queue_size, bool) or not isinstance(self.queue_size, int) \
                or self.queue_size < 1:
            raise TransportConfigError("node option queue_size must be a positive integer")
        if isinstance(self.key_cache_size, bool) or not isinstance(self.key_cache_size, int) \
                or self.key_cache_size < 1:
            raise TransportConfigError("node option key_cache_size must be a positive integer")
        if isinstance(self.metrics_period, bool) or not isinstance(self.metrics_period,
                                                                  int | float) \
                or self.metrics_period < 0:
            raise TransportConfigError("node option metrics_period must be >= 0 (0 disables)")
        if not isinstance(self.alerts, bool):
            raise TransportConfigError("node option alerts must be true or false")
        if not isinstance(self.static_trust, bool):
            raise TransportConfigError("node option static_trust must be true or false")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> NodeOptions:
        """Build from a mapping (e.g. a ``[node]`` TOML table).

        Raises:
            TransportConfigError: an unknown key or a bad value.
        """
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise TransportConfigError(f"node: unknown key {sorted(unknown)[0]!r}")
        return cls(**dict(data))


@runtime_checkable
class _Directory(Protocol):
    """A trust store that can list its peers (``FleetTrust`` can)."""

    def peers(self) -> Iterable[Peer]: ...


# --- the node's work items --------------------------------------------------------


@dataclass(slots=True)
class _Sub:
    """Worker-side state of one subscription."""

    id: int
    keyexpr: str
    content_type: str | None
    suites: tuple[Suite, ...]
    handler: Handler | None
    queue_size: int
    channel: queue.Queue[Any] | None
    inbox: deque[tuple[str, bytes, float]] = field(default_factory=deque)
    overflow: int = 0
    overflow_reported: int = 0
    closed: bool = False
    handle: Any = None  # the session's subscription handle (has close())
    inline: bool = False  # opened and delivered on Zenoh's callback thread
    # inline: the (sender id, keyexpr) streams the worker has samples of (queued,
    # being opened or held); replaced whole by the worker, read by the Zenoh thread
    worker_streams: frozenset[tuple[bytes | None, str]] = frozenset()
    # held while this subscription's handler runs: with ``inline`` the worker and
    # the Zenoh thread could otherwise both be in it (different streams)
    delivering: threading.Lock = field(default_factory=threading.Lock)


@dataclass(frozen=True, slots=True)
class _KeyTask:
    sender_id: bytes
    keyexpr: str


@dataclass(frozen=True, slots=True)
class _SenderTask:
    sender_id: bytes


@dataclass(frozen=True, slots=True)
class _KeyReply:
    sender_id: bytes
    keyexpr: str
    envelopes: tuple[bytes, ...]


@dataclass(frozen=True, slots=True)
class _SenderResult:
    sender_id: bytes
    known: bool


_Item = _KeyReply | _SenderResult | tuple[_Sub, str, bytes, float]

_CLOSED: Final = object()  # wakes channel readers when a subscription closes


class _JsonOut:
    """A node's alerts or metrics on one key: canonical JSON, thread-safe.

    With a policy and a directory of peers (every node the CLI, gateway and
    key service build), the documents are encrypted like any stream, for the
    peers the policy lets subscribe to the key: a router or an eavesdropper
    learns nothing from them (docs/transport.md §6, "What is public"). A node without a
    policy store cannot resolve readers and publishes signed-only.
    """

    __slots__ = ("_keyexpr", "_lock", "_pub", "_secure", "_sender")

    def __init__(self, node: SecureNode, keyexpr: str) -> None:
        self._keyexpr = keyexpr
        self._lock = threading.Lock()
        self._secure: SecurePublisher | None = None
        self._sender: Sender | None = None
        self._pub: Publisher | None = None
        if node._policies is not None and isinstance(node._trust, _Directory):
            # blocking under congestion: an alert is not dropped on this side of the link
            # (it is rate-limited, and only the ticker thread waits)
            self._secure = node.publisher(keyexpr, content_type=_JSON, block=True)
        else:
            suite = suite_by_name(f"{node.identity.family.value}-signed")
            self._sender = Sender(node.identity.signing_key, clock=node.clock, suite=suite)
            self._pub = node.session.publisher(keyexpr, block=True)

    @property
    def encrypted(self) -> bool:
        """Whether documents are sealed for the policy's readers (else signed-only)."""
        return self._secure is not None

    def put_json(self, doc: Mapping[str, Any]) -> bool:
        """Publish one document; ``False`` if the policy lets nobody read this key."""
        body = json.dumps(doc, sort_keys=True, separators=(",", ":")).encode("ascii")
        if self._secure is not None:
            try:
                self._secure.put(body)
            except NoRecipientsError:
                return False
            return True
        assert self._sender is not None
        assert self._pub is not None
        with self._lock:
            envelope = self._sender.seal(body, keyexpr=self._keyexpr, content_type=_JSON)
            self._pub.put(envelope)
        return True

    def close(self) -> None:
        if self._secure is not None:
            self._secure.close()
        if self._pub is not None:
            self._pub.close()


# --- publisher --------------------------------------------------------------------


class SecurePublisher:
    """Seals payloads for one exact key expression; created by :meth:`SecureNode.publisher`.

    Thread-safe. A context manager; :meth:`close` undeclares the Zenoh
    publisher and the key-recovery queryable.
    """

    __slots__ = ("_buffer", "_closed", "_content_type", "_empty", "_fingerprint", "_fixed",
                 "_key_cache", "_lock", "_node", "_pub", "_queryable", "_refresh_at", "_sender",
                 "_sender_options", "_wire", "keyexpr", "suite")

    def __init__(self, node: SecureNode, keyexpr: str, *, content_type: str, suite: Suite,
                 recipients: tuple[EncryptionKey, ...] | None,
                 sender_options: dict[str, Any], block: bool) -> None:
        # Private: use SecureNode.publisher().
        self._node = node
        self.keyexpr = keyexpr
        self.suite = suite
        self._content_type = content_type
        self._fixed = recipients
        self._sender_options = sender_options
        # _lock guards the Sender (shared with the key-query callback on a Zenoh
        # thread); _wire keeps envelopes on the wire in seal order and may wait on
        # Zenoh (block=True), so the Zenoh thread never waits behind a blocked put.
        self._lock = threading.Lock()
        self._wire = threading.Lock()
        self._closed = False
        self._sender: Sender | None = None
        self._empty = False
        self._fingerprint: tuple[int, int, int] | None = None
        self._refresh_at = 0.0
        self._key_cache: tuple[int, int, float, bytes] | None = None
        self._buffer = bytearray()  # large envelopes are built here, under _wire
        if not suite.encrypted or recipients is not None:
            self._sender = self._new_sender(recipients or ())  # fails early on bad options
        self._pub: Publisher = node.session.publisher(keyexpr, block=block)
        self._queryable: Any = None
        if suite.encrypted:
            try:
                self._queryable = node.session.serve(key_keyexpr(node.sender_id, keyexpr),
                                                     self._on_key_query)
            except BaseException:
                self._pub.close()
                raise

    @property
    def content_type(self) -> str:
        """The content type bound into every envelope."""
        return self._content_type

    @property
    def seq(self) -> int:
        """The sequence number of the last envelope (0 before the first)."""
        with self._lock:
            return 0 if self._sender is None else self._sender.seq

    @property
    def recipients(self) -> tuple[EncryptionKey, ...]:
        """The current recipients (resolved at the last put; empty for signed-only)."""
        with self._lock:
            return () if self._sender is None else self._sender.recipients

    def _new_sender(self, recipients: Iterable[EncryptionKey]) -> Sender:
        try:
            return Sender(self._node.identity.signing_key, clock=self._node.clock,
                          suite=self.suite, recipients=recipients, **self._sender_options)
        except EnvelopeValueError as exc:
            raise TransportConfigError(f"publisher on {self.keyexpr!r}: {exc}") from exc

    def _current_sender(self) -> Sender:
        """The sender with an up-to-date recipient set (lock held).

        Fixed recipients are used as given, less any the trust store lists as
        revoked; otherwise they are resolved from the policy.
        """
        if not self.suite.encrypted:
            assert self._sender is not None
            return self._sender
        now = time.monotonic()
        fingerprint = self._node._trust_version()
        if self._sender is None or fingerprint != self._fingerprint or now >= self._refresh_at:
            if self._fixed is not None:
                keys = self._node._unrevoked(self._fixed)
            else:
                keys = self._node._resolve_recipients(self.keyexpr, self.suite)
            self._fingerprint, self._refresh_at = fingerprint, now + _RECIPIENTS_REFRESH_S
            self._empty = not keys
            if keys:
                if self._sender is None:
                    self._sender = self._new_sender(keys)
                elif {k.rcpt_id for k in keys} != {k.rcpt_id for k in self._sender.recipients}:
                    self._sender.set_recipients(keys)  # rotates the content key
                    _log.info("publisher %r: recipients changed (%d), key rotated",
                              self.keyexpr, len(keys))
        if self._empty or self._sender is None:
            raise NoRecipientsError(f"no authorized recipient for {self.keyexpr!r}")
        return self._sender

    def _refresh_recipients(self) -> None:
        """Re-resolve the recipients now, rotating the key if they changed (the ticker)."""
        with self._lock:
            if self._closed or self._sender is None or not self.suite.encrypted:
                return
            with contextlib.suppress(NoRecipientsError):  # the next put raises it
                self._current_sender()

    def put(self, payload: bytes) -> int:
        """Seal and publish ``payload``.

        Args:
            payload: the plaintext (``bytes``, ``bytearray`` or ``memoryview``).

        Returns:
            The envelope's sequence number.

        Raises:
            NoRecipientsError: the policy names no recipient for this key (encrypting suites).
            EnvelopeValueError: ``payload`` is not bytes-like or too large.
            ClosedError: the publisher, node or session is closed.
            TransportError: Zenoh refused the put.
        """
        with self._wire:
            with self._lock:
                if self._closed:
                    raise ClosedError("publisher is closed")
                self._node._check_open()
                sender = self._current_sender()
                envelope: bytes | bytearray
                if isinstance(payload, bytes | bytearray | memoryview) \
                        and len(payload) >= _IN_PLACE:
                    # Built in this publisher's buffer: no intermediate copies, and no
                    # fresh pages to fault in for every frame of a large stream. Zenoh
                    # copies a bytearray before put() returns, so it can be reused.
                    envelope = sender.seal_into(self._buffer, payload, keyexpr=self.keyexpr,
                                                content_type=self._content_type)
                else:
                    envelope = sender.seal(payload, keyexpr=self.keyexpr,
                                           content_type=self._content_type)
                seq = sender.seq
            self._pub.put(envelope)
        self._node.metrics.add("published")
        return seq

    def _key_envelope(self) -> bytes | None:
        with self._lock:
            if self._closed or self._sender is None:
                return None
            sender = self._current_sender()  # never re-key a peer that was just revoked
            now = time.monotonic()
            cached = self._key_cache
            if cached is not None and cached[:2] == (sender.epoch, sender.key_id) \
                    and now - cached[2] < _KEY_REPLY_CACHE_S:
                return cached[3]
            envelope = sender.key_envelope(keyexpr=self.keyexpr,
                                           content_type=self._content_type)
            self._key_cache = (sender.epoch, sender.key_id, now, envelope)
            return envelope

    def _on_key_query(self, query: Query) -> None:
        """Answer a key-recovery query (on a Zenoh thread: no blocking besides the lock).

        A query names its asker (its 16-byte sender id as payload, unauthenticated):
        an asker the trust store lists as revoked is refused, counted and alerted.
        What keeps the key from a revoked node that does not say who it is: the
        reply's key block is wrapped for the current recipients only, which the
        lock-held re-resolution in :meth:`_key_envelope` has just brought up to date.
        """
        try:
            asker = query.payload
            if len(asker) == 16 and self._node._is_revoked(asker):
                self._node._refuse_key(self.keyexpr)
                return
            envelope = self._key_envelope()
            if envelope is not None:
                query.reply(envelope)
                self._node.metrics.add("key_replies")
        except TransportError as exc:  # closed meanwhile, or nobody to encrypt for
            _log.debug("key query on %r not answered: %s", self.keyexpr, type(exc).__name__)
        except Exception as exc:  # noqa: BLE001 - outermost boundary of a Zenoh callback
            self._node.metrics.add("internal_error")
            _log.error("key query on %r failed: %s", self.keyexpr, type(exc).__name__)

    def close(self) -> None:
        """Undeclare the publisher and its queryable (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        if self._queryable is not None:
            self._queryable.close()
        self._pub.close()
        self._node._forget_publisher(self)

    def __enter__(self) -> SecurePublisher:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"SecurePublisher({self.keyexpr!r}, suite={self.suite.name})"


# --- subscriber -------------------------------------------------------------------


class SecureSubscriber:
    """Verified messages on a key expression; created by :meth:`SecureNode.subscriber`.

    With a handler, messages go to it (on the node's worker thread, or Zenoh's
    for an ``inline`` subscription). Without one, read them with :meth:`recv`,
    :meth:`try_recv` or by iterating. A context manager.
    """

    __slots__ = ("_node", "_st")

    def __init__(self, node: SecureNode, st: _Sub) -> None:
        # Private: use SecureNode.subscriber().
        self._node = node
        self._st = st

    @property
    def keyexpr(self) -> str:
        """The subscribed key expression (may contain wildcards)."""
        return self._st.keyexpr

    @property
    def content_type(self) -> str | None:
        """The content type required, or ``None`` for any."""
        return self._st.content_type

    @property
    def suites(self) -> tuple[str, ...]:
        """The suites accepted on this subscription."""
        return tuple(s.name for s in self._st.suites)

    @property
    def overflow(self) -> int:
        """Samples dropped because this subscription's queue or channel was full."""
        return self._st.overflow

    @property
    def closed(self) -> bool:
        """Whether the subscription is closed."""
        return self._st.closed

    def _channel(self) -> queue.Queue[Any]:
        if self._st.channel is None:
            raise TransportConfigError("this subscription has a handler; recv() is not available")
        return self._st.channel

    def recv(self, timeout: float | None = None) -> Message:
        """The next message; waits up to ``timeout`` seconds (``None``: forever).

        Raises:
            TimeoutError: nothing arrived in time.
            ClosedError: the subscription is closed (and drained).
            TransportConfigError: the subscription has a handler.
        """
        channel = self._channel()
        try:
            item = channel.get(timeout=timeout)
        except queue.Empty:
            raise TimeoutError(f"no message on {self._st.keyexpr!r} within {timeout} s") from None
        if item is _CLOSED:
            channel.put(_CLOSED)  # for any other reader
            raise ClosedError("subscription is closed")
        assert isinstance(item, Message)
        return item

    def try_recv(self) -> Message | None:
        """The next message if one is waiting, else ``None``.

        Raises:
            ClosedError: the subscription is closed (and drained).
        """
        channel = self._channel()
        try:
            item = channel.get_nowait()
        except queue.Empty:
            return None
        if item is _CLOSED:
            channel.put(_CLOSED)
            raise ClosedError("subscription is closed")
        assert isinstance(item, Message)
        return item

    def __iter__(self) -> Iterator[Message]:
        """Messages until the subscription is closed."""
        while True:
            try:
                yield self.recv()
            except ClosedError:
                return

    def close(self) -> None:
        """Undeclare the subscription (idempotent); blocked readers get ``ClosedError``."""
        self._node._close_sub(self._st)

    def __enter__(self) -> SecureSubscriber:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"SecureSubscriber({self._st.keyexpr!r})"


# --- node ---------------------------------------------------------------------------


class SecureNode:
    """One fleet member on one Zenoh session: secure publishers and subscribers.

    Args:
        session: the Zenoh session (not closed by the node; close it after the node).
        identity: this node's keys and name.
        trust: who the senders are (e.g. :class:`~skyseal.keyring.FleetTrust`).
        authorize: may a sender publish on a key expression (e.g.
            :class:`~skyseal.keyring.PolicyAuthorizer`).
        policies: the policy store; with a trust store that lists its peers,
            publishers resolve their recipients from it.
        clock: µs since the Unix epoch; default the wall clock.
        suites: suites the node's receiver accepts at all; default both suites
            of the identity's family (encrypting and signed-only).
            Subscriptions accept only the encrypting ones unless given ``suites=``.
        on_unknown_sender: called (on the node's recovery thread, one call at a
            time) with the sender id of an envelope from an unknown sender;
            returns ``True`` once the trust store knows it. Held samples are
            then opened again. Default with a trust source: its
            :meth:`TrustSync.fetch_sender`.
        trust_sync: a :class:`TrustSync` the caller owns (e.g. one that also
            records updates in a keystore) over this node's ``trust`` and
            ``policies``; started if it was not. Default: the node makes its
            own over ``session`` and closes it with itself.
        options: tunables (:class:`NodeOptions`).

    Trust source: the node follows revocations and policy updates from the
    key service unless ``options.static_trust`` is true. It waits up to
    ``options.trust_wait_seconds`` at start for the service's policy or CRL.

    Raises:
        NoTrustSourceError: no key service answered in time, or ``trust`` is not a
            :class:`~skyseal.keyring.FleetTrust` with a ``policies`` store to keep
            current, and ``static_trust`` is not set.
        TransportConfigError: inconsistent suites, options or trust source.
        TransportError: Zenoh refused to declare the alerts or metrics publisher.
    """

    def __init__(
        self,
        session: Session,
        identity: NodeIdentity,
        trust: TrustStore,
        authorize: Authorizer,
        *,
        policies: PolicyStore | None = None,
        clock: Clock | None = None,
        suites: Iterable[Suite | str] | None = None,
        on_unknown_sender: UnknownSenderHook | None = None,
        trust_sync: TrustSync | None = None,
        options: NodeOptions | None = None,
    ) -> None:
        self.session = session
        self.identity = identity
        self.options = opts = options or NodeOptions()
        self.clock: Clock = clock or _wall_clock
        self.metrics = Metrics()
        self._trust = trust
        self._policies = policies
        self._authorize = authorize
        self._hook = on_unknown_sender
        family = identity.family
        try:
            names = (family.value, f"{family.value}-signed") if suites is None else suites
            accepted = tuple(s if isinstance(s, Suite) else suite_by_name(s) for s in names)
            self._receiver = Receiver(
                trust=trust, authorize=authorize, clock=self.clock,
                decryption_key=identity.decryption_key, suites=accepted,
                max_age_seconds=opts.max_age_seconds, max_skew_seconds=opts.max_skew_seconds,
                key_cache_size=opts.key_cache_size,
            )
        except EnvelopeValueError as exc:
            raise TransportConfigError(f"node {identity.name!r}: {exc}") from exc
        self.suites: tuple[Suite, ...] = tuple(dict.fromkeys(accepted))
        encrypting = tuple(s for s in self.suites if s.encrypted)
        self._route_default = encrypting or self.suites
        self._unwraps_seen = 0
        self._rx_lock = threading.Lock()  # the receiver: the worker and inline callbacks
        self._in_handler = threading.local()  # a thread running one of our handlers
        self._cond = threading.Condition()
        self._closed = False
        self._stopping = False
        self._subs: dict[int, _Sub] = {}
        self._order: list[int] = []
        self._rr = 0
        self._next_sub = 1
        self._match_cache: dict[str, tuple[int, ...]] = {}
        self._control: deque[_KeyReply | _SenderResult] = deque()
        self._publishers: set[SecurePublisher] = set()
        self._pub_keys: set[str] = set()
        self._holds = HoldBook(ttl=opts.hold_seconds, query_interval=opts.key_query_interval)
        self._fanout = FanOut(ttl=opts.max_age_seconds + opts.max_skew_seconds)
        self._recovery: queue.Queue[_KeyTask | _SenderTask | None] = queue.Queue()
        self._alerts = AlertBuffer(rate=opts.alert_rate, burst=max(1, int(opts.alert_rate)))
        self._stop = threading.Event()
        self._alert_out: _JsonOut | None = None
        self._metrics_out: _JsonOut | None = None
        self._seen_version: tuple[int, int, int] | None = None  # the ticker's, see _tick
        self._sync: TrustSync | None = None
        self._own_sync = False
        try:
            self._sync = self._trust_source(trust_sync)
            if self._hook is None and self._sync is not None:
                self._hook = self._sync.fetch_sender
            if opts.alerts:
                self._alert_out = _JsonOut(self, alerts_keyexpr(identity.name))
            if opts.metrics_period > 0:
                self._metrics_out = _JsonOut(self, metrics_keyexpr(identity.name))
        except BaseException:
            self._close_outputs()
            self._close_sync()
            raise
        name = identity.name
        self._threads = [
            threading.Thread(target=self._work, name=f"skyseal-rx-{name}", daemon=True),
            threading.Thread(target=self._recover, name=f"skyseal-recovery-{name}", daemon=True),
            threading.Thread(target=self._tick, name=f"skyseal-ticker-{name}", daemon=True),
        ]
        for t in self._threads:
            t.start()

    def _trust_source(self, given: TrustSync | None) -> TrustSync | None:
        """The TrustSync this node follows (started and synced), or ``None`` if static."""
        opts, name = self.options, self.identity.name
        if opts.static_trust:
            if given is not None:
                raise TransportConfigError(
                    f"node {name!r}: static_trust and trust_sync= exclude each other")
            _log.warning("node %r: static trust: revocations and policy updates from a key "
                         "service are not followed", name)
            return None
        hint = "or set NodeOptions(static_trust=True) to run without revocation updates"
        if isinstance(self._authorize, PolicyAuthorizer) \
                and self._authorize.policies is not self._policies:
            raise TransportConfigError(
                f"node {name!r}: authorize reads another policy store than policies=, so "
                "policy updates would never reach it: pass PolicyAuthorizer(policies)")
        if given is not None:
            if given.trust is not self._trust or given.policies is not self._policies:
                raise TransportConfigError(
                    f"node {name!r}: trust_sync= must keep this node's own trust and "
                    "policies stores")
            sync = given.start()
        else:
            if not isinstance(self._trust, FleetTrust) or self._policies is None:
                raise NoTrustSourceError(
                    f"node {name!r} has no trust source: give it a FleetTrust and "
                    f"policies= (it then follows the key service), {hint}")
            sync = TrustSync(self.session, self._trust, self._policies)
            self._own_sync = True
            self._sync = sync  # closed by _close_sync if anything below fails
            sync.start()
        if not sync.wait_synced(opts.trust_wait_seconds):
            raise NoTrustSourceError(
                f"node {name!r} has no trust source: no key service answered within "
                f"{opts.trust_wait_seconds:g} s (start one: skyseal keyservice), {hint}")
        return sync

    def _close_sync(self) -> None:
        if self._own_sync and self._sync is not None:
            self._sync.close()

    # --- properties ---------------------------------------------------------------

    @property
    def trust_sync(self) -> TrustSync | None:
        """The :class:`TrustSync` this node follows; ``None`` with ``static_trust``."""
        return self._sync

    @property
    def name(self) -> str:
        """This node's name."""
        return self.identity.name

    @property
    def sender_id(self) -> bytes:
        """This node's 16-byte sender id."""
        return self.identity.sender_id

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` ran."""
        return self._closed

    def _check_open(self) -> None:
        if self._closed:
            raise ClosedError(f"node {self.name!r} is closed")

    def __enter__(self) -> SecureNode:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"SecureNode({self.name!r}, subscriptions={len(self._subs)})"

    # --- publishing ---------------------------------------------------------------

    def publisher(
        self,
        keyexpr: str,
        *,
        content_type: str = "",
        suite: Suite | str | None = None,
        recipients: Iterable[EncryptionKey] | None = None,
        rotate_after_messages: int = 100_000,
        rotate_after_seconds: float = 600.0,
        key_repeat_seconds: float = 0.25,
        block: bool = False,
    ) -> SecurePublisher:
        """Declare the node's secure publisher on the exact key expression ``keyexpr``.

        One per key and node: the key's stream, its content key and its key
        queryable belong to this publisher until it is closed.

        Args:
            keyexpr: a key without wildcards.
            content_type: bound into every envelope, e.g. ``ros2:px4_msgs/msg/...``.
            suite: default the encrypting suite of the node's family.
            recipients: fixed recipients; default: resolved from the policy on
                every change (every trusted, valid, non-revoked peer the policy
                lets subscribe to ``keyexpr``; this node only if it is one).
                Must be empty or ``None`` for signed-only suites.
            rotate_after_messages: new content key after this many messages.
            rotate_after_seconds: new content key after this long.
            key_repeat_seconds: repeat the key block in data this often.
            block: under congestion, block instead of dropping.

        Raises:
            TransportConfigError: a wildcard or invalid key, a key this node already
                publishes on, bad suite, recipients or options, or no way to
                resolve recipients.
            ClosedError: the node or session is closed.
        """
        self._check_open()
        try:
            validate_key(keyexpr)
        except KeyringValueError as exc:
            raise TransportConfigError(f"publisher: {exc}") from exc
        content_type = _check_ctype(content_type)
        family = self.identity.family
        chosen = self._suite(suite) if suite is not None else suite_by_name(family.value)
        if chosen.family is not self.identity.family:
            raise TransportConfigError(
                f"a {self.identity.family.value} node cannot publish suite {chosen.name}")
        fixed: tuple[EncryptionKey, ...] | None = None
        if recipients is not None:
            fixed = tuple(recipients)
            if not chosen.encrypted and fixed:
                raise TransportConfigError(f"suite {chosen.name} has no recipients")
            if chosen.encrypted and not fixed:
                raise TransportConfigError("recipients= must name at least one key")
        elif chosen.encrypted and (self._policies is None
                                   or not isinstance(self._trust, _Directory)):
            raise TransportConfigError(
                "recipients are resolved from the policy: give the node policies= and a "
                "trust store that lists its peers, or pass recipients=")
        if isinstance(rotate_after_messages, bool) or not isinstance(rotate_after_messages, int) \
                or rotate_after_messages < 1:
            raise TransportConfigError("rotate_after_messages must be a positive integer")
        if not rotate_after_seconds > 0 or not key_repeat_seconds > 0:
            raise TransportConfigError("rotate_after_seconds and key_repeat_seconds must be > 0")
        options = {"rotate_after_messages": rotate_after_messages,
                   "rotate_after_seconds": rotate_after_seconds,
                   "key_repeat_seconds": key_repeat_seconds}
        with self._cond:
            if keyexpr in self._pub_keys:
                raise TransportConfigError(
                    f"node {self.name!r} already publishes on {keyexpr!r} (one stream per key)")
            self._pub_keys.add(keyexpr)  # reserved while the publisher is declared
        try:
            pub = SecurePublisher(self, keyexpr, content_type=content_type, suite=chosen,
                                  recipients=fixed, sender_options=options, block=block)
        except BaseException:
            with self._cond:
                self._pub_keys.discard(keyexpr)
            raise
        with self._cond:
            closed = self._closed
            if not closed:
                self._publishers.add(pub)
        if closed:
            pub.close()
            raise ClosedError(f"node {self.name!r} is closed")
        return pub

    def _forget_publisher(self, pub: SecurePublisher) -> None:
        with self._cond:
            self._publishers.discard(pub)
            self._pub_keys.discard(pub.keyexpr)

    def _suite(self, value: Suite | str) -> Suite:
        try:
            return value if isinstance(value, Suite) else suite_by_name(value)
        except EnvelopeValueError as exc:
            raise TransportConfigError(str(exc)) from exc

    def _trust_version(self) -> tuple[int, int, int]:
        """Cheap per-put check: policy serial, number of peers, CRL number."""
        policy = self._policies.current if self._policies is not None else None
        trust = self._trust
        count = len(trust) if isinstance(trust, Sized) else -1
        crl = trust.revocations.current if isinstance(trust, FleetTrust) else None
        return (0 if policy is None else policy.serial, count, 0 if crl is None else crl.number)

    def _unrevoked(self, keys: tuple[EncryptionKey, ...]) -> tuple[EncryptionKey, ...]:
        """Fixed recipients minus those of peers the trust store lists as revoked."""
        if not isinstance(self._trust, _Directory):
            return keys
        revoked = {p.encryption_key.rcpt_id for p in self._trust.peers()
                   if p.revoked and p.encryption_key is not None}
        return tuple(k for k in keys if k.rcpt_id not in revoked) if revoked else keys

    def _is_revoked(self, sender_id: bytes) -> bool:
        """Whether the trust store knows ``sender_id`` and lists it as revoked."""
        peer = self._trust.peer(sender_id)
        return peer is not None and peer.revoked

    def _refuse_key(self, keyexpr: str) -> None:
        """Count and alert a key query refused because the asker is revoked."""
        self.metrics.add("key_refused")
        self.metrics.reject(Reason.REVOKED)
        _log.debug("node %r refused a key query on %r: the asker is revoked", self.name,
                   keyexpr)
        if self._alert_out is not None:
            self._alerts.add(Reason.REVOKED.value, keyexpr, fold=keyexpr)

    def _resolve_recipients(self, keyexpr: str, suite: Suite) -> tuple[EncryptionKey, ...]:
        """Every trusted, valid, non-revoked peer the current policy lets subscribe."""
        policy = self._policies.current if self._policies is not None else None
        if policy is None or not isinstance(self._trust, _Directory):
            return ()
        try:
            subscribers = policy.subscribers_of(keyexpr)
        except KeyringValueError:
            return ()
        now = self.clock()
        by_id: dict[bytes, EncryptionKey] = {}
        for peer in self._trust.peers():
            key = peer.encryption_key
            if peer.revoked or key is None or key.family is not suite.family:
                continue
            if not peer.not_before_us <= now <= peer.not_after_us:
                continue
            if subscribers.admits(peer):
                by_id.setdefault(key.rcpt_id, key)
        return tuple(by_id[k] for k in sorted(by_id))

    # --- subscribing --------------------------------------------------------------

    def subscriber(
        self,
        keyexpr: str,
        handler: Handler | None = None,
        *,
        content_type: str | None = None,
        suites: Iterable[Suite | str] | None = None,
        queue_size: int | None = None,
        inline: bool = False,
    ) -> SecureSubscriber:
        """Subscribe to ``keyexpr`` (wildcards allowed).

        Args:
            keyexpr: a key expression.
            handler: called with each :class:`Message` on the node's worker
                thread (keep it short), or on Zenoh's thread with ``inline``;
                ``None``: read with ``recv()``.
            content_type: required content type, or ``None`` for any.
            suites: suites accepted here (a subset of the node's); default the
                node's encrypting suites, so signed-only data is accepted only
                where a route asks for it (no downgrade).
            queue_size: bound of the sample queue and of the message channel;
                default :attr:`NodeOptions.queue_size`.
            inline: open each sample and run ``handler`` on the Zenoh callback
                thread that delivered it, with no hand-off to the worker: less
                latency and CPU per sample, for handlers that return at once
                and never block (a blocked handler holds up that Zenoh link).
                Samples that must wait (unknown key or sender), samples behind
                older ones of their stream that the worker has, and key
                expressions with overlapping subscriptions still go through the
                worker (docs/transport.md §2).

        Raises:
            TransportConfigError: invalid key expression, content type, suites or size.
            ClosedError: the node or session is closed.
        """
        self._check_open()
        try:
            validate_keyexpr(keyexpr)
        except KeyringValueError as exc:
            raise TransportConfigError(f"subscriber: {exc}") from exc
        if content_type is not None:
            content_type = _check_ctype(content_type)
        if suites is None:
            route = self._route_default
        else:
            route = tuple(dict.fromkeys(self._suite(s) for s in suites))
            foreign = [s.name for s in route if s not in self.suites]
            if not route or foreign:
                raise TransportConfigError(
                    f"subscriber suites must be some of the node's: "
                    f"{', '.join(s.name for s in self.suites)}")
        size = self.options.queue_size if queue_size is None else queue_size
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise TransportConfigError("queue_size must be a positive integer")
        with self._cond:
            self._check_open()
            st = _Sub(id=self._next_sub, keyexpr=keyexpr, content_type=content_type,
                      suites=route, handler=handler, queue_size=size,
                      channel=None if handler is not None else queue.Queue(),
                      inline=bool(inline))
            self._next_sub += 1
            self._subs[st.id] = st
            self._order.append(st.id)
            self._match_cache.clear()
        try:
            callback = self._inline if st.inline else self._enqueue
            st.handle = self.session.subscribe(keyexpr, functools.partial(callback, st))
        except BaseException:
            self._unregister(st)
            raise
        return SecureSubscriber(self, st)

    def _enqueue(self, st: _Sub, keyexpr: str, data: bytes) -> None:
        """Zenoh callback: hand the sample to the worker, or drop it. Never blocks."""
        with self._cond:
            if st.closed:
                return
            if len(st.inbox) >= st.queue_size:
                st.overflow += 1
                dropped = True
            else:
                st.inbox.append((keyexpr, data, time.monotonic()))
                if st.inline:
                    stream = (_sender_id_of(data), keyexpr)
                    if stream not in st.worker_streams:
                        st.worker_streams = st.worker_streams | {stream}
                self._cond.notify()
                dropped = False
        if dropped:
            self.metrics.add("overflow")

    def _inline(self, st: _Sub, keyexpr: str, data: bytes) -> None:
        """Zenoh callback of an inline subscription: open and deliver right here.

        Only the common case is done here: one matching subscription, and the
        worker has nothing of this sample's stream (sender, key expression) for
        this subscription, queued, being opened or held. Everything else, and a
        sample that must wait for its key or sender, goes to the worker as for
        other subscriptions, so the hold book, fan-out and release order stay
        the worker's alone and no sample overtakes an older one of its stream.
        This callback is the subscription's only producer, so nothing of the
        stream can reach the worker between the check and the open.
        """
        if (st.closed or (_sender_id_of(data), keyexpr) in st.worker_streams
                or len(self._matching(keyexpr)) != 1):
            self._enqueue(st, keyexpr, data)
            return
        try:
            result = self._open(st, keyexpr, data)
            if isinstance(result, Reason):
                if result is Reason.UNKNOWN_KEY or result is Reason.UNKNOWN_SENDER:
                    self._enqueue(st, keyexpr, data)  # nothing committed: the worker holds it
                else:
                    self._reject(st, keyexpr, result)
            elif not result.is_key:
                self._deliver(st, result)
        except Exception as exc:  # noqa: BLE001 - outermost boundary of a Zenoh callback
            self.metrics.add("internal_error")
            _log.error("node %r: inline receive error %s", self.name, type(exc).__name__)

    def _unregister(self, st: _Sub) -> bool:
        with self._cond:
            if st.closed:
                return False
            st.closed = True
            st.inbox.clear()
            self._subs.pop(st.id, None)
            with contextlib.suppress(ValueError):
                self._order.remove(st.id)
            self._match_cache.clear()
            return True

    def _close_sub(self, st: _Sub) -> None:
        if not self._unregister(st):
            return
        if st.handle is not None:
            st.handle.close()  # outside the lock: a Zenoh callback may be waiting on it
        if st.channel is not None:
            st.channel.put(_CLOSED)
        if not getattr(self._in_handler, "active", False):
            # Zenoh's undeclare does not wait for a callback in progress: wait for a
            # handler that is running now, so none runs after close() returns (a
            # handler closing its own node or subscription cannot wait for itself)
            with st.delivering:
                pass

    def _matching(self, keyexpr: str) -> tuple[int, ...]:
        """Ids of the live subscriptions whose expression matches the key ``keyexpr``."""
        with self._cond:
            hit = self._match_cache.get(keyexpr)
            if hit is not None:
                return hit
            out = []
            for st in self._subs.values():
                try:
                    if matches(st.keyexpr, keyexpr):
                        out.append(st.id)
                except KeyringValueError:
                    continue
            if len(self._match_cache) >= _MATCH_CACHE:
                self._match_cache.clear()
            ids = self._match_cache[keyexpr] = tuple(out)
            return ids

    # --- the worker thread ------------------------------------------------------

    def _next_item(self) -> _Item | None:
        """The next work item: control results first, then samples round-robin (lock held)."""
        if self._control:
            return self._control.popleft()
        n = len(self._order)
        for i in range(n):
            st = self._subs[self._order[(self._rr + i) % n]]
            if st.inbox:
                self._rr = (self._rr + i + 1) % n
                keyexpr, data, since = st.inbox.popleft()
                return (st, keyexpr, data, since)
        return None

    def _work(self) -> None:
        while True:
            with self._cond:
                while True:
                    if self._stopping:
                        return
                    item: _Item | None = self._next_item()
                    if item is not None:
                        break
                    deadline = self._holds.next_deadline()
                    wait = None if deadline is None else max(0.005,
                                                             deadline - time.monotonic())
                    self._cond.wait(wait)
                    if deadline is not None and time.monotonic() >= deadline:
                        break
            try:
                if isinstance(item, _KeyReply):
                    self._on_key_reply(item)
                elif isinstance(item, _SenderResult):
                    self._on_sender_result(item)
                elif item is not None:
                    st, keyexpr, data, since = item
                    self._open_and_dispatch(st, keyexpr, data, since)
                self._housekeeping()
            except Exception as exc:  # noqa: BLE001 - outermost boundary of the worker
                self.metrics.add("internal_error")
                _log.error("node %r: worker error %s", self.name, type(exc).__name__)
            finally:
                self._hand_back_streams()

    def _hand_back_streams(self) -> None:
        """Give inline subscriptions back the streams the worker no longer has samples of."""
        with self._cond:
            busy = [st for st in self._subs.values() if st.worker_streams]
            if not busy:
                return
            held = self._holds.streams()
            for st in busy:
                left = {(_sender_id_of(d), k) for k, d, _ in st.inbox}
                left |= {(sid, k) for sub, sid, k in held if sub == st.id}
                st.worker_streams = st.worker_streams & frozenset(left)

    def _housekeeping(self) -> None:
        deadline = self._holds.next_deadline()
        if deadline is None or time.monotonic() < deadline:
            return
        for held in self._holds.expired():
            self._reject(self._subs.get(held.sub), held.keyexpr, held.reason)
        for sender_id, keyexpr in self._holds.requery():
            self._ask(_KeyTask(sender_id, keyexpr))

    def _count_unwraps(self) -> None:
        now = self._receiver.unwraps
        if now != self._unwraps_seen:
            self.metrics.add("unwraps", now - self._unwraps_seen)
            self._unwraps_seen = now

    def _open(self, st: _Sub, keyexpr: str, data: bytes) -> Opened | Reason:
        with self._rx_lock:
            try:
                return self._receiver.open(data, keyexpr=keyexpr,
                                           content_type=st.content_type, suites=st.suites)
            except Rejected as exc:
                return exc.reason
            finally:
                self._count_unwraps()

    def _open_and_dispatch(self, st: _Sub, keyexpr: str, data: bytes, since: float,
                           *, releasing: bool = False) -> None:
        if st.closed:
            return
        matching = self._matching(keyexpr)
        digest = None
        if len(matching) > 1:
            digest = hashlib.sha256(data).digest()
            known, copy = self._fanout.claim(digest, st.id)
            if known:
                if copy is None:
                    self._reject(st, keyexpr, Reason.REPLAYED)
                else:
                    self._deliver_copy(st, copy)
                return
        result = self._open(st, keyexpr, data)
        if isinstance(result, Reason):
            self._on_rejected(st, keyexpr, data, since, result)
            return
        if digest is not None:
            live = set(self._matching(keyexpr))
            self._fanout.add(digest, result, live - {st.id})
        sender_id = result.sender.sender_id
        if not releasing and self._holds.waiting_for_key(sender_id, keyexpr):
            self._release_key(sender_id, keyexpr)  # older samples first
        if not result.is_key:
            self._deliver(st, result)

    def _deliver_copy(self, st: _Sub, opened: Opened) -> None:
        """Deliver an envelope opened for another subscription, under this one's rules."""
        if st.content_type is not None and opened.content_type != st.content_type:
            self._reject(st, opened.keyexpr, Reason.WRONG_CONTENT_TYPE)
            return
        if opened.suite not in st.suites:
            self._reject(st, opened.keyexpr, Reason.UNSUPPORTED_SUITE)
            return
        current = self._trust.peer(opened.sender.sender_id)
        if current is None or current.revoked:
            self._reject(st, opened.keyexpr,
                         Reason.UNKNOWN_SENDER if current is None else Reason.REVOKED)
            return
        if not opened.is_key:
            self._deliver(st, opened)

    def _on_rejected(self, st: _Sub, keyexpr: str, data: bytes, since: float,
                     reason: Reason) -> None:
        sender_id = _sender_id_of(data)
        if sender_id is not None and reason is Reason.UNKNOWN_KEY:
            held, ask = self._holds.hold_for_key(sender_id, Held(st.id, keyexpr, data, since,
                                                                 reason))
            if held:
                self.metrics.add("held")
                if ask:
                    self._ask(_KeyTask(sender_id, keyexpr))
                return
        elif (sender_id is not None and reason is Reason.UNKNOWN_SENDER
              and self._hook is not None):
            held, ask = self._holds.hold_for_sender(sender_id, Held(st.id, keyexpr, data,
                                                                    since, reason))
            if held:
                self.metrics.add("held")
                if ask and not self._ask(_SenderTask(sender_id)):
                    for h in self._holds.take_sender(sender_id):
                        self._reject(self._subs.get(h.sub), h.keyexpr, h.reason)
                return
        self._reject(st, keyexpr, reason)

    def _ask(self, task: _KeyTask | _SenderTask) -> bool:
        """Queue a task for the recovery thread; ``False`` if its backlog is full."""
        if self._recovery.qsize() >= _RECOVERY_BACKLOG:
            return False
        self._recovery.put(task)
        return True

    def _release_key(self, sender_id: bytes, keyexpr: str) -> None:
        for held in self._holds.take_key(sender_id, keyexpr):
            self._reopen(held)

    def _reopen(self, held: Held) -> None:
        st = self._subs.get(held.sub)
        if st is not None:
            self._open_and_dispatch(st, held.keyexpr, held.data, held.since, releasing=True)

    def _on_key_reply(self, reply: _KeyReply) -> None:
        opened_any = False
        for envelope in reply.envelopes:
            try:
                with self._rx_lock:
                    try:
                        opened = self._receiver.open(envelope, keyexpr=reply.keyexpr)
                    finally:
                        self._count_unwraps()
            except Rejected as exc:
                self._reject(None, reply.keyexpr, exc.reason)  # e.g. a rogue responder's junk
            else:
                opened_any = True
                if not opened.is_key:
                    _log.debug("key query on %r answered with data", reply.keyexpr)
        if opened_any:
            self._release_key(reply.sender_id, reply.keyexpr)

    def _on_sender_result(self, result: _SenderResult) -> None:
        held = self._holds.take_sender(result.sender_id)
        for h in held:
            if result.known:
                self._reopen(h)
            else:
                self._reject(self._subs.get(h.sub), h.keyexpr, h.reason)

    def _reject(self, st: _Sub | None, keyexpr: str, reason: Reason) -> None:
        self.metrics.reject(reason)
        _log.debug("node %r rejected an envelope on %r: %s", self.name, keyexpr, reason.value)
        if self._alert_out is not None and not keyexpr.startswith("@skyseal/"):
            # rejections on skyseal's own keys are counted, not alerted: no alert loops
            self._alerts.add(reason.value, keyexpr, fold=st.keyexpr if st else keyexpr)

    def _deliver(self, st: _Sub, opened: Opened) -> None:
        if st.closed:
            return
        message = Message._from(opened)
        if st.handler is not None:
            with st.delivering:
                if st.closed:  # closed while this thread waited for the lock
                    return
                self.metrics.add("accepted")
                self._in_handler.active = True
                try:
                    st.handler(message)
                except Exception as exc:  # noqa: BLE001 - outermost boundary of user code
                    self.metrics.add("handler_error")
                    _log.warning("node %r: handler of %r raised %s", self.name, st.keyexpr,
                                 type(exc).__name__)
                finally:
                    self._in_handler.active = False
            return
        assert st.channel is not None
        if st.channel.qsize() >= st.queue_size:  # one producer per link: at most a few over
            with self._cond:
                st.overflow += 1
            self.metrics.add("overflow")
            return
        self.metrics.add("accepted")
        st.channel.put(message)

    # --- the recovery thread ----------------------------------------------------

    def _recover(self) -> None:
        while True:
            task = self._recovery.get()
            if task is None:
                return
            if isinstance(task, _KeyTask):
                self._query_key(task)
            elif not self._post(_SenderResult(task.sender_id, self._look_up(task.sender_id))):
                return

    def _post(self, result: _KeyReply | _SenderResult) -> bool:
        """Hand a result to the worker; ``False`` once the node is stopping."""
        with self._cond:
            if self._stopping:
                return False
            self._control.append(result)
            self._cond.notify()
            return True

    def _query_key(self, task: _KeyTask) -> None:
        """Ask every queryable for the key; pass each candidate to the worker at once.

        Every responder is heard and no reply is consolidated away
        (:func:`iter_replies`): a rogue queryable on the same key expression can
        add junk, which the receiver rejects, but cannot hide the real answer.
        """
        self.metrics.add("key_queries")
        passed = 0
        try:
            for envelope in iter_replies(self.session,
                                         key_keyexpr(task.sender_id, task.keyexpr),
                                         payload=self.sender_id,  # who asks (§6.1)
                                         timeout=self.options.key_query_timeout):
                if _sender_id_of(envelope) != task.sender_id:
                    continue  # not even claiming to be from that sender
                if not self._post(_KeyReply(task.sender_id, task.keyexpr, (envelope,))):
                    return
                passed += 1
                if passed >= _MAX_KEY_REPLIES:
                    return
        except ClosedError:
            return
        except TransportError as exc:
            _log.warning("node %r: key query failed: %s", self.name, exc)

    def _look_up(self, sender_id: bytes) -> bool:
        assert self._hook is not None
        self.metrics.add("hook_calls")
        try:
            return bool(self._hook(sender_id))
        except Exception as exc:  # noqa: BLE001 - outermost boundary of the user's hook
            self.metrics.add("hook_errors")
            _log.warning("node %r: on_unknown_sender raised %s", self.name, type(exc).__name__)
            return False

    # --- the ticker thread ------------------------------------------------------

    def _tick(self) -> None:
        period = self.options.metrics_period
        next_metrics = time.monotonic() + period if self._metrics_out is not None else None
        while not self._stop.wait(_TICK_S):
            try:
                self._follow_trust()
                if self._alert_out is not None:
                    self._flush_alerts(self._alert_out)
                if self._metrics_out is not None and next_metrics is not None \
                        and time.monotonic() >= next_metrics:
                    next_metrics = time.monotonic() + period
                    self._metrics_out.put_json(self.metrics.snapshot())
            except ClosedError:
                return  # the session closed under the node: nothing left to publish on
            except TransportError as exc:
                _log.warning("node %r: alert/metrics publish failed: %s", self.name, exc)
            except Exception as exc:  # noqa: BLE001 - outermost boundary of the ticker
                self.metrics.add("internal_error")
                _log.error("node %r: ticker error %s", self.name, type(exc).__name__)

    def _follow_trust(self) -> None:
        """After a trust or policy change, re-resolve every publisher's recipients now.

        A put re-resolves too, but an idle publisher would otherwise keep
        its content key, and its key queryable would go on answering with it,
        until its next put: here a revoked recipient loses the stream key
        within a tick of the CRL reaching this node.
        """
        version = self._trust_version()
        if version == self._seen_version:
            return
        self._seen_version = version
        with self._cond:
            pubs = list(self._publishers)
        for pub in pubs:
            pub._refresh_recipients()

    def _flush_alerts(self, out: _JsonOut) -> None:
        with self._cond:
            overflows = []
            for st in self._subs.values():
                if st.overflow > st.overflow_reported:
                    overflows.append((st.keyexpr, st.overflow - st.overflow_reported))
                    st.overflow_reported = st.overflow
        for keyexpr, n in overflows:
            self._alerts.add("overflow", keyexpr, fold=keyexpr, n=n)
        for alert in self._alerts.take():
            if out.put_json(alert.to_json_dict()):
                self.metrics.add("alerts")

    # --- closing ----------------------------------------------------------------

    def _close_outputs(self) -> None:
        for out in (self._alert_out, self._metrics_out):
            if out is not None:
                out.close()

    def close(self) -> None:
        """Undeclare everything, stop the node's threads (idempotent).

        The session stays open: it belongs to the caller.
        """
        with self._cond:
            if self._closed:
                return
            self._closed = True
            subs = list(self._subs.values())
            pubs = list(self._publishers)
        for st in subs:
            self._close_sub(st)
        for pub in pubs:
            pub.close()
        self._stop.set()
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        self._recovery.put(None)
        me = threading.current_thread()
        # from inside a handler the worker may be waiting for this very handler (a
        # subscription's handler runs on one thread at a time): the threads stop on
        # their own, do not wait for them
        from_handler = getattr(self._in_handler, "active", False)
        for t in self._threads:
            if t is not me and not from_handler:
                t.join(_JOIN_S)
                if t.is_alive():
                    _log.warning("node %r: thread %s did not stop in %.0f s (a slow hook?)",
                                 self.name, t.name, _JOIN_S)
        self._close_outputs()
        self._close_sync()
