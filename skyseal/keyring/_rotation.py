"""Authority rotation: a successor cross-signed by its predecessor, and the anchors a node trusts.

A rotation from authority *old* to authority *new* is one
:class:`AuthorityTransition` (docs/keystore.md, "Authority rotation"): four
X.509 certificates, PEM, in this order:

1. *forward*: issued by old for new's public key (subject and key identifier
   those of new's root), CA, ``keyCertSign, cRLSign``: what a node that pins
   only old verifies to learn new;
2. *backward*: issued by new for old's public key: what a node enrolled under
   new verifies to accept old's certificates during the window, and what new's
   CRL lists to retire old early;
3. new's self-signed root certificate;
4. old's self-signed root certificate.

Both cross-certificates must verify (mutual consent) and their common end of
validity is ``retire_at``: the end of the transition window. A node's
:class:`TrustAnchors` starts from its pin, learns a transition that starts
or ends at the authority it trusts now, and then accepts:

- node certificates of new at any time, of old until ``retire_at`` (a peer's
  validity is clipped to it, so the receiver rejects old's nodes as
  ``EXPIRED`` afterwards) and not after old is retired early (the current CRL
  lists the backward certificate's serial, or :meth:`TrustAnchors.retire`);
- *offered* policies and CRLs only from the current authority (new, once the
  transition is known), so a stolen old key cannot push documents to a node
  that has moved; documents already held (e.g. old's last CRL on disk) stay
  readable as the floor the serial numbers move up from.

Serial numbers of policies and CRLs continue across a rotation: new's first
CRL number and policy serial are old's last plus one.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import threading
from collections.abc import Callable
from typing import Final

from cryptography import x509
from cryptography.exceptions import InvalidSignature, UnsupportedAlgorithm
from cryptography.hazmat.primitives import serialization

from skyseal.crypto import CHANGES, Peer, SigningKey
from skyseal.keyring._certs import (
    AuthorityCertificate,
    NodeCertificate,
    _aki,
    _basic_constraints,
    _issuer,
    _key_usage,
    _public_key,
    _ski,
    _subject_of,
    build_ca_certificate,
)
from skyseal.keyring._common import moves_forward, resolve_now, to_us
from skyseal.keyring._policy import Policy, PolicyStore
from skyseal.keyring._revocation import RevocationList, RevocationStore
from skyseal.keyring.errors import CertificateError, KeyringValueError, PolicyError, RevocationError

__all__ = [
    "DEFAULT_TRANSITION_WINDOW",
    "MAX_TRANSITION",
    "AnchoredPolicyStore",
    "AnchoredRevocationStore",
    "AuthorityTransition",
    "TrustAnchors",
    "build_cross_certificate",
]

DEFAULT_TRANSITION_WINDOW: Final = dt.timedelta(days=30)
MAX_TRANSITION: Final = 64 << 10
"""The largest transition bundle read (four ML-DSA-65 certificates in PEM are about 30 KiB)."""

_PEM_CERT: Final = b"-----BEGIN CERTIFICATE-----"
_BACKDATE: Final = dt.timedelta(minutes=5)


def build_cross_certificate(
    *, issuer: AuthorityCertificate, issuer_key: SigningKey, subject: AuthorityCertificate,
    not_before: dt.datetime, not_after: dt.datetime,
) -> x509.Certificate:
    """``issuer`` vouches for ``subject``'s key: a CA certificate for it, signed by ``issuer_key``.

    Raises:
        KeyringValueError: the key is not ``issuer``'s, or an empty window.
    """
    if issuer_key.public() != issuer.verify_key:
        raise KeyringValueError("the cross-signing key is not the issuing authority's key")
    if not not_before < not_after:
        raise KeyringValueError("a cross-certificate needs a positive validity window")
    return build_ca_certificate(
        subject=subject.x509.subject, subject_key=subject.verify_key,
        subject_key_id=subject.key_id, issuer=issuer.x509.subject, issuer_key_id=issuer.key_id,
        signing_key=issuer_key, not_before=not_before, not_after=not_after)


def _check_cross(cert: x509.Certificate, *, issuer: AuthorityCertificate,
                 subject: AuthorityCertificate, what: str) -> None:
    """``cert`` is ``issuer``'s signature over ``subject``'s key, as a CA certificate."""
    if _issuer(cert, what) != issuer.x509.subject or _aki(cert, what) != issuer.key_id:
        raise CertificateError(f"{what} was not issued by authority {issuer.name!r}")
    try:
        cert.verify_directly_issued_by(issuer.x509)
    except (ValueError, TypeError, InvalidSignature, UnsupportedAlgorithm):
        raise CertificateError(f"{what} has an invalid signature (not signed by authority "
                               f"{issuer.name!r})") from None
    if (_subject_of(cert, what) != subject.x509.subject
            or _public_key(cert, what) != subject.verify_key
            or _ski(cert, what) != subject.key_id):
        raise CertificateError(f"{what} is not for authority {subject.name!r}'s key")
    bc = _basic_constraints(cert, what)
    usage = _key_usage(cert, what)
    if not bc.ca or not usage.key_cert_sign or not usage.crl_sign:
        raise CertificateError(f"{what} is not a CA certificate with keyCertSign and cRLSign")


def _pem_blocks(data: bytes) -> list[bytes]:
    parts = data.split(_PEM_CERT)
    if parts[0].strip():
        raise CertificateError("authority transition: text before the first certificate")
    return [_PEM_CERT + p for p in parts[1:]]


class AuthorityTransition:
    """A verified rotation from authority :attr:`old` to authority :attr:`new`.

    Exists only verified: both cross-certificates checked against both roots.
    Make one with :meth:`skyseal.keyring.Authority.rotate`; load one with
    :meth:`from_pem`. Public material only.

    Attributes:
        old: the predecessor's root certificate.
        new: the successor's root certificate.
        forward: old's certificate for new's key.
        backward: new's certificate for old's key.
        not_before: when the window opens.
        retire_at: when it closes: old is accepted up to this instant, never after.
    """

    __slots__ = ("_pem", "backward", "forward", "new", "not_before", "old", "retire_at")

    def __init__(self, *, old: AuthorityCertificate, new: AuthorityCertificate,
                 forward: x509.Certificate, backward: x509.Certificate) -> None:
        """Check the pair of cross-certificates between ``old`` and ``new``.

        Raises:
            CertificateError: a cross-certificate is not the other authority's
                signature over this one's key, or both roots are one key.
        """
        if old.verify_key == new.verify_key:
            raise CertificateError("authority transition: old and new authority are one key")
        _check_cross(forward, issuer=old, subject=new,
                     what=f"cross-certificate of {new.name!r} by {old.name!r}")
        _check_cross(backward, issuer=new, subject=old,
                     what=f"cross-certificate of {old.name!r} by {new.name!r}")
        self.old = old
        self.new = new
        self.forward = forward
        self.backward = backward
        self.not_before: dt.datetime = max(forward.not_valid_before_utc,
                                           backward.not_valid_before_utc)
        self.retire_at: dt.datetime = min(forward.not_valid_after_utc,
                                          backward.not_valid_after_utc)
        self._pem = b"".join(
            c.public_bytes(serialization.Encoding.PEM) for c in (forward, backward)
        ) + new.to_pem() + old.to_pem()

    @classmethod
    def sign(cls, old: AuthorityCertificate, old_key: SigningKey, new: AuthorityCertificate,
             new_key: SigningKey, *, window: dt.timedelta = DEFAULT_TRANSITION_WINDOW,
             now: dt.datetime | None = None) -> AuthorityTransition:
        """Cross-sign ``old`` and ``new`` for a window from ``now`` (used by ``Authority.rotate``).

        Raises:
            KeyringValueError: a key is not its certificate's, or a bad window.
        """
        if not isinstance(window, dt.timedelta) or window <= dt.timedelta(0):
            raise KeyringValueError("the transition window must be a positive timedelta")
        start = resolve_now(now).replace(microsecond=0)
        not_before, not_after = start - _BACKDATE, start + window
        forward = build_cross_certificate(issuer=old, issuer_key=old_key, subject=new,
                                          not_before=not_before, not_after=not_after)
        backward = build_cross_certificate(issuer=new, issuer_key=new_key, subject=old,
                                           not_before=not_before, not_after=not_after)
        return cls(old=old, new=new, forward=forward, backward=backward)

    @classmethod
    def from_pem(cls, data: bytes) -> AuthorityTransition:
        """Load and verify a bundle: forward, backward, new root, old root (PEM, that order).

        Raises:
            CertificateError: not four certificates, or they do not verify.
        """
        data = bytes(data)
        if len(data) > MAX_TRANSITION:
            raise CertificateError("authority transition: larger than 64 KiB")
        blocks = _pem_blocks(data)
        if len(blocks) != 4:
            raise CertificateError("authority transition: expected exactly four PEM "
                                   "certificates (forward, backward, new root, old root)")
        try:
            forward, backward = (x509.load_pem_x509_certificate(b) for b in blocks[:2])
        except ValueError:
            raise CertificateError("authority transition: not an X.509 certificate") from None
        new = AuthorityCertificate.from_pem(blocks[2])
        old = AuthorityCertificate.from_pem(blocks[3])
        return cls(old=old, new=new, forward=forward, backward=backward)

    def to_pem(self) -> bytes:
        """The bundle (what :meth:`from_pem` reads, and the key service serves)."""
        return self._pem

    @property
    def digest(self) -> bytes:
        """SHA-256 of :meth:`to_pem`."""
        return hashlib.sha256(self._pem).digest()

    @property
    def backward_serial(self) -> int:
        """The serial a CRL lists to retire :attr:`old` before :attr:`retire_at`."""
        return int(self.backward.serial_number)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, AuthorityTransition) and other._pem == self._pem

    def __hash__(self) -> int:
        return hash(self._pem)

    def __repr__(self) -> str:
        return (f"AuthorityTransition(old={self.old.name!r} pin={self.old.pin}, "
                f"new={self.new.name!r} pin={self.new.pin}, "
                f"retire_at={self.retire_at.isoformat()})")


class TrustAnchors:
    """The authorities one node trusts: its pin and, during a rotation, the other side.

    Thread-safe; reads take no lock. Shared by a :class:`FleetTrust`, its
    :class:`RevocationStore` and (optionally) a :class:`PolicyStore`, so that
    learning a transition, or a CRL that retires the old authority, applies to
    all of them at the next call.
    """

    __slots__ = ("_generation", "_lock", "_pinned", "_retired", "_revoked", "_transition")

    def __init__(self, pinned: AuthorityCertificate, *,
                 transition: AuthorityTransition | None = None) -> None:
        """Trust ``pinned``, and learn ``transition`` if given.

        Raises:
            CertificateError: ``transition`` neither starts nor ends at ``pinned``.
        """
        if not isinstance(pinned, AuthorityCertificate):
            raise KeyringValueError("pinned must be an AuthorityCertificate")
        self._lock = threading.Lock()
        self._pinned = pinned
        self._transition: AuthorityTransition | None = None
        self._retired = False
        self._revoked: Callable[[int], bool] | None = None
        self._generation = 0
        if transition is not None:
            self.learn(transition)

    @property
    def pinned(self) -> AuthorityCertificate:
        """The authority this node was set up to trust."""
        return self._pinned

    @property
    def transition(self) -> AuthorityTransition | None:
        """The rotation learned, if any."""
        return self._transition

    @property
    def current(self) -> AuthorityCertificate:
        """The authority that signs from now on: the successor once a transition is known."""
        t = self._transition
        return self._pinned if t is None else t.new

    @property
    def generation(self) -> int:
        """Goes up by one each time a transition is learned."""
        return self._generation

    def known(self) -> tuple[AuthorityCertificate, ...]:
        """Every authority these anchors know (current first), retired or not."""
        t = self._transition
        return (self._pinned,) if t is None else (t.new, t.old)

    def bind_revocations(self, is_revoked: Callable[[int], bool]) -> None:
        """Consult ``is_revoked(serial)`` (the current CRL) for the early retirement of old."""
        self._revoked = is_revoked
        CHANGES.bump()

    def learn(self, transition: AuthorityTransition) -> bool:
        """Learn a rotation that starts or ends at the authority trusted now.

        A transition from the current authority makes its successor current (a
        node that pins old moves over); one to the current authority admits
        its predecessor for the window (a node enrolled under new). A rotation
        back to an authority known before is refused. Learning after the
        window has closed still moves a node to the successor; the old
        authority is then simply not accepted.

        Returns:
            ``True`` if it was new, ``False`` if it is the one known.

        Raises:
            CertificateError: it neither starts nor ends at the current authority,
                or it leads back to an authority known before.
        """
        if not isinstance(transition, AuthorityTransition):
            raise KeyringValueError("transition must be an AuthorityTransition")
        with self._lock:
            held = self._transition
            if held == transition:
                return False
            current = self.current
            if transition.old == current:
                if transition.new in self.known():
                    raise CertificateError(
                        f"authority transition leads back to {transition.new.name!r} "
                        f"(pin {transition.new.pin}), trusted here before; refused")
            elif not (transition.new == current and held is None):
                raise CertificateError(
                    f"authority transition from {transition.old.name!r} "
                    f"(pin {transition.old.pin}) to {transition.new.name!r} "
                    f"(pin {transition.new.pin}) neither starts nor ends at the authority "
                    f"trusted here, {current.name!r} (pin {current.pin}); refused")
            if held is not None and transition.old == held.new:
                self._pinned = held.new  # a second rotation: the first one's old is gone
            self._transition = transition
            self._retired = False
            self._generation += 1
        CHANGES.bump()  # the trust stores' peers change with the generation
        return True

    def retire(self) -> None:
        """Stop accepting the old authority now (the operator's decision on this node)."""
        self._retired = True
        CHANGES.bump()

    def old_retired(self) -> bool:
        """Whether the old authority was retired early (:meth:`retire`, or by the CRL)."""
        t = self._transition
        if t is None:
            return False
        if self._retired:
            return True
        revoked = self._revoked
        return revoked is not None and revoked(t.backward_serial)

    def old_accepted(self, now: dt.datetime | None = None) -> bool:
        """Whether the old authority's node certificates are accepted at ``now``."""
        t = self._transition
        return (t is not None and not self.old_retired()
                and resolve_now(now) <= t.retire_at)

    def issuer_of(self, cert: NodeCertificate) -> AuthorityCertificate:
        """The known authority ``cert`` names as its issuer (no signature check).

        Raises:
            CertificateError: no known authority issued it.
        """
        for authority in self.known():
            if authority.issued(cert):
                return authority
        names = " or ".join(repr(a.name) for a in self.known())
        raise CertificateError(f"certificate of {cert.name!r} (serial {cert.serial_hex}) was "
                               f"not issued by authority {names}")

    def verify(self, cert: NodeCertificate, *, now: dt.datetime | None = None,
               check_retired: bool = True) -> tuple[AuthorityCertificate, Peer]:
        """Verify ``cert`` against the authority that issued it; the node as a peer.

        A certificate of the old authority gets a peer valid until
        ``retire_at`` at most.

        Args:
            cert: a node certificate.
            now: the time of the retirement check (default: now).
            check_retired: refuse a certificate of an old authority that is retired.

        Raises:
            CertificateError: no known authority issued it, a bad signature, or
                its authority is retired.
        """
        authority = self.issuer_of(cert)
        peer = authority.verify(cert, check_time=False)
        t = self._transition
        if t is not None and authority == t.old:
            if check_retired and not self.old_accepted(now):
                raise CertificateError(
                    f"certificate of {cert.name!r} (serial {cert.serial_hex}) is from authority "
                    f"{authority.name!r}, retired (window closed {t.retire_at.isoformat()})")
            end = min(peer.not_after_us, to_us(t.retire_at))
            peer = Peer(name=peer.name, role=peer.role, verify_key=peer.verify_key,
                        encryption_key=peer.encryption_key,
                        not_before_us=min(peer.not_before_us, end), not_after_us=end)
        return authority, peer

    def _pick(self, *, pin: bytes | None = None, key_id: bytes | None = None,
              offered: bool) -> AuthorityCertificate | None:
        pool = (self.current,) if offered else self.known()
        for authority in pool:
            if pin is not None and bytes.fromhex(authority.pin) == pin:
                return authority
            if key_id is not None and authority.key_id == key_id:
                return authority
        return None

    def load_policy(self, data: bytes, *, offered: bool = True) -> Policy:
        """Verify a policy document: from the current authority (``offered``), or any known.

        Raises:
            PolicyError: not a policy, or not signed by an authority accepted here.
        """
        data = bytes(data)
        authority = self._pick(pin=data[24:40], offered=offered) if len(data) >= 40 else None
        if authority is None:
            return Policy.load(data, authority=self.current)  # the one refusal message
        return Policy.load(data, authority=authority)

    def accepts_policy(self, policy: Policy, *, offered: bool = True) -> bool:
        """Whether ``policy`` (already verified) is signed by an authority accepted here."""
        return self._pick(pin=policy.authority_pin, offered=offered) is not None

    def load_crl(self, data: bytes, *, offered: bool = True) -> RevocationList:
        """Verify a CRL: from the current authority (``offered``), or any known.

        Raises:
            RevocationError: not a CRL, or not signed by an authority accepted here.
        """
        data = bytes(data)
        authority = self.current
        try:
            if data.lstrip().startswith(b"-----"):
                crl = x509.load_pem_x509_crl(data)
            else:
                crl = x509.load_der_x509_crl(data)
            aki = crl.extensions.get_extension_for_class(x509.AuthorityKeyIdentifier).value
        except (ValueError, x509.ExtensionNotFound):
            aki = None
        if aki is not None and aki.key_identifier is not None:
            authority = self._pick(key_id=aki.key_identifier, offered=offered) or authority
        return RevocationList.load(data, authority=authority)

    def accepts_crl(self, crl: RevocationList, *, offered: bool = True) -> bool:
        """Whether ``crl`` (already verified) is signed by an authority accepted here."""
        return self._pick(key_id=crl.authority.key_id, offered=offered) is not None

    def __repr__(self) -> str:
        t = self._transition
        if t is None:
            return f"TrustAnchors(pinned={self._pinned.name!r})"
        return f"TrustAnchors(current={t.new.name!r}, old={t.old.name!r}, " \
               f"retire_at={t.retire_at.isoformat()})"


class AnchoredPolicyStore(PolicyStore):
    """A :class:`PolicyStore` that follows a rotation: policies of the anchors' current authority.

    An offered policy (:meth:`update`) must be signed by ``anchors.current``;
    the one it starts from may be any known authority's (the last one of the
    old authority, as kept on disk). Serials never go backwards, across a
    rotation too.
    """

    __slots__ = ("_anchors",)

    def __init__(self, anchors: TrustAnchors, current: Policy | None = None) -> None:
        """Hold policies of ``anchors``' authorities, starting from ``current``.

        Raises:
            PolicyError: ``current`` is not signed by an authority the anchors know.
        """
        super().__init__(anchors.current)
        self._anchors = anchors
        if current is not None:
            self._offer(current, offered=False)

    @property
    def authority(self) -> AuthorityCertificate:
        """The authority whose policies are accepted now (``anchors.current``)."""
        return self._anchors.current

    @property
    def anchors(self) -> TrustAnchors:
        """The anchors followed."""
        return self._anchors

    def update(self, policy: Policy | bytes) -> bool:
        """Offer a policy signed by the current authority (see :meth:`PolicyStore.update`).

        Raises:
            PolicyError: not a valid policy of the current authority.
            RollbackError: an older serial, or the same serial with other content.
        """
        return self._offer(policy, offered=True)

    def _offer(self, policy: Policy | bytes, *, offered: bool) -> bool:
        anchors = self._anchors
        if not isinstance(policy, Policy):
            policy = anchors.load_policy(policy, offered=offered)
        elif not anchors.accepts_policy(policy, offered=offered):
            raise PolicyError("policy is not signed by the authority trusted now, "
                              f"{anchors.current.name!r}")
        with self._lock:
            current = self._current
            if not moves_forward("policy serial", policy.serial, policy.digest,
                                 None if current is None else (current.serial, current.digest)):
                return False
            self._current = policy
        CHANGES.bump()
        return True


class AnchoredRevocationStore(RevocationStore):
    """A :class:`RevocationStore` that follows a rotation: CRLs of the anchors' current authority.

    As :class:`AnchoredPolicyStore`, for CRL numbers. :class:`FleetTrust`
    makes one of these unless it is given a store.
    """

    __slots__ = ("_anchors",)

    def __init__(self, anchors: TrustAnchors, current: RevocationList | None = None) -> None:
        """Hold CRLs of ``anchors``' authorities, starting from ``current``.

        Raises:
            RevocationError: ``current`` is not signed by an authority the anchors know.
        """
        super().__init__(anchors.current)
        self._anchors = anchors
        if current is not None:
            self._offer(current, offered=False)

    @property
    def authority(self) -> AuthorityCertificate:
        """The authority whose lists are accepted now (``anchors.current``)."""
        return self._anchors.current

    @property
    def anchors(self) -> TrustAnchors:
        """The anchors followed."""
        return self._anchors

    def update(self, crl: RevocationList | bytes) -> bool:
        """Offer a CRL signed by the current authority (see :meth:`RevocationStore.update`).

        Raises:
            RevocationError: not a valid list of the current authority.
            RollbackError: an older number, or the same number with other content.
        """
        return self._offer(crl, offered=True)

    def _offer(self, crl: RevocationList | bytes, *, offered: bool) -> bool:
        anchors = self._anchors
        if not isinstance(crl, RevocationList):
            crl = anchors.load_crl(crl, offered=offered)
        elif not anchors.accepts_crl(crl, offered=offered):
            raise RevocationError("revocation list is not signed by the authority trusted now, "
                                  f"{anchors.current.name!r}")
        with self._lock:
            current = self._current
            if not moves_forward("revocation list number", crl.number, crl.digest,
                                 None if current is None else (current.number, current.digest)):
                return False
            self._current = crl
        CHANGES.bump()
        return True
