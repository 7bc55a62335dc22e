"""The key-distribution service (authority side): certificates, policy, CRL and enrollment.

A :class:`KeyService` answers Zenoh queries under ``@skyseal/ks/`` with the
fleet's public, authority-signed material and publishes every change of the
CRL and the policy on ``@skyseal/ks/updates/...`` (and again every
``publish_interval``), so that a :class:`skyseal.transport.TrustSync` on every
node applies a revocation within seconds. Nothing it serves needs an envelope:
certificates, policy and CRL are signed by the authority, and each node
verifies them against the authority it pinned. With an :class:`Authority` and
a :class:`TokenBook` it also enrolls new nodes over Zenoh (docs/keyservice.md,
"Enrollment"). Key expressions and formats: :mod:`skyseal.transport._ksproto`.

Cheap look-ups are answered on Zenoh's callback thread. An enrollment request's
proof (one Ed25519 signature check against a token's public proof key, held in
memory) is checked there too, before anything else is spent: only a request
with a valid proof reaches the per-token and global rate limits and the worker
thread that reads records, checks the CSR and issues. Junk therefore costs a
parse, a dictionary look-up and at most one signature check, and can refuse no
one else's enrollment.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import os
import queue
import threading
import time
from collections import Counter, OrderedDict
from collections.abc import Callable, Iterable
from types import TracebackType
from typing import Final, Protocol

from skyseal.crypto import VerifyKey
from skyseal.keyring import (
    DEFAULT_NODE_VALIDITY,
    AnchoredPolicyStore,
    AnchoredRevocationStore,
    Authority,
    AuthorityCertificate,
    AuthorityTransition,
    CertificateError,
    DiskTokenBook,
    EnrollmentError,
    Fleet,
    Grant,
    KeyringError,
    KeyringValueError,
    Keystore,
    KeystoreError,
    NodeCertificate,
    NodeRequest,
    Policy,
    PolicyError,
    PolicyStore,
    Revocation,
    RevocationError,
    RevocationList,
    RevocationReason,
    RevocationStore,
    RollbackError,
    TokenBook,
    TokenRecord,
    TrustAnchors,
    parse_grants,
)
from skyseal.transport._ksproto import (
    KE_AUTHORITY,
    KE_CERT_ID,
    KE_CERT_NAME,
    KE_CRL,
    KE_ENROLL,
    KE_POLICY,
    KE_UPDATE_CERT,
    KE_UPDATE_CRL,
    KE_UPDATE_POLICY,
    EnrollRequest,
    EnrollStatus,
    KeyedLimiter,
    KeyServiceError,
    ProtocolError,
    TokenBucket,
    decode_request,
    encode_reply,
    encode_status,
)
from skyseal.transport._session import Publisher, Query, Session
from skyseal.transport._trustsync import KE_TRANSITION, KE_UPDATE_TRANSITION
from skyseal.transport.errors import TransportError

__all__ = ["KeyService", "KeyServiceEvent"]


class _Closable(Protocol):
    """A declared Zenoh entity (what :meth:`Session.serve` returns)."""

    def close(self) -> None: ...


_QUEUE_MAX: Final = 16
_NONCES_PER_TOKEN: Final = 64  # a node makes ~15 attempts in enroll()'s default 10 s
_NONCE_TOKENS: Final = 4096
_SETTLE_NS: Final = 2_000_000_000  # a directory mtime this recent may hide a newer change
_REPORT_RATE: Final = 1.0  # refusal events before a valid proof: per second...
_REPORT_BURST: Final = 10  # ...and burst; the rest are counted only (``unreported``)
_HEX: Final = frozenset("0123456789abcdef")


def _utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _last_chunk(keyexpr: str) -> str:
    return keyexpr.rsplit("/", 1)[-1]


def _hex_id(chunk: str) -> bytes | None:
    if len(chunk) != 32 or not set(chunk) <= _HEX:
        return None
    return bytes.fromhex(chunk)


_Refusal = tuple[EnrollStatus, bytes | None]
"""A refusal decided before the worker: the status to send, and the token id the request named."""


class _ProofKeys:
    """Token id -> the token's public proof key, in memory: no disk read per request.

    A :class:`DiskTokenBook` is listed again only when its directory changed (or
    changed so recently that the mtime may hide a newer change), and then only
    the new records are read; a record that cannot be loaded (corrupt, the old
    format, bad permissions) is reported once through ``on_bad`` and tried again
    at the next change. Any other book is asked on a miss (it should answer from
    memory, as :class:`skyseal.keyring.MemoryTokenBook` does). A proof key never
    changes for a given id, so a cached key stays right; whether the token is
    unused, unexpired and still there is read from the book after the proof.
    """

    __slots__ = ("_bad", "_book", "_keys", "_lock", "_on_bad", "_scanned", "_settled")

    def __init__(self, book: TokenBook, on_bad: Callable[[bytes, str], None]) -> None:
        self._book = book
        self._on_bad = on_bad
        self._keys: dict[bytes, VerifyKey] = {}
        self._bad: dict[bytes, str] = {}
        self._lock = threading.Lock()
        self._scanned: tuple[int, int] | None = None  # the directory's stamp at the last scan
        self._settled = False  # ...and whether its mtime was old enough then

    def get(self, token_id: bytes) -> VerifyKey | None:
        """The proof key of ``token_id``'s record, or ``None`` (unknown or unusable)."""
        key = self._keys.get(token_id)
        if key is not None:
            return key
        if isinstance(self._book, DiskTokenBook):
            self._rescan(self._book)
            return self._keys.get(token_id)
        try:
            record = self._book.get(token_id)
        except (EnrollmentError, KeystoreError):
            return None
        if record is None:
            return None
        key = record.verify_key
        self._keys[token_id] = key
        return key

    def is_bad(self, token_id: bytes) -> bool:
        """Whether a record with this id exists but cannot be used (reported already)."""
        return token_id in self._bad

    def _rescan(self, book: DiskTokenBook) -> None:
        try:
            st = os.stat(book.directory)
        except OSError:
            return
        stamp = (st.st_mtime_ns, st.st_ino)
        if stamp == self._scanned and self._settled:
            return
        changed = stamp != self._scanned
        with self._lock:
            try:
                names = os.listdir(book.directory)
            except OSError:
                return
            fresh: list[tuple[bytes, str]] = []
            for name in names:
                stem, dot, ext = name.partition(".")
                if ext != "json" or not dot or len(stem) != 32 or not set(stem) <= _HEX:
                    continue
                tid = bytes.fromhex(stem)
                if tid in self._keys or (tid in self._bad and not changed):
                    continue
                try:
                    record = book.get(tid)
                except (EnrollmentError, KeystoreError) as exc:
                    if self._bad.get(tid) != str(exc):
                        fresh.append((tid, str(exc)))
                    self._bad[tid] = str(exc)
                    continue
                if record is not None:
                    self._keys[tid] = record.verify_key
                    self._bad.pop(tid, None)
            self._scanned = stamp
            self._settled = time.time_ns() - st.st_mtime_ns > _SETTLE_NS
        for tid, why in fresh:
            self._on_bad(tid, why)


class _Nonces:
    """The nonces of requests with a valid proof, per token: a replayed request is not spent."""

    __slots__ = ("_lock", "_seen")

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._seen: OrderedDict[bytes, OrderedDict[bytes, None]] = OrderedDict()

    def fresh(self, token_id: bytes, nonce: bytes) -> bool:
        """Record ``nonce`` for ``token_id``; ``False`` if it was seen already."""
        with self._lock:
            seen = self._seen.get(token_id)
            if seen is None:
                seen = self._seen[token_id] = OrderedDict()
                while len(self._seen) > _NONCE_TOKENS:
                    self._seen.popitem(last=False)
            else:
                self._seen.move_to_end(token_id)
            if nonce in seen:
                return False
            seen[nonce] = None
            while len(seen) > _NONCES_PER_TOKEN:
                seen.popitem(last=False)
            return True


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class KeyServiceEvent:
    """Something the operator should see; ``str(event)`` is one line (what the CLI prints).

    Attributes:
        kind: ``enrolled``, ``resent`` (a retry got its certificate again),
            ``refused`` (an enrollment), ``revoked`` (one certificate), ``policy``
            (a new policy is current) or ``error``.
        name: the node concerned, when known.
        role: its role, when known.
        serial: certificate serial (hex), or the policy serial.
        token: the enrollment token id (hex), for enrollment events.
        detail: the reason (for ``refused`` and ``error``).
    """

    kind: str
    name: str | None = None
    role: str | None = None
    serial: str | None = None
    token: str | None = None
    detail: str = ""

    def __str__(self) -> str:
        parts = [self.kind]
        if self.name is not None:
            parts.append(self.name)
        if self.role is not None:
            parts.append(f"role={self.role}")
        if self.serial is not None:
            parts.append(f"serial={self.serial}")
        if self.token is not None:
            parts.append(f"token={self.token}")
        if self.detail:
            parts.append(f"({self.detail})")
        return " ".join(parts)


_REASON_TEXT: Final = {
    EnrollStatus.REFUSED: "unknown token or invalid proof",
    EnrollStatus.USED: "token already used",
    EnrollStatus.EXPIRED: "token expired",
    EnrollStatus.MISMATCH: "request name/role differ from the token's",
    EnrollStatus.MALFORMED: "malformed request",
    EnrollStatus.BUSY: "rate limited",
    EnrollStatus.UNAVAILABLE: "service cannot enroll",
}


class KeyService:
    """Serve a fleet's certificates, policy and CRL over Zenoh; enroll new nodes.

    A context manager: ``with KeyService(...) as service:`` declares the
    queryables and publishers and starts the worker threads; leaving it
    undeclares them. The session stays the caller's.

    Counters (:meth:`counters`): ``served`` (replies to look-ups), ``published``,
    ``enrolled``, ``resent``, ``refused_<status>`` per refusal reason (e.g.
    ``refused_refused``, ``refused_used``, ``refused_busy``), ``bad_proof``,
    ``unknown_token``, ``bad_record`` (a record that cannot be used, e.g. the old
    format), ``replayed`` (a valid request seen before), ``unreported`` (refusals
    before a valid proof beyond the event rate), ``errors``.
    """

    __slots__ = (
        "_anchors",
        "_authority",
        "_by_id",
        "_by_name",
        "_clock",
        "_count_lock",
        "_counts",
        "_crls",
        "_global",
        "_handles",
        "_interval",
        "_issuer",
        "_keystore",
        "_keystore_stamp",
        "_lock",
        "_nonces",
        "_on_event",
        "_per_token",
        "_policies",
        "_proof_keys",
        "_pubs",
        "_queue",
        "_report",
        "_session",
        "_started",
        "_stop",
        "_threads",
        "_tokens",
        "_validity",
    )

    def __init__(
        self,
        session: Session,
        authority: AuthorityCertificate,
        *,
        certificates: Iterable[NodeCertificate] = (),
        policy: Policy | None = None,
        revocations: RevocationList | None = None,
        issuer: Authority | None = None,
        tokens: TokenBook | None = None,
        keystore: Keystore | None = None,
        publish_interval: float = 1.0,
        node_validity: dt.timedelta = DEFAULT_NODE_VALIDITY,
        enroll_rate: float = 5.0,
        enroll_burst: int = 10,
        token_rate: float = 0.2,
        token_burst: int = 3,
        on_event: Callable[[KeyServiceEvent], None] | None = None,
        clock: Callable[[], dt.datetime] = _utcnow,
        transition: AuthorityTransition | None = None,
    ) -> None:
        """A service for ``authority``'s fleet (not started yet).

        Args:
            session: the Zenoh session to serve on.
            authority: the fleet's root certificate (served, and what everything is checked
                against).
            certificates: issued node certificates to serve (each verified).
            policy: the current signed policy.
            revocations: the current CRL.
            issuer: the authority with its private key: needed to enroll, :meth:`revoke`
                and :meth:`set_policy`.
            tokens: the token book; with ``issuer``, enables enrollment.
            keystore: the authority's :class:`skyseal.keyring.Keystore`: issued
                certificates, CRLs and policies are recorded in it, and changes made
                to it by other processes (``skyseal keys revoke``) are picked up.
            publish_interval: seconds between periodic publications of CRL and policy.
            node_validity: the validity of certificates issued by enrollment.
            enroll_rate: enrollment requests with a valid proof per second, all tokens
                together...
            enroll_burst: ...with this burst.
            token_rate: enrollment requests with a valid proof per second for one token...
            token_burst: ...with this burst. Requests without a valid proof spend
                neither limit (they are refused before it, at the cost of one
                signature check at most).
            on_event: called with each :class:`KeyServiceEvent` (from a worker thread, or
                Zenoh's callback thread for a refusal before the proof: it must not block).
            clock: the current time (token expiry, issuing).
            transition: the authority rotation to ``authority`` under way, if any
                (docs/keystore.md, "Authority rotation"): served on
                ``@skyseal/ks/transition`` and published with the CRL and policy;
                certificates of its old authority are served too.

        Raises:
            CertificateError: a certificate is not from ``authority``.
            PolicyError, RevocationError: policy or CRL not from ``authority``.
            KeyringValueError: ``issuer`` is another authority, ``tokens`` without
                ``issuer``, or bad intervals.
        """
        if issuer is not None and issuer.certificate != authority:
            raise KeyringValueError("issuer is another authority than the one served")
        if tokens is not None and issuer is None:
            raise KeyringValueError("enrollment needs the authority's key (issuer)")
        if not publish_interval > 0:
            raise KeyringValueError("publish_interval must be positive")
        self._session = session
        self._authority = authority
        self._issuer = issuer
        self._tokens = tokens
        self._keystore = keystore
        self._interval = float(publish_interval)
        self._validity = node_validity
        self._on_event = on_event
        self._clock = clock
        self._lock = threading.RLock()
        self._count_lock = threading.Lock()
        self._counts: Counter[str] = Counter()
        self._by_id: dict[bytes, NodeCertificate] = {}
        self._by_name: dict[str, dict[int, NodeCertificate]] = {}
        self._anchors = TrustAnchors(authority, transition=transition)
        if self._anchors.current != authority:
            raise KeyringValueError("the transition served must lead to the service's authority")
        self._crls: RevocationStore = AnchoredRevocationStore(self._anchors, revocations)
        self._policies: PolicyStore = AnchoredPolicyStore(self._anchors, policy)
        self._global = TokenBucket(enroll_rate, enroll_burst)
        self._per_token = KeyedLimiter(token_rate, token_burst, max_keys=1024)
        self._report = TokenBucket(_REPORT_RATE, _REPORT_BURST)
        self._proof_keys = _ProofKeys(tokens, self._bad_record) if tokens is not None else None
        self._nonces = _Nonces()
        self._queue: queue.Queue[tuple[Query, EnrollRequest] | None] = queue.Queue(_QUEUE_MAX)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._handles: list[_Closable] = []
        self._pubs: dict[str, Publisher] = {}
        self._started = False
        self._keystore_stamp: tuple[object, ...] = ()
        for cert in certificates:
            self._add(cert)
        if self._keystore is not None:
            self._keystore_stamp = self._stamp()

    # --- construction from the keyring -------------------------------------------------

    @classmethod
    def from_keystore(cls, session: Session, keystore: Keystore, *,
                      passphrase: bytes | None = None, **options: object) -> KeyService:
        """A service over an authority keystore: its certificates, policy, CRL and tokens.

        Raises:
            KeystoreError: no authority in the keystore, or unreadable files.
            PassphraseError: the authority key needs a passphrase.
        """
        issuer = keystore.load_authority(passphrase=passphrase)
        return cls(
            session, issuer.certificate, certificates=keystore.issued(),
            policy=keystore.policy(), revocations=keystore.revocations(), issuer=issuer,
            tokens=keystore.tokens(), keystore=keystore, transition=keystore.transition(),
            **options,  # type: ignore[arg-type]  # forwarded as is; __init__ checks them
        )

    @classmethod
    def from_fleet(cls, session: Session, fleet: Fleet, **options: object) -> KeyService:
        """A service over an in-memory :class:`Fleet` (its state as of now; demos, tests)."""
        certs = [c for p in fleet.trust.peers()
                 if (c := fleet.trust.certificate(p.sender_id)) is not None]
        return cls(
            session, fleet.authority.certificate, certificates=certs,
            policy=fleet.policies.current, revocations=fleet.trust.revocations.current,
            issuer=fleet.authority, tokens=fleet.tokens,
            transition=fleet.trust.anchors.transition,
            **options,  # type: ignore[arg-type]  # forwarded as is; __init__ checks them
        )

    # --- life cycle ----------------------------------------------------------------------

    def start(self) -> KeyService:
        """Declare queryables and publishers, start the threads, publish once (idempotent)."""
        with self._lock:
            if self._started:
                return self
            s = self._session
            try:
                for key in (KE_UPDATE_CRL, KE_UPDATE_POLICY, KE_UPDATE_CERT,
                            KE_UPDATE_TRANSITION):
                    self._pubs[key] = s.publisher(key)
                self._handles += [
                    s.serve(f"{KE_CERT_ID}/*", self._on_cert_id),
                    s.serve(f"{KE_CERT_NAME}/*", self._on_cert_name),
                    s.serve(KE_AUTHORITY, self._on_authority),
                    s.serve(KE_POLICY, self._on_policy),
                    s.serve(KE_CRL, self._on_crl),
                    s.serve(KE_TRANSITION, self._on_transition),
                ]
                if self._tokens is not None:
                    self._handles.append(s.serve(f"{KE_ENROLL}/*", self._on_enroll))
            except TransportError:
                self._undeclare()
                raise
            self._started = True
            ticker = threading.Thread(target=self._tick_loop, name="skyseal-ks-tick",
                                      daemon=True)
            self._threads.append(ticker)
            if self._tokens is not None:
                self._threads.append(threading.Thread(
                    target=self._enroll_loop, name="skyseal-ks-enroll", daemon=True))
            for t in self._threads:
                t.start()
        self.publish()
        return self

    def close(self) -> None:
        """Stop the threads and undeclare everything (idempotent); the session stays open."""
        with self._lock:
            if not self._started or self._stop.is_set():
                return
            self._stop.set()
        with_worker = self._tokens is not None
        if with_worker:
            while True:  # make room for the sentinel: queued queries are dropped unanswered
                try:
                    self._queue.put_nowait(None)
                    break
                except queue.Full:
                    self._drop_one()
        for t in self._threads:
            t.join(timeout=5.0)
        self._undeclare()
        while self._drop_one():
            pass

    def _drop_one(self) -> bool:
        try:
            self._queue.get_nowait()
        except queue.Empty:
            return False
        return True

    def _undeclare(self) -> None:
        for h in self._handles:
            h.close()
        for p in self._pubs.values():
            p.close()
        self._handles.clear()
        self._pubs.clear()

    def __enter__(self) -> KeyService:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # --- state -----------------------------------------------------------------------------

    @property
    def authority(self) -> AuthorityCertificate:
        """The fleet's root certificate."""
        return self._authority

    @property
    def transition(self) -> AuthorityTransition | None:
        """The authority rotation served, if any."""
        return self._anchors.transition

    @property
    def revocations(self) -> RevocationList | None:
        """The current CRL."""
        return self._crls.current

    @property
    def policy(self) -> Policy | None:
        """The current policy."""
        return self._policies.current

    def certificates(self) -> list[NodeCertificate]:
        """Every certificate served, by name then serial."""
        with self._lock:
            certs = [c for by_serial in self._by_name.values() for c in by_serial.values()]
        return sorted(certs, key=lambda c: (c.name, c.serial))

    def counters(self) -> dict[str, int]:
        """A snapshot of the counters (see the class docstring)."""
        with self._count_lock:
            return dict(self._counts)

    def _count(self, what: str, n: int = 1) -> None:
        with self._count_lock:
            self._counts[what] += n

    def _event(self, event: KeyServiceEvent) -> None:
        if self._on_event is None:
            return
        try:
            self._on_event(event)
        except Exception:  # noqa: BLE001 - the caller's hook must not stop the service
            self._count("errors")

    def _add(self, cert: NodeCertificate) -> bool:
        self._anchors.verify(cert, check_retired=False)  # the old authority's too, in a rotation
        with self._lock:  # copy on write: the Zenoh callbacks read without the lock
            by_serial = self._by_name.get(cert.name, {})
            if cert.serial in by_serial:
                return False
            self._by_name = {**self._by_name, cert.name: {**by_serial, cert.serial: cert}}
            old = self._by_id.get(cert.sender_id)
            if old is None or old.not_before <= cert.not_before:
                self._by_id = {**self._by_id, cert.sender_id: cert}
        return True

    def add_certificate(self, cert: NodeCertificate) -> bool:
        """Serve one more certificate and announce it on ``@skyseal/ks/updates/cert``.

        Returns:
            ``False`` if it was served already.

        Raises:
            CertificateError: not from this service's authority.
        """
        if not self._add(cert):
            return False
        self._put(KE_UPDATE_CERT, cert.to_der())
        return True

    # --- updates -----------------------------------------------------------------------------

    def update_crl(self, crl: RevocationList | bytes) -> bool:
        """Make ``crl`` current and publish it at once.

        Returns:
            ``True`` if it changed the current list; ``False`` if it is the current one.

        Raises:
            RevocationError: not a CRL of this authority.
            RollbackError: older than (or conflicting with) the current one.
        """
        with self._lock:
            old = self._crls.current
            if not self._crls.update(crl):
                return False
            new = self._crls.current
            assert new is not None
            newly = new.serials - (old.serials if old is not None else frozenset())
            by_serial = {c.serial: c for c in self.certificates()}
        self._put(KE_UPDATE_CRL, new.to_der())
        for serial in sorted(newly):
            c = by_serial.get(serial)
            self._event(KeyServiceEvent(kind="revoked", name=c.name if c else None,
                                        role=c.role if c else None, serial=f"{serial:x}",
                                        detail=f"CRL {new.number}"))
        return True

    def update_policy(self, policy: Policy | bytes) -> bool:
        """Make ``policy`` current and publish it at once.

        Returns:
            ``True`` if it changed the current policy; ``False`` if it is the current one.

        Raises:
            PolicyError: not a policy of this authority.
            RollbackError: older than (or conflicting with) the current one.
        """
        with self._lock:
            if not self._policies.update(policy):
                return False
            new = self._policies.current
            assert new is not None
        self._put(KE_UPDATE_POLICY, new.to_bytes())
        self._event(KeyServiceEvent(kind="policy", serial=str(new.serial),
                                    detail=f"{len(new.grants)} grants"))
        return True

    def _need_issuer(self) -> Authority:
        if self._issuer is None:
            raise KeyServiceError("this key service has no authority key (issuer)")
        return self._issuer

    def revoke(self, who: str | NodeCertificate | int, *,
               reason: RevocationReason = RevocationReason.UNSPECIFIED) -> RevocationList:
        """Revoke a node (every certificate of a name), one certificate, or a serial.

        The new CRL is recorded in the keystore (if any) and published at once.

        Raises:
            KeyServiceError: no issuer.
            KeyringValueError: nothing served matches ``who``.
        """
        issuer = self._need_issuer()
        if isinstance(who, NodeCertificate):
            serials = {who.serial}
        elif isinstance(who, int):
            serials = {who}
        else:
            serials = {c.serial for c in self.certificates() if c.name == who}
        if not serials or not all(isinstance(s, int) and s > 0 for s in serials):
            raise KeyringValueError(f"no certificate served here matches {who!r}")
        with self._lock:
            if self._keystore is not None:
                crl = self._keystore.revoke(issuer, serials, reason=reason, now=self._clock())
            else:
                current = self._crls.current
                entries = {e.serial: e for e in (current.entries if current else ())}
                when = self._clock()
                for s in serials:
                    entries.setdefault(s, Revocation(serial=s, revoked_at=when, reason=reason))
                number = 1 if current is None else current.number + 1
                crl = issuer.revocation_list(entries.values(), number=number, now=when)
            self.update_crl(crl)
        return crl

    def set_policy(self, grants: Iterable[Grant] | str) -> Policy:
        """Sign ``grants`` (or a TOML grants document) as the next policy and publish it.

        Raises:
            KeyServiceError: no issuer.
            PolicyError: invalid grants.
        """
        issuer = self._need_issuer()
        parsed = parse_grants(grants, source="policy") if isinstance(grants, str) else grants
        with self._lock:
            if self._keystore is not None:
                policy = self._keystore.publish_policy(issuer, parsed, now=self._clock())
            else:
                current = self._policies.current
                serial = 1 if current is None else current.serial + 1
                policy = issuer.sign_policy(parsed, serial=serial, now=self._clock())
            self.update_policy(policy)
        return policy

    # --- publishing ----------------------------------------------------------------------------

    def _put(self, key: str, payload: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            return  # not started (or closed): the next start publishes the state
        try:
            pub.put(payload)
            self._count("published")
        except TransportError:
            self._count("errors")

    def publish(self) -> None:
        """Publish the current CRL and policy now (also done every ``publish_interval``).

        The transition under way, if any, goes first: a node that pins the old
        authority needs it to verify the new authority's CRL and policy.
        """
        transition = self._anchors.transition
        if transition is not None:
            self._put(KE_UPDATE_TRANSITION, transition.to_pem())
        crl, policy = self._crls.current, self._policies.current
        if crl is not None:
            self._put(KE_UPDATE_CRL, crl.to_der())
        if policy is not None:
            self._put(KE_UPDATE_POLICY, policy.to_bytes())

    def _tick_loop(self) -> None:
        while not self._stop.wait(self._interval):
            try:
                self._reload()
                self.publish()
            except Exception as exc:  # noqa: BLE001 - outermost loop of the thread: report, go on
                self._count("errors")
                self._event(KeyServiceEvent(kind="error", detail=type(exc).__name__))

    def _stamp(self) -> tuple[object, ...]:
        ks = self._keystore
        if ks is None:
            return ()
        out: list[object] = []
        for p in (ks.authority_dir / "crl.pem", ks.authority_dir / "policy.bin",
                  ks.authority_dir / "issued"):
            try:
                st = os.stat(p)
            except OSError:
                out.append(None)
            else:
                out.append((st.st_mtime_ns, st.st_size, st.st_ino))
        return tuple(out)

    def _reload(self) -> None:
        """Pick up what another process wrote to the keystore (cheap when nothing did)."""
        ks = self._keystore
        if ks is None:
            return
        stamp = self._stamp()
        if stamp == self._keystore_stamp:
            return
        self._keystore_stamp = stamp
        try:
            for cert in ks.issued():
                if cert.serial not in self._by_name.get(cert.name, {}):
                    self.add_certificate(cert)
            crl = ks.revocations()
            if crl is not None:
                self.update_crl(crl)
            policy = ks.policy()
            if policy is not None:
                self.update_policy(policy)
        except (KeystoreError, CertificateError, RollbackError, PolicyError,
                RevocationError) as exc:
            self._count("errors")
            self._event(KeyServiceEvent(kind="error", detail=f"keystore reload: {exc}"))

    # --- look-ups (Zenoh callback threads: no blocking) --------------------------------------

    def _reply(self, q: Query, payload: bytes) -> None:
        try:
            q.reply(payload)
            self._count("served")
        except TransportError:
            self._count("errors")

    def _on_cert_id(self, q: Query) -> None:
        sid = _hex_id(_last_chunk(q.keyexpr))
        cert = self._by_id.get(sid) if sid is not None else None
        if cert is not None:
            self._reply(q, cert.to_der())

    def _on_cert_name(self, q: Query) -> None:
        name = _last_chunk(q.keyexpr)
        for cert in self._by_name.get(name, {}).values():
            self._reply(q, cert.to_der())

    def _on_authority(self, q: Query) -> None:
        self._reply(q, self._authority.to_der())

    def _on_transition(self, q: Query) -> None:
        transition = self._anchors.transition
        if transition is not None:
            self._reply(q, transition.to_pem())

    def _on_policy(self, q: Query) -> None:
        policy = self._policies.current
        if policy is not None:
            self._reply(q, policy.to_bytes())

    def _on_crl(self, q: Query) -> None:
        crl = self._crls.current
        if crl is not None:
            self._reply(q, crl.to_der())

    # --- enrollment ----------------------------------------------------------------------------

    def _bad_record(self, token_id: bytes, why: str) -> None:
        self._count("errors")
        self._event(KeyServiceEvent(kind="error", token=token_id.hex(), detail=why))

    def _on_enroll(self, q: Query) -> None:
        # Zenoh callback: memory only, at most one signature check; valid requests go on
        if self._stop.is_set():
            return
        verdict = self._admit(q.keyexpr, q.payload)
        if isinstance(verdict, EnrollRequest):
            try:
                self._queue.put_nowait((q, verdict))
            except queue.Full:
                self._answer(q, EnrollStatus.BUSY, token=verdict.token_id)
            return
        status, tid = verdict
        quiet = status is not EnrollStatus.BUSY and not self._report.take()
        self._answer(q, status, token=tid, report=not quiet)

    def _admit(self, keyexpr: str, payload: bytes) -> EnrollRequest | _Refusal:  # noqa: PLR0911 - one linear list of spec steps
        """Steps S1-S4 of docs/keyservice.md, "Enrollment": cheapest first, in memory.

        Returns the request to hand to the worker (its proof holds, it is not a
        replay, and both rate limits had room), or the refusal to send and the
        token id it names. Only a valid proof spends a rate limit.
        """
        keys = self._proof_keys
        if keys is None:
            return EnrollStatus.UNAVAILABLE, None
        # S1: well-formed, and for the token named in the key expression
        try:
            req = decode_request(payload)
        except ProtocolError:
            return EnrollStatus.MALFORMED, None
        tid = req.token_id
        if _hex_id(_last_chunk(keyexpr)) != tid:
            return EnrollStatus.MALFORMED, None
        # S2: the proof, against the record's public proof key (in memory)
        key = keys.get(tid)
        if key is None:
            self._count("bad_record" if keys.is_bad(tid) else "unknown_token")
            return EnrollStatus.REFUSED, tid
        if not req.proof_ok(key):
            self._count("bad_proof")
            return EnrollStatus.REFUSED, tid
        # S3: a valid request seen before (captured and replayed) spends nothing either
        if not self._nonces.fresh(tid, req.nonce):
            self._count("replayed")
            return EnrollStatus.REFUSED, tid
        # S4: rate limits, per token first (one holder's retries cannot drain the global one)
        if not self._per_token.take(tid) or not self._global.take():
            return EnrollStatus.BUSY, tid
        return req

    def _enroll_loop(self) -> None:
        while True:
            item = self._queue.get()
            if item is None or self._stop.is_set():
                return
            q, req = item
            try:
                self._enroll(q, req)
            except Exception as exc:  # noqa: BLE001 - outermost boundary: count, report, drop
                self._count("errors")
                self._event(KeyServiceEvent(kind="error", detail=f"enrollment: "
                                            f"{type(exc).__name__}"))
                self._answer(q, EnrollStatus.UNAVAILABLE)
            finally:
                del q, item  # the last references: dropping them finishes the Zenoh query

    def _answer(self, q: Query, status: EnrollStatus, *, token: bytes | None = None,
                name: str | None = None, role: str | None = None,
                detail: str | None = None, report: bool = True) -> None:
        self._count(f"refused_{status.name.lower()}")
        if status is not EnrollStatus.BUSY:  # a flood must not flood the operator's screen
            if report:
                self._event(KeyServiceEvent(kind="refused", name=name, role=role,
                                            token=token.hex() if token else None,
                                            detail=detail or _REASON_TEXT[status]))
            else:
                self._count("unreported")
        try:
            q.reply(encode_status(status))
        except TransportError:
            self._count("errors")

    def _enroll(self, q: Query, req: EnrollRequest) -> None:  # noqa: PLR0911 - one linear list of spec steps
        """The service side of docs/keyservice.md, "Enrollment", steps S5-S11 (worker thread;
        the proof holds)."""
        tokens, issuer = self._tokens, self._issuer
        assert tokens is not None
        assert issuer is not None
        tid = req.token_id
        # S5: the record as it is now (used? still there?)
        try:
            record = tokens.get(tid)
        except (EnrollmentError, KeystoreError):
            record = None
        if record is None or not req.proof_ok(record.verify_key):
            self._answer(q, EnrollStatus.REFUSED, token=tid)
            return
        # From here on the requester holds the token: it may be told why it is refused.
        # S6: a valid request for the token's name and role
        try:
            request = NodeRequest.from_pem(req.csr_der)
        except CertificateError:
            self._answer(q, EnrollStatus.MALFORMED, token=tid, name=record.name)
            return
        if (request.name, request.role) != (record.name, record.role):
            self._answer(q, EnrollStatus.MISMATCH, token=tid, name=record.name)
            return
        # S7: a used token: a retry of the same node gets its certificate again
        if record.used:
            self._resend_or_refuse(q, req, record, request)
            return
        # S8: expiry
        now = self._clock()
        if record.expired(now):
            self._answer(q, EnrollStatus.EXPIRED, token=tid, name=record.name)
            return
        # S9: never a second live identity: the name must hold no valid certificate now
        # (one may have been issued since the token was made); then issue (no side effect
        # yet) and consume the token atomically
        self._reload()
        crl = self._crls.current
        live = [c for c in self._by_name.get(record.name, {}).values()
                if now <= c.not_after and (crl is None or not crl.is_revoked(c.serial))]
        if live:
            self._answer(q, EnrollStatus.MISMATCH, token=tid, name=record.name,
                         detail=f"the name has a valid certificate (serial {live[-1].serial_hex})")
            return
        try:
            cert = issuer.issue(request, validity=self._validity, now=now)
        except KeyringError as exc:
            self._event(KeyServiceEvent(kind="error", name=record.name, token=tid.hex(),
                                        detail=f"cannot issue: {exc}"))
            self._answer(q, EnrollStatus.UNAVAILABLE, token=tid, name=record.name)
            return
        try:
            tokens.consume(tid, lambda r: req.proof_ok(r.verify_key), now=now)
        except (EnrollmentError, KeystoreError):
            again = tokens.get(tid)
            if again is not None and again.used:  # a concurrent request won the token
                self._resend_or_refuse(q, req, again, request)
            else:
                self._answer(q, EnrollStatus.REFUSED, token=tid, name=record.name)
            return
        # S10: record and announce the certificate
        if self._keystore is not None:
            try:
                self._keystore.save_issued(cert)
            except KeystoreError as exc:
                self._count("errors")
                self._event(KeyServiceEvent(kind="error", name=cert.name,
                                            serial=cert.serial_hex,
                                            detail=f"issued but not recorded: {exc}"))
        self.add_certificate(cert)
        self._count("enrolled")
        self._event(KeyServiceEvent(kind="enrolled", name=cert.name, role=cert.role,
                                    serial=cert.serial_hex, token=tid.hex()))
        # S11: the reply, signed by the authority
        self._reply_ok(q, req, cert)

    def _resend_or_refuse(self, q: Query, req: EnrollRequest, record: TokenRecord,
                          request: NodeRequest) -> None:
        cert = self._by_id.get(request.sender_id)
        if (cert is not None and (cert.name, cert.role) == (record.name, record.role)
                and cert.encryption_key == request.encryption_key):
            self._count("resent")
            self._event(KeyServiceEvent(kind="resent", name=cert.name, role=cert.role,
                                        serial=cert.serial_hex, token=record.id_hex))
            self._reply_ok(q, req, cert)
        else:
            self._answer(q, EnrollStatus.USED, token=record.token_id, name=record.name)

    def _reply_ok(self, q: Query, req: EnrollRequest, cert: NodeCertificate) -> None:
        policy, crl = self._policies.current, self._crls.current
        issuer = self._issuer
        assert issuer is not None
        payload = encode_reply(
            authority_key=issuer.signing_key, request=req.raw, cert_der=cert.to_der(),
            authority_der=self._authority.to_der(),
            policy=policy.to_bytes() if policy is not None else b"",
            crl_der=crl.to_der() if crl is not None else b"",
        )
        self._reply(q, payload)

    def __repr__(self) -> str:
        return (f"KeyService(authority={self._authority.name!r}, "
                f"certificates={len(self.certificates())}, "
                f"enrollment={'on' if self._tokens is not None else 'off'})")
