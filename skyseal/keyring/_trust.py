"""The receiver-side hooks of :mod:`skyseal.crypto`, backed by certificates, CRL and policy.

:class:`FleetTrust` implements :class:`skyseal.crypto.TrustStore`;
:class:`PolicyAuthorizer` is a :data:`skyseal.crypto.Authorizer`. Both read
the *current* revocation list and policy on every call, so an update applies
to the very next envelope.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Iterable

from skyseal.crypto import Peer
from skyseal.keyring._certs import AuthorityCertificate, NodeCertificate
from skyseal.keyring._policy import PolicyStore
from skyseal.keyring._revocation import RevocationList, RevocationStore
from skyseal.keyring.errors import KeyringValueError

__all__ = ["FleetTrust", "PolicyAuthorizer"]


@dataclasses.dataclass(frozen=True, slots=True)
class _Entry:
    cert: NodeCertificate
    peer: Peer
    revoked_peer: Peer


class FleetTrust:
    """Who is who in one fleet: the authority, its node certificates, its current CRL.

    Certificates are chain-verified when added (issuer, key identifier,
    signature), but not time-checked: the peer's validity window is handed to
    the receiver, which rejects an expired sender with ``EXPIRED`` rather than
    ``UNKNOWN_SENDER``.
    """

    __slots__ = ("_authority", "_by_id", "_lock", "_revocations")

    def __init__(
        self,
        authority: AuthorityCertificate,
        *,
        certificates: Iterable[NodeCertificate] = (),
        revocations: RevocationStore | RevocationList | None = None,
    ) -> None:
        """Trust ``authority`` and the given node certificates.

        Args:
            authority: the fleet's root certificate.
            certificates: node certificates to add (each verified).
            revocations: a store to share (so updates elsewhere apply here), or a
                first list, or ``None``.

        Raises:
            CertificateError: a certificate is not from ``authority``.
            RevocationError: the list is not from ``authority``.
            KeyringValueError: the store is another authority's.
        """
        self._authority = authority
        self._lock = threading.Lock()
        self._by_id: dict[bytes, _Entry] = {}
        if isinstance(revocations, RevocationStore):
            if revocations.authority != authority:
                raise KeyringValueError("revocation store belongs to another authority")
            self._revocations = revocations
        else:
            self._revocations = RevocationStore(authority, revocations)
        for cert in certificates:
            self.add(cert)

    @property
    def authority(self) -> AuthorityCertificate:
        """The fleet's root certificate."""
        return self._authority

    @property
    def revocations(self) -> RevocationStore:
        """The revocation store consulted on every look-up."""
        return self._revocations

    def add(self, cert: NodeCertificate) -> Peer:
        """Verify and add a node certificate; returns the node as a peer (current CRL).

        When a certificate for the same signing key is already known, the one
        issued later (later ``not_before``) is kept.

        Raises:
            CertificateError: not issued by this authority.
        """
        peer = self._authority.verify(cert, check_time=False)
        entry = _Entry(cert, peer, dataclasses.replace(peer, revoked=True))
        with self._lock:
            old = self._by_id.get(peer.sender_id)
            if old is None or old.cert.not_before <= cert.not_before:
                self._by_id = {**self._by_id, peer.sender_id: entry}
        return entry.revoked_peer if self._revocations.is_revoked(cert.serial) else entry.peer

    def peer(self, sender_id: bytes, /) -> Peer | None:
        """The peer with this sender id (revocation as of now), or ``None``."""
        entry = self._by_id.get(bytes(sender_id))
        if entry is None:
            return None
        return entry.revoked_peer if self._revocations.is_revoked(entry.cert.serial) else entry.peer

    def certificate(self, sender_id: bytes) -> NodeCertificate | None:
        """The certificate behind a sender id, or ``None``."""
        entry = self._by_id.get(bytes(sender_id))
        return None if entry is None else entry.cert

    def peers(self) -> tuple[Peer, ...]:
        """Every known peer, sorted by name then sender id (revocation as of now)."""
        entries = sorted(self._by_id.values(), key=lambda e: (e.peer.name, e.peer.sender_id))
        return tuple(
            e.revoked_peer if self._revocations.is_revoked(e.cert.serial) else e.peer
            for e in entries
        )

    def by_name(self, name: str) -> tuple[Peer, ...]:
        """The peers called ``name`` (a re-keyed node can have several)."""
        return tuple(p for p in self.peers() if p.name == name)

    def update_revocations(self, crl: RevocationList | bytes) -> bool:
        """Offer a new revocation list (see :meth:`RevocationStore.update`)."""
        return self._revocations.update(crl)

    def __len__(self) -> int:
        return len(self._by_id)

    def __repr__(self) -> str:
        return f"FleetTrust(authority={self._authority.name!r}, peers={len(self._by_id)})"


class PolicyAuthorizer:
    """An :data:`skyseal.crypto.Authorizer` over the current policy of a :class:`PolicyStore`.

    With no policy loaded, nothing is authorized. Never raises: an invalid key
    expression is simply not authorized.
    """

    __slots__ = ("_policies",)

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
