"""Keep a node's trust store and policy current from the key service (node side).

:class:`TrustSync` subscribes to ``@skyseal/ks/updates/**``, applies each CRL,
policy and certificate on a worker thread after verifying it against the
pinned authority, and queries the service on its own schedule: at start, then
every ``refresh_interval``. Older serials never win:
:class:`skyseal.keyring.RevocationStore` and :class:`skyseal.keyring.PolicyStore`
refuse them, and the refusal is counted.

A flood on the update keys cannot withhold a revocation (docs/keyservice.md,
"Trust sync"). The Zenoh callback screens every sample before anything is
queued, with a hash and a header read and no signature check: a copy of the
current document, a document that claims a number not above the newest
verified one, and one already refused are dropped and counted there. What
remains waits in one slot per kind (CRL, policy) that keeps only the newest
claim, so the worker verifies the newest document first and never a backlog.
The refresh runs when it is due whatever is pending, and :meth:`TrustSync.sync_age`
counts from the last document actually verified as new or as the service's
answer to a query, never from a copy that anyone could replay.

:meth:`TrustSync.fetch_sender` is the ``on_unknown_sender`` hook of the secure
subscriber: it fetches an unknown sender's certificate on demand, bounded so
that junk sender ids cannot cause unbounded queries.

A :class:`~skyseal.transport.SecureNode` makes and owns one of these unless it
is handed one (``trust_sync=``, e.g. with ``keystore=`` so that updates are
recorded) or told ``NodeOptions(static_trust=True)``; a TrustSync also works
on its own, for code that keeps trust stores without a node.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
from collections import Counter, OrderedDict
from types import TracebackType
from typing import Final, Protocol

from cryptography import x509

from skyseal.keyring import (
    AnchoredPolicyStore,
    AuthorityTransition,
    CertificateError,
    FleetTrust,
    KeyringValueError,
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
    KE_PREFIX,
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

__all__ = ["KE_TRANSITION", "KE_UPDATE_TRANSITION", "MAX_TRANSITION", "TrustSync"]

_log = logging.getLogger("skyseal.transport")

KE_TRANSITION: Final = f"{KE_PREFIX}/transition"
"""The key service's authority rotation under way (docs/keyservice.md), PEM."""
KE_UPDATE_TRANSITION: Final = f"{KE_UPDATES}/transition"
MAX_TRANSITION: Final = 64 << 10


class _Closable(Protocol):
    """A declared Zenoh entity (what :meth:`Session.subscribe` returns)."""

    def close(self) -> None: ...


_KINDS: Final = {KE_UPDATE_CRL: "crl", KE_UPDATE_POLICY: "policy", KE_UPDATE_CERT: "cert",
                  KE_UPDATE_TRANSITION: "transition"}
_LIMITS: Final = {"crl": MAX_CRL, "policy": MAX_POLICY, "cert": MAX_CERT,
                  "transition": MAX_TRANSITION}
_UNSYNCED_RETRY: Final = 0.5
_KNOWN_MAX: Final = 256
"""Digests remembered as not worth verifying (refused, older, or an applied certificate)."""
_POLICY_MAGIC: Final = b"SKSP"
_POLICY_SERIAL: Final = slice(8, 16)
"""Where a signed policy document states its serial (big-endian; docs/keystore.md)."""


def _claimed(kind: str, payload: bytes) -> int | None:
    """The serial a CRL or policy *claims*, read without any signature check; ``None``: unreadable.

    Only ever used to drop or to order documents before verification: a forged
    claim cannot get anything accepted, the worker verifies whatever it takes.
    """
    if kind == "policy":
        if len(payload) < _POLICY_SERIAL.stop or payload[:4] != _POLICY_MAGIC:
            return None
        return int.from_bytes(payload[_POLICY_SERIAL], "big")
    try:  # DER, as the service publishes it; cryptography parses the extension, no signature
        crl = x509.load_der_x509_crl(payload)
        return crl.extensions.get_extension_for_class(x509.CRLNumber).value.crl_number
    except (ValueError, x509.ExtensionNotFound):
        return None


class TrustSync:
    """Feed a :class:`FleetTrust` and a :class:`PolicyStore` from the key service.

    A context manager: entering declares the subscriber, fetches the current
    policy and CRL (one query each, up to ``query_timeout``) and starts the
    worker; leaving stops it. The session stays the caller's.

    Counters (:meth:`counters`), for ``kind`` in ``crl``, ``policy``, ``cert``,
    ``transition`` (an authority rotation, learned before the CRL and policy):
    ``<kind>_accepted``; ``<kind>_unchanged`` (the current document again);
    ``<kind>_refused`` (invalid, another authority's, or older than the current
    one); ``<kind>_prechecked`` (of the unchanged and refused, those decided on
    Zenoh's callback thread from a hash or the claimed serial, never queued);
    ``<kind>_coalesced`` (never verified because an identical or newer document
    was pending or being verified: a copy of it, or the pending one a newer
    claim replaced). Then ``dropped`` (certificates pending beyond
    ``queue_size``); ``refreshes`` (periodic queries run); ``fetch_ok``,
    ``fetch_failed``, ``fetch_limited`` (:meth:`fetch_sender` answered without
    a query), ``fetch_refused`` (a served certificate did not verify or was for
    another sender); ``errors``.
    """

    __slots__ = (
        "_busy",
        "_certs",
        "_count_lock",
        "_counts",
        "_failed",
        "_failed_ttl",
        "_fetch_interval",
        "_fetch_lock",
        "_inflight",
        "_keystore",
        "_known",
        "_last_sync",
        "_max_failed",
        "_pending",
        "_policies",
        "_queue_size",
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
        "_wake",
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
            queue_size: new certificates waiting for the worker; more are dropped (and
                counted). A CRL or policy never waits in a queue: one slot per kind holds
                the newest claim.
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
        self._queue_size = int(queue_size)
        # Guarded by _wake: the newest pending CRL and policy, (claimed serial, digest,
        # payload); the digest of the one each kind's worker verifies now; pending
        # certificates by digest; digests not worth verifying (value: the outcome).
        self._wake = threading.Condition()
        self._pending: dict[str, tuple[int, bytes, bytes]] = {}
        self._busy: dict[str, bytes] = {}
        self._certs: OrderedDict[bytes, bytes] = OrderedDict()
        self._known: OrderedDict[bytes, str] = OrderedDict()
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
        with self._wake:
            self._wake.notify_all()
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
        """Seconds since the key service was last heard from for sure; ``None``: never.

        The clock restarts only when a CRL or policy is *verified* and is either
        newer than the one held (from a publication or an answer) or the answer
        to one of this node's own queries (the periodic refresh, every
        ``refresh_interval``). A copy of the current document on the update keys
        does not restart it: anyone on the path could replay one. So with the
        service reachable the age stays below about ``refresh_interval`` plus two
        ``query_timeout``; an age well beyond that (say twice ``refresh_interval``)
        means the service is not getting through and a revocation could be held
        back, worth an alert.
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
        # Zenoh callback: screen and hand off; never verify or block here.
        kind = _KINDS.get(keyexpr)
        if kind is None:
            return
        try:
            self._screen(kind, payload)
        except Exception as exc:  # noqa: BLE001 - outermost Zenoh callback boundary: count, report, drop the sample
            self._count("errors")
            _log.error("trust sync: %s screening a %s update", type(exc).__name__, kind)

    def _current(self, kind: str) -> tuple[int, bytes] | None:
        """The held document's ``(serial, digest)``: the newest verified one."""
        if kind == "crl":
            crl = self._trust.revocations.current
            return None if crl is None else (crl.number, crl.digest)
        policy = self._policies.current
        return None if policy is None else (policy.serial, policy.digest)

    def _remember(self, digest: bytes, outcome: str) -> None:
        """Remember ``digest`` as not worth verifying again (caller holds ``_wake``)."""
        self._known[digest] = outcome
        self._known.move_to_end(digest)
        while len(self._known) > _KNOWN_MAX:
            self._known.popitem(last=False)

    def _prechecked(self, kind: str, outcome: str) -> None:
        self._count(f"{kind}_{outcome}")
        self._count(f"{kind}_prechecked")

    def _screen(self, kind: str, payload: bytes) -> None:
        """Drop what cannot be new without verifying it; keep the newest claim pending.

        Cheapest check first: size, then one SHA-256 (a copy of the current
        document, or of one already refused), then the claimed serial (a header
        read), then the pending slot. Nothing here trusts a claim with more than
        a place in the slot: the worker verifies what it takes.
        """
        if len(payload) > _LIMITS[kind]:
            self._prechecked(kind, "refused")
            return
        digest = hashlib.sha256(payload).digest()
        if kind == "cert":
            self._screen_cert(digest, payload)
            return
        if kind == "transition":
            self._screen_transition(digest, payload)
            return
        current = self._current(kind)
        if current is not None and digest == current[1]:
            self._prechecked(kind, "unchanged")  # the periodic re-publication, or a replay
            return
        with self._wake:
            known = self._known.get(digest)
        if known is not None:
            self._prechecked(kind, known)
            return
        claim = _claimed(kind, payload)
        if claim is None or (current is not None and claim <= current[0]):
            with self._wake:
                self._remember(digest, "refused")
            self._prechecked(kind, "refused")  # unreadable, or not newer than what is held
            return
        with self._wake:
            pending = self._pending.get(kind)
            if self._busy.get(kind) == digest or (pending is not None and (
                    pending[1] == digest or pending[0] >= claim)):
                coalesced = True  # a copy of what is pending, or not newer than it
            else:
                coalesced = pending is not None  # the pending one is superseded
                self._pending[kind] = (claim, digest, payload)
                self._wake.notify()
        if coalesced:
            self._count(f"{kind}_coalesced")

    def _screen_transition(self, digest: bytes, payload: bytes) -> None:
        held = self._trust.anchors.transition
        if held is not None and held.digest == digest:
            self._prechecked("transition", "unchanged")
            return
        with self._wake:
            known = self._known.get(digest)
            if known is None:
                pending = self._pending.get("transition")
                coalesced = self._busy.get("transition") == digest or pending is not None
                if pending is None or pending[1] != digest:
                    self._pending["transition"] = (0, digest, payload)
                    self._wake.notify()
        if known is not None:
            self._prechecked("transition", known)
        elif coalesced:
            self._count("transition_coalesced")

    def _screen_cert(self, digest: bytes, payload: bytes) -> None:
        with self._wake:
            known = self._known.get(digest)
            if known is None:
                if digest in self._certs:
                    outcome = "coalesced"
                elif len(self._certs) >= self._queue_size:
                    outcome = "dropped"
                else:
                    self._certs[digest] = payload
                    self._wake.notify()
                    return
        if known is not None:
            self._prechecked("cert", known)
        elif outcome == "dropped":
            self._count("dropped")
        else:
            self._count("cert_coalesced")

    def _take(self) -> tuple[str, bytes, bytes] | None:
        """The next update to verify, newest CRL first (caller holds ``_wake``)."""
        for kind in ("transition", "crl", "policy"):
            pending = self._pending.pop(kind, None)
            if pending is not None:
                self._busy[kind] = pending[1]
                return kind, pending[1], pending[2]
        if self._certs:
            digest, payload = self._certs.popitem(last=False)
            self._busy["cert"] = digest
            return "cert", digest, payload
        return None

    def _loop(self) -> None:
        # The refresh deadline is checked before every update, so however many
        # arrive it runs on time, at most one verification late.
        next_refresh = time.monotonic() + self._next_interval()
        while not self._stop.is_set():
            if time.monotonic() >= next_refresh:
                self._count("refreshes")
                try:
                    self.refresh()
                except Exception as exc:  # noqa: BLE001 - outermost loop of the thread: count, report, go on
                    self._count("errors")
                    _log.error("trust sync: %s during a refresh", type(exc).__name__)
                next_refresh = time.monotonic() + self._next_interval()
                continue
            with self._wake:
                item = self._take()
                if item is None:
                    self._wake.wait(max(0.0, next_refresh - time.monotonic()))
                    continue
            kind, digest, payload = item
            try:
                outcome = self._apply(kind, payload)
            except Exception as exc:  # noqa: BLE001 - outermost loop of the thread: count, report, go on
                self._count("errors")
                _log.error("trust sync: %s applying a %s update", type(exc).__name__, kind)
                outcome = "error"
            with self._wake:
                self._busy.pop(kind, None)
                if outcome == "refused" or (kind == "cert" and outcome == "unchanged"):
                    self._remember(digest, outcome)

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

    def _apply(self, kind: str, payload: bytes, *, answer: bool = False) -> str:
        """``accepted``, ``unchanged`` or ``refused`` (and counted as ``<kind>_<outcome>``).

        ``answer``: ``payload`` answers this node's own query, so a current
        document verified again also restarts :meth:`sync_age`.
        """
        if kind == "crl":
            outcome = self._apply_crl(payload)
        elif kind == "policy":
            outcome = self._apply_policy(payload)
        elif kind == "cert":
            outcome = self._apply_cert(payload)
        elif kind == "transition":
            outcome = self._apply_transition(payload)
        else:
            raise ValueError(f"unknown update kind {kind!r}")
        self._count(f"{kind}_{outcome}")
        if outcome != "refused" and kind not in ("cert", "transition"):
            if outcome == "accepted" or answer:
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

    def _apply_transition(self, payload: bytes) -> str:
        """Learn an authority rotation (verified against the authority trusted now)."""
        if len(payload) > MAX_TRANSITION:
            return "refused"
        try:
            transition = AuthorityTransition.from_pem(payload)
            policies = self._policies
            if (isinstance(policies, AnchoredPolicyStore)
                    and policies.anchors is not self._trust.anchors):
                policies.anchors.learn(transition)
            learned = self._trust.learn_transition(transition)
        except (CertificateError, KeyringValueError):
            return "refused"
        if not learned:
            return "unchanged"
        with self._wake:  # documents of the new authority refused before are worth a look now
            self._known.clear()
        if self._keystore is not None:
            try:
                self._keystore.learn_transition(transition)
            except KeystoreError:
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
        try:  # first: the new authority's CRL and policy verify only once it is known
            for payload in iter_replies(self._session, KE_TRANSITION, timeout=self._timeout):
                if self._apply("transition", payload) != "refused":
                    break
        except TransportError:
            self._count("errors")
        got = False
        for key, kind in ((KE_CRL, "crl"), (KE_POLICY, "policy")):
            try:
                for payload in iter_replies(self._session, key, timeout=self._timeout):
                    if self._apply(kind, payload, answer=True) != "refused":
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
