"""The receiver-side hooks of :mod:`skyseal.crypto`, backed by certificates, CRL and policy.

:class:`FleetTrust` implements :class:`skyseal.crypto.TrustStore`;
:class:`PolicyAuthorizer` is a :data:`skyseal.crypto.Authorizer`. Both read
the *current* revocation list and policy on every call, so an update applies
to the very next envelope.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import threading
from collections.abc import Iterable

from skyseal.crypto import CHANGES, Peer, follows_changes
from skyseal.keyring._certs import AuthorityCertificate, NodeCertificate
from skyseal.keyring._policy import PolicyStore
from skyseal.keyring._revocation import RevocationList, RevocationStore
from skyseal.keyring._rotation import AnchoredRevocationStore, AuthorityTransition, TrustAnchors
from skyseal.keyring.errors import CertificateError, KeyringValueError

__all__ = ["FleetTrust", "PolicyAuthorizer"]


@dataclasses.dataclass(frozen=True, slots=True)
class _Entry:
    cert: NodeCertificate
    peer: Peer
    revoked_peer: Peer
    by_old: bool  # issued by the old authority of a rotation


class FleetTrust:
    """Who is who in one fleet: the authority, its node certificates, its current CRL.

    Certificates are chain-verified when added (issuer, key identifier,
    signature), but not time-checked: the peer's validity window is handed to
    the receiver, which rejects an expired sender with ``EXPIRED`` rather than
    ``UNKNOWN_SENDER``.

    During an authority rotation (:meth:`learn_transition`, docs/keystore.md,
    "Authority rotation") certificates of both authorities are accepted; a
    peer of the old one is valid until the window closes at most, and is
    reported revoked once the old authority is retired early (the current CRL
    lists the backward cross-certificate, or :meth:`TrustAnchors.retire`).
    """

    __slots__ = ("_anchors", "_by_id", "_generation", "_lock", "_revocations")

    @property
    def follows_changes(self) -> bool:
        """Its answers change only with a bump of :data:`skyseal.crypto.CHANGES` (adding a
        certificate, a rotation learned or retired, its revocation store's update) when
        its revocation store's do."""
        return follows_changes(self._revocations)

    def __init__(
        self,
        authority: AuthorityCertificate,
        *,
        certificates: Iterable[NodeCertificate] = (),
        revocations: RevocationStore | RevocationList | None = None,
        transition: AuthorityTransition | None = None,
    ) -> None:
        """Trust ``authority`` and the given node certificates.

        Args:
            authority: the fleet's root certificate (the pin).
            certificates: node certificates to add (each verified).
            revocations: a store to share (so updates elsewhere apply here), or a
                first list, or ``None``.
            transition: an authority rotation to or from ``authority`` to learn
                first (before ``revocations`` and ``certificates``).

        Raises:
            CertificateError: a certificate is not from ``authority``, or
                ``transition`` is not a rotation to or from it.
            RevocationError: the list is not from ``authority``.
            KeyringValueError: the store is another authority's.
        """
        if isinstance(revocations, AnchoredRevocationStore):
            self._anchors = revocations.anchors
            if transition is not None:
                self._anchors.learn(transition)
        else:
            self._anchors = TrustAnchors(authority, transition=transition)
        self._lock = threading.Lock()
        self._by_id: dict[bytes, _Entry] = {}
        self._generation = self._anchors.generation
        if isinstance(revocations, RevocationStore):
            if revocations.authority not in self._anchors.known():
                raise KeyringValueError("revocation store belongs to another authority")
            if (not isinstance(revocations, AnchoredRevocationStore)
                    and self._anchors.transition is not None):
                raise KeyringValueError("during a rotation the revocation store must share the "
                                        "trust store's anchors (an AnchoredRevocationStore)")
            self._revocations = revocations
        else:
            self._revocations = AnchoredRevocationStore(self._anchors, revocations)
        self._anchors.bind_revocations(self._revocations.is_revoked)
        for cert in certificates:
            self.add(cert)

    @property
    def authority(self) -> AuthorityCertificate:
        """The fleet's current root certificate (the successor, once a rotation is learned)."""
        return self._anchors.current

    @property
    def anchors(self) -> TrustAnchors:
        """The authorities trusted (share it with the :class:`PolicyStore`)."""
        return self._anchors

    @property
    def revocations(self) -> RevocationStore:
        """The revocation store consulted on every look-up."""
        return self._revocations

    def learn_transition(self, transition: AuthorityTransition) -> bool:
        """Learn an authority rotation (see :meth:`TrustAnchors.learn`).

        Known certificates are checked again: a peer of the old authority is
        then valid until the window closes at most; certificates of an
        authority no longer known are dropped.

        Returns:
            ``True`` if it was new.

        Raises:
            CertificateError: not a rotation to or from the authority trusted now.
            KeyringValueError: the revocation store was made without these anchors.
        """
        rev = self._revocations
        if not isinstance(rev, AnchoredRevocationStore) or rev.anchors is not self._anchors:
            raise KeyringValueError("this trust store's revocation store does not share its "
                                    "anchors: it could not follow the rotation")
        if not self._anchors.learn(transition):
            return False
        self._rebuild()
        return True

    def _rebuild(self) -> None:
        with self._lock:
            generation = self._anchors.generation
            if generation == self._generation:
                return
            fresh: dict[bytes, _Entry] = {}
            for sid, entry in self._by_id.items():
                try:
                    fresh[sid] = self._entry(entry.cert, check_retired=False)
                except CertificateError:
                    continue  # its authority is no longer known here
            self._by_id = fresh
            self._generation = generation
        CHANGES.bump()

    def _entry(self, cert: NodeCertificate, *, check_retired: bool,
               now: dt.datetime | None = None) -> _Entry:
        authority, peer = self._anchors.verify(cert, check_retired=check_retired, now=now)
        t = self._anchors.transition
        return _Entry(cert, peer, dataclasses.replace(peer, revoked=True),
                      t is not None and authority == t.old)

    def _view(self, entry: _Entry) -> Peer:
        if self._revocations.is_revoked(entry.cert.serial) or (
                entry.by_old and self._anchors.old_retired()):
            return entry.revoked_peer
        return entry.peer

    def add(self, cert: NodeCertificate, *, now: dt.datetime | None = None) -> Peer:
        """Verify and add a node certificate; returns the node as a peer (current CRL).

        When a certificate for the same signing key is already known, the one
        issued later (later ``not_before``) is kept.

        Args:
            cert: the node certificate.
            now: the time of the retirement check of an old authority (default: now).

        Raises:
            CertificateError: not issued by a trusted authority, or by an old
                authority that is retired.
        """
        if self._generation != self._anchors.generation:
            self._rebuild()
        entry = self._entry(cert, check_retired=True, now=now)
        with self._lock:
            old = self._by_id.get(entry.peer.sender_id)
            if old is None or old.cert.not_before <= cert.not_before:
                self._by_id = {**self._by_id, entry.peer.sender_id: entry}
        CHANGES.bump()
        return self._view(entry)

    def peer(self, sender_id: bytes, /) -> Peer | None:
        """The peer with this sender id (revocation as of now), or ``None``."""
        if self._generation != self._anchors.generation:
            self._rebuild()
        entry = self._by_id.get(bytes(sender_id))
        return None if entry is None else self._view(entry)

    def certificate(self, sender_id: bytes) -> NodeCertificate | None:
        """The certificate behind a sender id, or ``None``."""
        entry = self._by_id.get(bytes(sender_id))
        return None if entry is None else entry.cert

    def peers(self) -> tuple[Peer, ...]:
        """Every known peer, sorted by name then sender id (revocation as of now)."""
        if self._generation != self._anchors.generation:
            self._rebuild()
        entries = sorted(self._by_id.values(), key=lambda e: (e.peer.name, e.peer.sender_id))
        return tuple(self._view(e) for e in entries)

    def by_name(self, name: str) -> tuple[Peer, ...]:
        """The peers called ``name`` (a re-keyed node can have several)."""
        return tuple(p for p in self.peers() if p.name == name)

    def update_revocations(self, crl: RevocationList | bytes) -> bool:
        """Offer a new revocation list (see :meth:`RevocationStore.update`)."""
        return self._revocations.update(crl)

    def __len__(self) -> int:
        return len(self._by_id)

    def __repr__(self) -> str:
        return f"FleetTrust(authority={self.authority.name!r}, peers={len(self._by_id)})"


class PolicyAuthorizer:
    """An :data:`skyseal.crypto.Authorizer` over the current policy of a :class:`PolicyStore`.

    With no policy loaded, nothing is authorized. Never raises: an invalid key
    expression is simply not authorized.
    """

    __slots__ = ("_policies",)

    @property
    def follows_changes(self) -> bool:
        """Its answers change only with a bump of :data:`skyseal.crypto.CHANGES` when its
        policy store's do (a :class:`PolicyStore`'s update bumps it)."""
        return follows_changes(self._policies)

    def __init__(self, policies: PolicyStore) -> None:
        """Answer from ``policies.current`` on every call."""
        self._policies = policies

    @property
    def policies(self) -> PolicyStore:
        """The policy store asked on every call."""
        return self._policies

    def __call__(self, peer: Peer, keyexpr: str) -> bool:
        """May ``peer`` publish on ``keyexpr``?"""
        policy = self._policies.current
        if policy is None:
            return False
        try:
            return policy.may_publish(peer, keyexpr)
        except KeyringValueError:  # includes KeyExprError
            return False

    def may_subscribe(self, peer: Peer, keyexpr: str) -> bool:
        """May ``peer`` subscribe to ``keyexpr``?"""
        policy = self._policies.current
        if policy is None:
            return False
        try:
            return policy.may_subscribe(peer, keyexpr)
        except KeyringValueError:  # includes KeyExprError
            return False

    def __repr__(self) -> str:
        current = self._policies.current
        return f"PolicyAuthorizer(serial={None if current is None else current.serial})"
