"""An in-memory fleet: the few lines a demo or a test needs.

::

    fleet = Fleet.create()                                  # ed25519 authority
    gcs = fleet.enroll("gcs1", role="gcs")                  # NodeIdentity, certified
    uav = fleet.enroll("uav1", role="uav")
    fleet.set_policy('''
        [[grant]]
        role = "gcs"
        publish = ["fleet/*/cmd/**"]
        [[grant]]
        role = "uav"
        subscribe = ["fleet/${name}/cmd/**"]
    ''')
    fleet.trust.peer(gcs.sender_id)                         # -> Peer
    fleet.authorizer(fleet.trust.peer(gcs.sender_id), "fleet/uav1/cmd/setpoint")  # -> True
    fleet.revoke("uav1")                                    # next envelope: REVOKED
    transition = fleet.rotate_authority()                   # new authority, old one in window
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterable

from skyseal.crypto import Family, Peer
from skyseal.keyring._authority import (
    DEFAULT_AUTHORITY_NAME,
    DEFAULT_AUTHORITY_VALIDITY,
    DEFAULT_NODE_VALIDITY,
    Authority,
    NodeIdentity,
)
from skyseal.keyring._certs import NodeCertificate, NodeRequest
from skyseal.keyring._common import resolve_now
from skyseal.keyring._enroll import (
    DEFAULT_TOKEN_TTL,
    EnrollmentToken,
    MemoryTokenBook,
    TokenRecord,
    new_token,
)
from skyseal.keyring._policy import Grant, Policy, PolicyStore, parse_grants
from skyseal.keyring._revocation import Revocation, RevocationList, RevocationReason
from skyseal.keyring._rotation import (
    DEFAULT_TRANSITION_WINDOW,
    AnchoredPolicyStore,
    AuthorityTransition,
)
from skyseal.keyring._trust import FleetTrust, PolicyAuthorizer
from skyseal.keyring.errors import KeyringValueError

__all__ = ["Fleet"]


class Fleet:
    """An authority with its trust store, policy store, authorizer and token book, in memory.

    Everything a receiver needs is live: :attr:`trust` and :attr:`authorizer`
    see a :meth:`revoke` or a :meth:`set_policy` on the next call.
    """

    __slots__ = ("authority", "authorizer", "policies", "tokens", "trust")

    def __init__(self, authority: Authority) -> None:
        """A fleet around an existing authority (nothing issued yet)."""
        self.authority = authority
        self.trust = FleetTrust(authority.certificate)
        self.policies: PolicyStore = AnchoredPolicyStore(self.trust.anchors)
        self.authorizer = PolicyAuthorizer(self.policies)
        self.tokens = MemoryTokenBook()

    @classmethod
    def create(
        cls,
        *,
        family: Family | str = Family.ED25519,
        name: str = DEFAULT_AUTHORITY_NAME,
        validity: dt.timedelta = DEFAULT_AUTHORITY_VALIDITY,
        now: dt.datetime | None = None,
    ) -> Fleet:
        """A fleet with a brand-new authority.

        Raises:
            KeyringValueError: bad family, name or validity.
        """
        return cls(Authority.create(name=name, family=family, validity=validity, now=now))

    def issue(self, request: NodeRequest, *, validity: dt.timedelta = DEFAULT_NODE_VALIDITY,
              now: dt.datetime | None = None) -> NodeCertificate:
        """Issue a certificate for a request and add it to the trust store."""
        cert = self.authority.issue(request, validity=validity, now=now)
        self.trust.add(cert, now=now)
        return cert

    def enroll(
        self,
        name: str,
        *,
        role: str,
        family: Family | str | None = None,
        validity: dt.timedelta = DEFAULT_NODE_VALIDITY,
        now: dt.datetime | None = None,
    ) -> NodeIdentity:
        """Generate a node (default: the authority's family), issue its certificate, trust it.

        Returns:
            The node's identity, with its certificate.
        """
        identity = NodeIdentity.generate(name, role=role, family=family or self.authority.family)
        return identity.with_certificate(self.issue(identity.request(), validity=validity,
                                                    now=now))

    def set_policy(self, grants: Iterable[Grant] | str, *, now: dt.datetime | None = None
                   ) -> Policy:
        """Sign grants (or a TOML grants document) with the next serial and make it current."""
        parsed = parse_grants(grants, source="policy") if isinstance(grants, str) else grants
        current = self.policies.current
        serial = 1 if current is None else current.serial + 1
        policy = self.authority.sign_policy(parsed, serial=serial, now=now)
        self.policies.update(policy)
        return policy

    def revoke(
        self,
        who: str | NodeCertificate | NodeIdentity | Peer,
        *,
        reason: RevocationReason = RevocationReason.UNSPECIFIED,
        now: dt.datetime | None = None,
    ) -> RevocationList:
        """Revoke a node (every certificate of a name, or one certificate) with a new CRL.

        Raises:
            KeyringValueError: nothing known matches ``who``.
        """
        if isinstance(who, NodeIdentity | Peer):
            sid = who.sender_id
            serials = {c.serial for c in self._certs() if c.sender_id == sid}
        elif isinstance(who, NodeCertificate):
            serials = {who.serial}
        else:
            serials = {c.serial for c in self._certs() if c.name == who}
        if not serials:
            raise KeyringValueError(f"no certificate in this fleet matches {who!r}")
        when = resolve_now(now)
        current = self.trust.revocations.current
        entries = {e.serial: e for e in (current.entries if current else ())}
        for serial in serials:
            entries.setdefault(serial, Revocation(serial=serial, revoked_at=when, reason=reason))
        number = 1 if current is None else current.number + 1
        crl = self.authority.revocation_list(entries.values(), number=number, now=when)
        self.trust.update_revocations(crl)
        return crl

    def rotate_authority(self, *, window: dt.timedelta = DEFAULT_TRANSITION_WINDOW,
                         now: dt.datetime | None = None) -> AuthorityTransition:
        """Replace the authority by a cross-signed successor (docs/keystore.md, rotation).

        The successor issues from now on; the trust and policy stores learn the
        transition, and the current CRL and policy are signed again by the
        successor under the next number (a first CRL if there was none), so the
        old authority signs nothing current any more.

        Returns:
            The transition (serve it to the fleet's nodes).
        """
        when = resolve_now(now)
        successor, transition = self.authority.rotate(window=window, now=when)
        self.trust.learn_transition(transition)
        self.authority = successor
        crl = self.trust.revocations.current
        self.trust.update_revocations(successor.revocation_list(
            () if crl is None else crl.entries, number=1 if crl is None else crl.number + 1,
            now=when))
        policy = self.policies.current
        if policy is not None:
            self.policies.update(successor.sign_policy(policy.grants, serial=policy.serial + 1,
                                                       now=when))
        return transition

    def retire_authority(self, *, now: dt.datetime | None = None) -> RevocationList:
        """Retire the old authority now: the successor's next CRL lists the backward certificate.

        Raises:
            KeyringValueError: no rotation is under way.
        """
        transition = self.trust.anchors.transition
        if transition is None:
            raise KeyringValueError("no authority rotation to retire")
        when = resolve_now(now)
        current = self.trust.revocations.current
        entries = {e.serial: e for e in (current.entries if current else ())}
        entries.setdefault(transition.backward_serial, Revocation(
            serial=transition.backward_serial, revoked_at=when,
            reason=RevocationReason.SUPERSEDED))
        number = 1 if current is None else current.number + 1
        crl = self.authority.revocation_list(entries.values(), number=number, now=when)
        self.trust.update_revocations(crl)
        return crl

    def new_token(self, name: str, *, role: str, ttl: dt.timedelta = DEFAULT_TOKEN_TTL,
                  now: dt.datetime | None = None) -> EnrollmentToken:
        """A one-time enrollment token for ``name``/``role``, recorded in :attr:`tokens`."""
        token, record = new_token(name=name, role=role, authority=self.authority.certificate,
                                  ttl=ttl, now=now)
        self.tokens.add(record)
        return token

    def token_record(self, token: EnrollmentToken) -> TokenRecord | None:
        """The stored record of ``token``."""
        return self.tokens.get(token.token_id)

    def _certs(self) -> list[NodeCertificate]:
        out = []
        for p in self.trust.peers():
            cert = self.trust.certificate(p.sender_id)
            if cert is not None:
                out.append(cert)
        return out

    def __repr__(self) -> str:
        return f"Fleet(authority={self.authority.name!r}, nodes={len(self.trust)})"
