"""A node's rotating KEM keys on Zenoh (docs/transport.md §6.4, docs/envelope-v1.md §5.1).

:class:`KemKeys` belongs to one :class:`~skyseal.transport.SecureNode`:

* **own keys** (``NodeOptions.kem_rotate_seconds`` > 0): an
  :class:`~skyseal.keyring.EpochKeyring` makes a new epoch decryption key every
  period; the key goes into the node's receiver *before* its signed document is
  published on ``@skyseal/kem/<node name>`` (so no sender can wrap for a key the
  node does not hold yet), and the node answers queries there with its current
  document. A key is removed from the receiver, with every content key it
  unwrapped, ``kem_grace_seconds`` after it stopped being current. Keys are in
  memory only;
* **the fleet's documents**: every sample on ``@skyseal/kem/*`` and every
  reply to a query there is parked, one slot per key (the newest wins), and
  verified on the node's ticker thread against the sender's certificate
  (:meth:`~skyseal.keyring.EpochDirectory.offer`); never on Zenoh's thread. The
  node queries ``@skyseal/kem/*`` at start, whenever it learns new peers, and
  every ``_REFRESH_S``. Publishers resolve each recipient's key through
  :attr:`KemKeys.directory` (its newest valid epoch key, else its certificate's).
"""

from __future__ import annotations

import logging
import threading
import time
from typing import TYPE_CHECKING, Any, Final

from skyseal.keyring import (
    CertificateError,
    EpochDirectory,
    EpochKeyring,
    validate_name,
)
from skyseal.keyring._kem_epoch import MAX_EPOCH_DOC
from skyseal.transport._ksproto import iter_replies
from skyseal.transport.errors import ClosedError, TransportError

if TYPE_CHECKING:
    from skyseal.transport._node import SecureNode

__all__ = ["KEM_PREFIX", "KemKeys", "kem_keyexpr"]

_log = logging.getLogger("skyseal.transport")

KEM_PREFIX: Final = "@skyseal/kem"
"""Epoch documents: ``@skyseal/kem/<node name>`` (each node puts and serves its own)."""
_REFRESH_S: Final = 60.0      # query every node's current document at least this often,
_QUERY_GAP_S: Final = 1.0     # and when new peers are known, but at most this often
_PENDING_MAX: Final = 1024    # parked documents, one per key expression


def kem_keyexpr(name: str) -> str:
    """Where the node called ``name`` publishes and serves its epoch document."""
    return f"{KEM_PREFIX}/{validate_name(name)}"


class KemKeys:
    """Epoch keys of one node and the epoch documents of its fleet.

    Private: made by :class:`SecureNode`; :meth:`tick` runs on its ticker thread.
    """

    __slots__ = ("_closed", "_last_peers", "_lock", "_node", "_pending", "_pub",
                 "_query_at", "_queryable", "_ring", "_sub", "directory")

    def __init__(self, node: SecureNode, *, rotate_seconds: float,
                 grace_seconds: float) -> None:
        self._node = node
        self.directory = EpochDirectory()
        self._lock = threading.Lock()
        self._pending: dict[str, bytes] = {}
        self._closed = False
        self._query_at = -_REFRESH_S  # monotonic, of the last query: the first tick asks
        self._last_peers = -1
        self._ring = EpochKeyring(node.identity.signing_key, rotate_seconds=rotate_seconds,
                                  grace_seconds=grace_seconds) if rotate_seconds > 0 else None
        session = node.session
        self._pub: Any = None
        self._queryable: Any = None
        self._sub: Any = session.subscribe(f"{KEM_PREFIX}/*", self._on_sample,
                                           max_size=MAX_EPOCH_DOC)
        try:
            if self._ring is not None:
                own = kem_keyexpr(node.name)
                self._pub = session.publisher(own)
                self._queryable = session.serve(own, self._on_query)
        except BaseException:
            self.close()
            raise

    @property
    def rotating(self) -> bool:
        """Whether this node rotates keys of its own (else it only follows others')."""
        return self._ring is not None

    @property
    def current_epoch(self) -> int | None:
        """The node's current KEM epoch number (``None``: not rotating, or not yet)."""
        doc = None if self._ring is None else self._ring.current
        return None if doc is None else doc.epoch

    def _on_sample(self, keyexpr: str, data: bytes) -> None:
        """Zenoh callback: park the document for the ticker (no verification here)."""
        with self._lock:
            if keyexpr in self._pending or len(self._pending) < _PENDING_MAX:
                self._pending[keyexpr] = data

    def _on_query(self, query: Any) -> None:
        """Zenoh callback: answer with the current document (already signed)."""
        try:
            doc = None if self._ring is None else self._ring.current
            if doc is not None:
                query.reply(doc.raw)
        except TransportError as exc:
            _log.debug("kem query not answered: %s", type(exc).__name__)
        except Exception as exc:  # noqa: BLE001 - outermost boundary of a Zenoh callback
            self._node.metrics.add("internal_error")
            _log.error("kem query failed: %s", type(exc).__name__)

    def tick(self) -> None:
        """Rotate and destroy own keys when due; verify parked and queried documents.

        On the node's ticker thread. May block up to ``key_query_timeout`` on a query.
        """
        if self._closed:
            return
        node = self._node
        now_us = node.clock()
        if self._ring is not None:
            change = self._ring.tick(now_us)
            if change.made is not None or change.destroyed:
                with node._cond:  # the receiver is the core's: change it under the lock
                    receiver = node._core.receiver
                    if change.made is not None:
                        receiver.add_decryption_key(change.made[1])
                    for rid in change.destroyed:
                        receiver.remove_decryption_key(rid)
                node.metrics.add("kem_destroyed", len(change.destroyed))
            if change.made is not None:
                doc = change.made[0]
                self.directory.add(doc, now_us=now_us)  # this node's own publishers too
                node.metrics.add("kem_rotations")
                try:
                    self._pub.put(doc.raw)
                except TransportError as exc:  # the queryable still serves it
                    _log.warning("node %r: epoch document not published: %s", node.name,
                                 type(exc).__name__)
        self._verify_parked(now_us)
        peers = node._peer_count()
        mono = time.monotonic()
        if mono >= self._query_at + _REFRESH_S or (peers != self._last_peers
                                                   and mono >= self._query_at + _QUERY_GAP_S):
            self._last_peers = peers
            self._query_at = mono
            self._query()

    def _verify_parked(self, now_us: int) -> None:
        with self._lock:
            parked, self._pending = self._pending, {}
        for data in parked.values():
            self._offer(data, now_us)

    def _offer(self, data: bytes, now_us: int) -> None:
        node = self._node
        try:
            if self.directory.offer(data, node._trust, now_us=now_us):
                node.metrics.add("kem_accepted")
        except CertificateError as exc:
            node.metrics.add("kem_refused")
            _log.debug("node %r: %s", node.name, exc)

    def _query(self) -> None:
        node = self._node
        try:
            for data in iter_replies(node.session, f"{KEM_PREFIX}/*",
                                     timeout=node.options.key_query_timeout):
                if len(data) <= MAX_EPOCH_DOC:
                    self._offer(data, node.clock())
        except ClosedError:
            return
        except TransportError as exc:
            _log.warning("node %r: epoch document query failed: %s", node.name,
                         type(exc).__name__)

    def close(self) -> None:
        """Undeclare everything and destroy every own key (idempotent)."""
        if self._closed:
            return
        self._closed = True
        for handle in (self._queryable, self._pub, self._sub):
            if handle is not None:
                handle.close()
        if self._ring is not None:
            gone = self._ring.clear()
            with self._node._cond:
                for rid in gone:
                    self._node._core.receiver.remove_decryption_key(rid)
