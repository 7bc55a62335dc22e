"""Keep a node's trust store and policy current from the key service (node side).

:class:`TrustSync` subscribes to ``@skyseal/ks/updates/**`` (the Zenoh callback
only enqueues), applies each CRL, policy and certificate on a worker thread
after verifying it against the pinned authority, and queries the service as
a fallback: at start, then every ``refresh_interval``. Older serials never
win: :class:`skyseal.keyring.RevocationStore` and
:class:`skyseal.keyring.PolicyStore` refuse them, and the refusal is counted.

:meth:`TrustSync.fetch_sender` is the ``on_unknown_sender`` hook of the secure
subscriber: it fetches an unknown sender's certificate on demand, bounded so
that junk sender ids cannot cause unbounded queries.

A :class:`~skyseal.transport.SecureNode` makes and owns one of these unless it
is handed one (``trust_sync=``, e.g. with ``keystore=`` so that updates are
recorded) or told ``NodeOptions(static_trust=True)``; a TrustSync also works
on its own, for code that keeps trust stores without a node.
"""

from __future__ import annotations

import contextlib
import hashlib
import queue
import threading
import time
from collections import Counter, OrderedDict
from types import TracebackType
from typing import Final, Protocol

from skyseal.keyring import (
    CertificateError,
    FleetTrust,
    Keystore,
    KeystoreError,
    NodeCertificate,
    PolicyError,
    PolicyStore,
    RevocationError,
    RollbackError,
    validate_name,
)
from skyseal.transport._ksproto import (
    KE_CERT_ID,
    KE_CERT_NAME,
    KE_CRL,
    KE_POLICY,
    KE_UPDATE_CERT,
    KE_UPDATE_CRL,
    KE_UPDATE_POLICY,
    KE_UPDATES,
    MAX_CERT,
    MAX_CRL,
    MAX_POLICY,
    iter_replies,
)
from skyseal.transport._session import Session
from skyseal.transport.errors import TransportConfigError, TransportError

__all__ = ["TrustSync"]


class _Closable(Protocol):
    """A declared Zenoh entity (what :meth:`Session.subscribe` returns)."""

    def close(self) -> None: ...


_KINDS: Final = {KE_UPDATE_CRL: "crl", KE_UPDATE_POLICY: "policy", KE_UPDATE_CERT: "cert"}
_LIMITS: Final = {"crl": MAX_CRL, "policy": MAX_POLICY, "cert": MAX_CERT}
_UNSYNCED_RETRY: Final = 0.5


class TrustSync:
    """Feed a :class:`FleetTrust` and a :class:`PolicyStore` from the key service.

    A context manager: entering declares the subscriber, fetches the current
    policy and CRL (one query each, up to ``query_timeout``) and starts the
    worker; leaving stops it. The session stays the caller's.

    Counters (:meth:`counters`): ``<kind>_accepted``, ``<kind>_unchanged`` and
    ``<kind>_refused`` for ``kind`` in ``crl``, ``policy``, ``cert`` (refused:
    invalid, another authority's, or older than the current one); ``dropped``
    (update queue full); ``fetch_ok``, ``fetch_failed``, ``fetch_limited``
    (:meth:`fetch_sender` answered without a query), ``fetch_refused`` (a served
    certificate did not verify or was for another sender); ``errors``.
    """

    __slots__ = (
        "_count_lock",
        "_counts",
        "_failed",
        "_failed_ttl",
        "_fetch_interval",
        "_fetch_lock",
        "_inflight",
        "_keystore",
        "_last_sync",
        "_max_failed",
        "_policies",
        "_queue",
        "_recent",
        "_refresh_interval",
        "_session",
        "_started",
        "_stop",
        "_sub",
        "_synced",
        "_thread",
        "_timeout",
        "_trust",
    )

    def __init__(
        self,
        session: Session,
        trust: FleetTrust,
        policies: PolicyStore,
        *,
        refresh_interval: float = 5.0,
        query_timeout: float = 0.5,
        fetch_interval: float = 1.0,
        max_failed_ids: int = 16,
        failed_ttl: float = 5.0,
        queue_size: int = 64,
        keystore: Keystore | None = None,
    ) -> None:
        """Keep ``trust`` and ``policies`` current (not started yet).

        Args:
            session: the Zenoh session.
            trust: the node's trust store (bound to the pinned authority).
            policies: the node's policy store (same authority).
            refresh_interval: seconds between fallback queries for policy and CRL.
            query_timeout: how long one query may take (default 0.5 s: below the secure
                node's 1 s hold time, so a held sample outlives the fetch that frees it).
            fetch_interval: :meth:`fetch_sender` queries one sender id at most this often.
            max_failed_ids: at most this many distinct sender ids whose fetch failed are
                remembered; while that many are, other unknown ids are not queried.
            failed_ttl: how long a failed id is remembered (and not queried again).
            queue_size: updates waiting for the worker; more are dropped (and counted).
            keystore: the node's keystore, to record each accepted CRL and policy.

        Raises:
            TransportConfigError: trust and policies are bound to different authorities,
                or a bad interval.
        """
        if trust.authority != policies.authority:
            raise TransportConfigError("trust store and policy store have different authorities")
        if min(refresh_interval, query_timeout, fetch_interval, failed_ttl) <= 0:
            raise TransportConfigError("intervals and timeouts must be positive")
        if max_failed_ids < 1 or queue_size < 1:
            raise TransportConfigError("max_failed_ids and queue_size must be at least 1")
        self._session = session
        self._trust = trust
        self._policies = policies
        self._keystore = keystore
        self._refresh_interval = float(refresh_interval)
        self._timeout = float(query_timeout)
        self._fetch_interval = float(fetch_interval)
        self._max_failed = int(max_failed_ids)
        self._failed_ttl = float(failed_ttl)
        self._queue: queue.Queue[tuple[str, bytes] | None] = queue.Queue(queue_size)
        self._count_lock = threading.Lock()
        self._counts: Counter[str] = Counter()
        self._fetch_lock = threading.Lock()
        self._recent: OrderedDict[bytes, float] = OrderedDict()
        self._failed: OrderedDict[bytes, float] = OrderedDict()
        self._inflight: dict[bytes, threading.Event] = {}
        self._stop = threading.Event()
        self._synced = threading.Event()
        self._last_sync: float | None = None
        self._thread: threading.Thread | None = None
        self._sub: _Closable | None = None
        self._started = False

    # --- life cycle ----------------------------------------------------------------------

    def start(self) -> TrustSync:
        """Subscribe, fetch policy and CRL once, start the worker (idempotent)."""
        if self._started:
            return self
        self._started = True
        self._sub = self._session.subscribe(f"{KE_UPDATES}/*", self._on_update)
        self.refresh()
        self._thread = threading.Thread(target=self._loop, name="skyseal-trustsync", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the worker and undeclare the subscriber (idempotent)."""
        if not self._started or self._stop.is_set():
            return
        self._stop.set()
        if self._sub is not None:
            self._sub.close()
        with contextlib.suppress(queue.Full):  # full: the worker sees _stop at its next item
            self._queue.put_nowait(None)
        if self._thread is not None:
            self._thread.join(timeout=self._timeout + 5.0)

    def __enter__(self) -> TrustSync:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # --- state -----------------------------------------------------------------------------

    @property
    def trust(self) -> FleetTrust:
        """The trust store kept current."""
        return self._trust

    @property
    def policies(self) -> PolicyStore:
        """The policy store kept current."""
        return self._policies

    @property
    def synced(self) -> bool:
        """Whether a valid CRL or policy has been received from a key service."""
        return self._synced.is_set()

    def wait_synced(self, timeout: float) -> bool:
        """Wait up to ``timeout`` seconds for :attr:`synced`."""
        return self._synced.wait(timeout)

    def sync_age(self) -> float | None:
        """Seconds since a valid CRL or policy (new or current) last arrived; ``None``: never.

        The service re-publishes every second or so: a growing age means updates
        are not getting through (a revocation could be held back), worth an alert.
        """
        last = self._last_sync
        return None if last is None else time.monotonic() - last

    def counters(self) -> dict[str, int]:
        """A snapshot of the counters (see the class docstring)."""
        with self._count_lock:
            return dict(self._counts)

    def _count(self, what: str) -> None:
        with self._count_lock:
            self._counts[what] += 1

    # --- updates -----------------------------------------------------------------------------

    def _on_update(self, keyexpr: str, payload: bytes) -> None:
        # Zenoh callback: classify by key and hand off; never verify or block here.
        kind = _KINDS.get(keyexpr)
        if kind is None:
            return
        if len(payload) > _LIMITS[kind]:
            self._count(f"{kind}_refused")  # too large to queue
            return
        try:
            self._queue.put_nowait((kind, payload))
        except queue.Full:
            self._count("dropped")

    def _loop(self) -> None:
        next_refresh = time.monotonic() + self._next_interval()
        while not self._stop.is_set():
            wait = max(0.0, next_refresh - time.monotonic())
            try:
                item = self._queue.get(timeout=wait)
            except queue.Empty:
                item = ("refresh", b"")
            if item is None or self._stop.is_set():
                return
            try:
                if item[0] == "refresh":
                    self.refresh()
                    next_refresh = time.monotonic() + self._next_interval()
                else:
                    self.apply(*item)
            except Exception:  # noqa: BLE001 - outermost loop of the thread: count, go on
                self._count("errors")

    def _next_interval(self) -> float:
        if self._synced.is_set():
            return self._refresh_interval
        return min(self._refresh_interval, _UNSYNCED_RETRY)

    def apply(self, kind: str, payload: bytes) -> bool:
        """Verify and apply one update; ``kind`` is ``crl``, ``policy`` or ``cert``.

        Returns:
            ``True`` if it changed the trust or policy store. Never raises for bad
            input: refusals are counted.
        """
        return self._apply(kind, payload) == "accepted"

    def _apply(self, kind: str, payload: bytes) -> str:
        """``accepted``, ``unchanged`` or ``refused`` (and counted as ``<kind>_<outcome>``)."""
        if kind == "crl":
            outcome = self._apply_crl(payload)
        elif kind == "policy":
            outcome = self._apply_policy(payload)
        elif kind == "cert":
            outcome = self._apply_cert(payload)
        else:
            raise ValueError(f"unknown update kind {kind!r}")
        self._count(f"{kind}_{outcome}")
        if outcome != "refused" and kind != "cert":
            self._last_sync = time.monotonic()
            self._synced.set()
        return outcome

    def _apply_crl(self, payload: bytes) -> str:
        if len(payload) > MAX_CRL:
            return "refused"
        current = self._trust.revocations.current
        if current is not None and hashlib.sha256(payload).digest() == current.digest:
            return "unchanged"  # the periodic re-publication: no parsing, no signature check
        try:
            if not self._trust.update_revocations(payload):
                return "unchanged"
        except (RevocationError, RollbackError):
            return "refused"
        crl = self._trust.revocations.current
        if self._keystore is not None and crl is not None:
            try:
                self._keystore.import_revocations(crl)
            except (KeystoreError, RevocationError, RollbackError):
                self._count("errors")
        return "accepted"

    def _apply_policy(self, payload: bytes) -> str:
        if len(payload) > MAX_POLICY:
            return "refused"
        current = self._policies.current
        if current is not None and hashlib.sha256(payload).digest() == current.digest:
            return "unchanged"
        try:
            if not self._policies.update(payload):
                return "unchanged"
        except (PolicyError, RollbackError):
            return "refused"
        policy = self._policies.current
        if self._keystore is not None and policy is not None:
            try:
                self._keystore.import_policy(policy)
            except (KeystoreError, PolicyError, RollbackError):
                self._count("errors")
        return "accepted"

    def _add_cert(self, payload: bytes, sender_id: bytes | None = None
                  ) -> tuple[NodeCertificate, bool] | None:
        """Verify a served certificate and add it: ``(cert, new)``, or ``None`` if refused."""
        if len(payload) > MAX_CERT:
            return None
        try:
            cert = NodeCertificate.from_pem(payload)
            if sender_id is not None and cert.sender_id != sender_id:
                return None
            new = self._trust.certificate(cert.sender_id) != cert
            self._trust.add(cert)
        except CertificateError:
            return None
        with self._fetch_lock:
            self._failed.pop(cert.sender_id, None)
        return cert, new

    def _apply_cert(self, payload: bytes) -> str:
        added = self._add_cert(payload)
        if added is None:
            return "refused"
        return "accepted" if added[1] else "unchanged"

    def refresh(self) -> bool:
        """Query the key service for the current CRL and policy now (blocking).

        Every reply is verified; the first valid one of each ends that query.

        Returns:
            Whether a valid CRL or policy came back (current or new).
        """
        got = False
        for key, kind in ((KE_CRL, "crl"), (KE_POLICY, "policy")):
            try:
                for payload in iter_replies(self._session, key, timeout=self._timeout):
                    if self._apply(kind, payload) != "refused":
                        got = True
                        break
            except TransportError:
                self._count("errors")
        return got

    # --- on-demand certificates -------------------------------------------------------------

    def fetch_sender(self, sender_id: bytes) -> bool:
        """Make sure the trust store knows ``sender_id``, asking the key service if needed.

        The secure subscriber's ``on_unknown_sender`` hook. Blocking (up to
        ``query_timeout``): call it off the Zenoh callback threads. Bounded: one
        query per id per ``fetch_interval``, concurrent calls for one id share a
        query, an id whose fetch failed is not queried again for ``failed_ttl``,
        and while ``max_failed_ids`` such ids are remembered no new id is queried.

        Returns:
            ``True`` once the trust store knows the sender (possibly revoked: the
            receiver then rejects it as such); ``False`` otherwise.
        """
        if not isinstance(sender_id, bytes | bytearray | memoryview):
            return False
        sid = bytes(sender_id)
        if len(sid) != 16:
            return False
        if self._trust.peer(sid) is not None:
            return True
        now = time.monotonic()
        with self._fetch_lock:
            waiter = self._inflight.get(sid)
            if waiter is None:
                refuse = self._limited(sid, now)
                if refuse:
                    self._count("fetch_limited")
                    return False
                mine = threading.Event()
                self._inflight[sid] = mine
                self._recent[sid] = now
                self._recent.move_to_end(sid)
        if waiter is not None:
            waiter.wait(self._timeout + 1.0)
            return self._trust.peer(sid) is not None
        found = False
        try:
            for payload in iter_replies(self._session, f"{KE_CERT_ID}/{sid.hex()}",
                                        timeout=self._timeout):
                if self._add_cert(payload, sid) is not None:
                    found = True
                    break
                self._count("fetch_refused")
        except TransportError:
            self._count("errors")
        finally:
            with self._fetch_lock:
                if not found and self._trust.peer(sid) is None:
                    self._failed[sid] = time.monotonic() + self._failed_ttl
                    self._failed.move_to_end(sid)
                del self._inflight[sid]
            mine.set()
        self._count("fetch_ok" if found else "fetch_failed")
        return found or self._trust.peer(sid) is not None

    def _limited(self, sid: bytes, now: float) -> bool:
        """Whether to answer ``sid`` without a query (caller holds the fetch lock)."""
        while self._failed and next(iter(self._failed.values())) <= now:
            self._failed.popitem(last=False)  # expiries are in insertion order
        while self._recent and now - next(iter(self._recent.values())) >= self._fetch_interval:
            self._recent.popitem(last=False)
        if sid in self._failed:
            return True
        last = self._recent.get(sid)
        if last is not None and now - last < self._fetch_interval:
            return True
        return len(self._failed) >= self._max_failed

    def fetch_name(self, name: str) -> int:
        """Fetch every certificate of node ``name`` from the key service (blocking).

        Returns:
            How many verified certificates were added or already known.

        Raises:
            KeyringValueError: not a valid node name.
        """
        validate_name(name)
        n = 0
        try:
            for payload in iter_replies(self._session, f"{KE_CERT_NAME}/{name}",
                                        timeout=self._timeout):
                added = self._add_cert(payload)
                if added is not None and added[0].name == name:
                    n += 1
                else:
                    self._count("fetch_refused")
        except TransportError:
            self._count("errors")
        return n

    def __repr__(self) -> str:
        return f"TrustSync(authority={self._trust.authority.name!r}, synced={self.synced})"
