"""Secure publishers, and a node's alerts and metrics output.

A :class:`SecurePublisher` seals every payload into an envelope v1 for one
exact key expression (one ``skyseal.crypto.Sender``, one stream), resolves
its recipients from the policy (:meth:`skyseal.keyring.Policy.recipients`,
re-resolved on every trust change) and serves key recovery on
``@skyseal/key/<sender id>/<keyexpr>``. :class:`JsonOut` publishes a node's
alerts and metrics, sealed for the readers the policy grants.

The key expressions skyseal itself uses are defined here
(docs/transport.md §6).
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
import time
from collections.abc import Iterable, Mapping
from types import TracebackType
from typing import TYPE_CHECKING, Any, Final, Protocol, runtime_checkable

from skyseal.crypto import (
    CHANGES,
    EncryptionKey,
    EnvelopeValueError,
    Peer,
    Sender,
    Suite,
    suite_by_name,
)
from skyseal.transport._session import Publisher, Query
from skyseal.transport.errors import (
    ClosedError,
    NoRecipientsError,
    TransportConfigError,
    TransportError,
)

if TYPE_CHECKING:
    from skyseal.transport._node import SecureNode

__all__ = [
    "ALERTS_PREFIX",
    "KEY_PREFIX",
    "METRICS_PREFIX",
    "SecurePublisher",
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

JSON: Final = "application/json"
_KEY_REPLY_CACHE_S: Final = 0.1     # one KEY envelope answers every query for this long
_RECIPIENTS_REFRESH_S: Final = 1.0  # full re-resolution of recipients at least this often
_IN_PLACE: Final = 16 * 1024  # payloads from this size are sealed into a reused buffer


def key_keyexpr(sender_id: bytes, keyexpr: str) -> str:
    """The key-recovery key expression of ``sender_id``'s stream on ``keyexpr``."""
    return f"{KEY_PREFIX}/{bytes(sender_id).hex()}/{keyexpr}"


def alerts_keyexpr(name: str) -> str:
    """Where the node called ``name`` publishes its alerts."""
    return f"{ALERTS_PREFIX}/{name}"


def metrics_keyexpr(name: str) -> str:
    """Where the node called ``name`` publishes its metrics."""
    return f"{METRICS_PREFIX}/{name}"


def check_ctype(content_type: object) -> str:
    """``content_type`` if it can be bound into an envelope, else :class:`TransportConfigError`."""
    if not isinstance(content_type, str):
        raise TransportConfigError("content_type must be a str")
    raw = content_type.encode("utf-8")
    if len(raw) > 255 or any(b < 0x20 or b > 0x7E for b in raw):
        raise TransportConfigError("content_type must be printable ASCII of at most 255 bytes")
    return content_type


@runtime_checkable
class Directory(Protocol):
    """A trust store that can list its peers (``FleetTrust`` can)."""

    def peers(self) -> Iterable[Peer]: ...


class JsonOut:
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
        if node._policies is not None and isinstance(node._trust, Directory):
            # blocking under congestion: an alert is not dropped on this side of the link
            # (it is rate-limited, and only the ticker thread waits)
            self._secure = node.publisher(keyexpr, content_type=JSON, block=True)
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
            envelope = self._sender.seal(body, keyexpr=self._keyexpr, content_type=JSON)
            self._pub.put(envelope)
        return True

    def close(self) -> None:
        if self._secure is not None:
            self._secure.close()
        if self._pub is not None:
            self._pub.close()


# --- publisher ---------------------------------------------------------------


class SecurePublisher:
    """Seals payloads for one exact key expression; created by :meth:`SecureNode.publisher`.

    Thread-safe. A context manager; :meth:`close` undeclares the Zenoh
    publisher and the key-recovery queryable.
    """

    __slots__ = ("_buffer", "_changes", "_closed", "_content_type", "_empty", "_fingerprint",
                 "_fixed",
                 "_key_cache", "_lock", "_node", "_pub", "_queryable", "_refresh_at", "_sender",
                 "_sender_options", "_stamped", "_stream", "_wire", "express", "keyexpr",
                 "priority", "stamps", "suite")

    def __init__(self, node: SecureNode, keyexpr: str, *, content_type: str, suite: Suite,
                 recipients: tuple[EncryptionKey, ...] | None,
                 sender_options: dict[str, Any], block: bool, priority: str = "data",
                 express: bool = True) -> None:
        # Private: use SecureNode.publisher().
        self._node = node
        self.keyexpr = keyexpr
        self.suite = suite
        self.priority = priority
        """The Zenoh priority of its samples (``real_time`` ... ``background``)."""
        self.express = express
        """Whether its samples are sent at once rather than batched."""
        self._content_type = content_type
        self._fixed = recipients
        self._sender_options = sender_options
        # _lock guards the Sender (shared with the key-query callback on a Zenoh
        # thread). With block=True, _wire keeps envelopes on the wire in seal order
        # and may wait on Zenoh, so the Zenoh thread never waits behind a blocked
        # put. Without it (DROP: Zenoh's put never waits for room) the put runs under
        # _lock, which then keeps the order too: one lock per put, not two.
        self._lock = threading.Lock()
        self._wire = threading.Lock() if block else None
        self._closed = False
        self._sender: Sender | None = None
        self._empty = False
        self._fingerprint: tuple[int, ...] | None = None
        self._changes = -1  # CHANGES.count when _fingerprint was taken (-1: take it again)
        self._refresh_at = 0.0
        self._key_cache: tuple[int, tuple[int, ...], float, tuple[bytes, ...]] | None = None
        self._buffer = bytearray()  # large envelopes are built here (until they are put)
        self._stamped = node.options.stage_stamps
        self._stream = suite.stream  # KEY envelopes around the DATA (see put)
        self.stamps: tuple[int, int] | None = None
        """With ``NodeOptions(stage_stamps=True)``: ``(sealed, put)`` of the last
        :meth:`put`, ``CLOCK_MONOTONIC`` ns (:func:`time.monotonic_ns`) when the
        envelope was sealed and when Zenoh's put returned; else ``None``. For
        latency accounting from the thread that put (``skyseal bench transport``)."""
        if not suite.encrypted or recipients is not None:
            self._sender = self._new_sender(recipients or ())  # fails early on bad options
        self._pub: Publisher = node.session.publisher(keyexpr, block=block, priority=priority,
                                                      express=express)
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
        node = self._node
        changes = CHANGES.count  # before the stores are read
        # unchanged since the fingerprint was taken (no store it reads bumped the count):
        # the recipients stand, until the periodic refresh
        if changes != self._changes or self._sender is None or now >= self._refresh_at:
            fingerprint = node._trust_version()
            if self._sender is None or fingerprint != self._fingerprint \
                    or now >= self._refresh_at:
                if self._fixed is not None:
                    keys = node._unrevoked(self._fixed)
                else:
                    keys = node._resolve_recipients(self.keyexpr, self.suite)
                self._fingerprint, self._refresh_at = fingerprint, now + _RECIPIENTS_REFRESH_S
                self._empty = not keys
                if keys:
                    if self._sender is None:
                        self._sender = self._new_sender(keys)
                    elif {k.rcpt_id for k in keys} \
                            != {k.rcpt_id for k in self._sender.recipients}:
                        self._sender.set_recipients(keys)  # rotates the content key
                        _log.info("publisher %r: recipients changed (%d), key rotated",
                                  self.keyexpr, len(keys))
            self._changes = changes if node._counted else -1  # what the fingerprint stands for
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
        wire = self._wire
        if self._stream:
            return self._put_stream(payload, wire)
        if wire is None:  # a DROP publisher: its put never waits, one lock for all
            with self._lock:
                envelope, seq, _, _ = self._seal(payload)
                self._send(envelope)
        else:
            with wire:
                with self._lock:
                    envelope, seq, _, _ = self._seal(payload)
                self._send(envelope)
        self._node.metrics.add("published")
        return seq

    def _put_stream(self, payload: bytes, wire: threading.Lock | None) -> int:
        """A stream-authenticated suite's put: pre-KEY, DATA, post-KEY, in seal order.

        Its DATA never carries the key block, so the KEY envelope of a key not yet
        announced (after a rotation) goes out just before the first DATA under it,
        and repeats (the rotation's burst, then every ``key_repeat_seconds``) are
        sealed after the DATA is on the wire, so they never delay it. All of it
        under the lock that keeps this publisher's envelopes in order.
        """
        ke, ctype = self.keyexpr, self._content_type
        if wire is None:
            with self._lock:
                envelope, seq, pre, due = self._seal(payload, announce=True)
                if pre is not None:
                    self._pub.put(pre)
                self._send(envelope)
                post = self._sender.announce(keyexpr=ke, content_type=ctype, first=False) \
                    if due and self._sender is not None else None
                if post is not None:
                    self._pub.put(post)
        else:
            with wire:
                with self._lock:
                    envelope, seq, pre, due = self._seal(payload, announce=True)
                if pre is not None:
                    self._pub.put(pre)
                self._send(envelope)
                post = None
                if due:
                    with self._lock:
                        post = None if self._closed or self._sender is None else \
                            self._sender.announce(keyexpr=ke, content_type=ctype, first=False)
                if post is not None:
                    self._pub.put(post)
        metrics = self._node.metrics
        metrics.add("published")
        if pre is not None or post is not None:
            metrics.add("key_announced", (pre is not None) + (post is not None))
        return seq

    def _seal(self, payload: bytes, *, announce: bool = False
              ) -> tuple[bytes | bytearray, int, bytes | None, bool]:
        """The envelope of ``payload``, its sequence number and, with ``announce`` (a
        stream-authenticated suite), the KEY envelope due before it and whether one
        may be due after it (``_lock`` held)."""
        if self._closed:
            raise ClosedError("publisher is closed")
        if self._node._closed:
            raise ClosedError(f"node {self._node.name!r} is closed")
        sender = self._current_sender()
        if type(payload) is bytes and len(payload) < _IN_PLACE:
            # the common case in one call (a stream: no KEY envelope due before or after)
            quiet = sender.seal_next(payload, self.keyexpr, self._content_type)
            if quiet is not None:
                return quiet, sender.seq, None, False
        pre = sender.announce(keyexpr=self.keyexpr, content_type=self._content_type,
                              first=True) if announce else None
        envelope: bytes | bytearray
        if isinstance(payload, bytes | bytearray | memoryview) and len(payload) >= _IN_PLACE:
            # Built in this publisher's buffer: no intermediate copies, and no fresh
            # pages to fault in for every frame of a large stream. Zenoh copies a
            # bytearray before put() returns, so it can be reused (the buffer is
            # used until then: under _lock, or _wire for a blocking publisher).
            envelope = sender.seal_into(self._buffer, payload, keyexpr=self.keyexpr,
                                        content_type=self._content_type)
        else:
            envelope = sender.seal(payload, keyexpr=self.keyexpr,
                                   content_type=self._content_type)
        return envelope, sender.seq, pre, announce

    def _send(self, envelope: bytes | bytearray) -> None:
        """Put a sealed DATA envelope (under ``_lock`` or ``_wire``)."""
        if self._stamped:
            at = time.monotonic_ns()
            self._pub.put(envelope)
            self.stamps = (at, time.monotonic_ns())
        else:
            self._pub.put(envelope)

    def _key_envelopes(self) -> tuple[bytes, ...]:
        """KEY envelopes for a key query: the previous content key while the sender
        retains it (samples sealed just before a rotation may be what the asker
        holds), then the current one."""
        with self._lock:
            if self._closed or self._sender is None:
                return ()
            sender = self._current_sender()  # never re-key a peer that was just revoked
            now = time.monotonic()
            ids = sender.key_ids
            cached = self._key_cache
            if cached is not None and cached[:2] == (sender.epoch, ids) \
                    and now - cached[2] < _KEY_REPLY_CACHE_S:
                return cached[3]
            out: list[bytes] = []
            for kid in reversed(ids):
                try:
                    out.append(sender.key_envelope(keyexpr=self.keyexpr,
                                                   content_type=self._content_type,
                                                   key_id=kid))
                except EnvelopeValueError:
                    continue  # the key rotated under this very call: that one is gone
            envelopes = tuple(out)
            self._key_cache = (sender.epoch, sender.key_ids, now, envelopes)
            return envelopes

    def _on_key_query(self, query: Query) -> None:
        """Answer a key-recovery query (on a Zenoh thread: no blocking besides the lock).

        A query names its asker (its 16-byte sender id as payload, unauthenticated):
        an asker the trust store lists as revoked is refused, counted and alerted.
        What keeps the key from a revoked node that does not say who it is: the
        reply's key block is wrapped for the current recipients only, which the
        lock-held re-resolution in :meth:`_key_envelopes` has just brought up to date.
        """
        try:
            asker = query.payload
            if len(asker) == 16 and self._node._is_revoked(asker):
                self._node._refuse_key(self.keyexpr)
                return
            for envelope in self._key_envelopes():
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
        return (f"SecurePublisher({self.keyexpr!r}, suite={self.suite.name}, "
                f"priority={self.priority})")
