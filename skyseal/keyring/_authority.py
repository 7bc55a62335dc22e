"""The fleet authority (private side) and node identities (private side)."""

from __future__ import annotations

import datetime as dt
import os
import threading
from collections.abc import Iterable
from typing import Final

from cryptography.exceptions import UnsupportedAlgorithm

from skyseal.crypto import DecryptionKey, Family, Peer, Random, SigningKey
from skyseal.keyring._certs import (
    AuthorityCertificate,
    NodeCertificate,
    NodeRequest,
    build_authority_certificate,
    build_node_certificate,
)
from skyseal.keyring._common import resolve_now, to_us, validate_name, validate_role
from skyseal.keyring._policy import Grant, Policy
from skyseal.keyring._revocation import Revocation, RevocationList
from skyseal.keyring._rotation import DEFAULT_TRANSITION_WINDOW, AuthorityTransition
from skyseal.keyring.errors import CertificateError, IssueRefusedError, KeyringValueError

__all__ = [
    "DEFAULT_AUTHORITY_NAME",
    "DEFAULT_AUTHORITY_VALIDITY",
    "DEFAULT_CRL_INTERVAL",
    "DEFAULT_NODE_VALIDITY",
    "SERIAL_BITS",
    "Authority",
    "NodeIdentity",
    "new_serial",
    "serial_reused",
]

DEFAULT_AUTHORITY_NAME: Final = "skyseal-authority"
DEFAULT_AUTHORITY_VALIDITY: Final = dt.timedelta(days=3650)
DEFAULT_NODE_VALIDITY: Final = dt.timedelta(days=365)
DEFAULT_CRL_INTERVAL: Final = dt.timedelta(days=30)
SERIAL_BITS: Final = 159
"""A node certificate serial is a positive integer below 2**159: at most 20 DER octets."""


def new_serial(rng: Random | None = None) -> int:
    """A fresh certificate serial: 159 random bits, never 0 (RFC 5280 §4.1.2.2: <= 20 octets).

    Args:
        rng: deterministic randomness, for tests only (default ``os.urandom``).
    """
    draw = rng or os.urandom
    while True:
        serial = int.from_bytes(draw(20), "big") >> (160 - SERIAL_BITS)
        if serial:
            return serial


def serial_reused(serial: int, authority: str) -> IssueRefusedError:
    """The one refusal of a serial that already names a certificate of this authority."""
    return IssueRefusedError(
        f"serial {serial:x} was already issued by authority {authority!r}; refusing to issue "
        "a second certificate with it (revoking a serial revokes every certificate that "
        "carries it): leave serial unset for a fresh random one"
    )


def _family(value: object) -> Family:
    if isinstance(value, Family):
        return value
    try:
        return Family(str(value))
    except ValueError:
        known = ", ".join(f.value for f in Family)
        raise KeyringValueError(f"unknown key family {value!r}; known: {known}") from None


class Authority:
    """The fleet authority: its private signing key and its root certificate.

    Create one with :meth:`create`; the keystore loads one with the constructor.
    The authority issues node certificates from node requests, signs policies
    and revocation lists. Its private key is never printed.

    Serials are unique by construction: each certificate gets 159 fresh random
    bits unless one is given, and an object never issues the same serial twice
    (it remembers every serial it issued, and those it was told of with
    ``issued_serials``). A keystore also refuses a serial already recorded
    under ``authority/issued`` (:meth:`Keystore.issue`, :meth:`Keystore.save_issued`).
    """

    __slots__ = ("_certificate", "_key", "_lock", "_serials")

    def __init__(self, key: SigningKey, certificate: AuthorityCertificate, *,
                 issued_serials: Iterable[int] = ()) -> None:
        """Pair a signing key with its certificate.

        Args:
            key: the authority's private signing key.
            certificate: its root certificate.
            issued_serials: serials this authority issued before (refused by :meth:`issue`).

        Raises:
            KeyringValueError: the key is not the certificate's key.
        """
        if key.public() != certificate.verify_key:
            raise KeyringValueError("the authority key does not match the authority certificate")
        self._key = key
        self._certificate = certificate
        self._serials: set[int] = set(issued_serials)
        self._lock = threading.Lock()

    @classmethod
    def create(
        cls,
        *,
        name: str = DEFAULT_AUTHORITY_NAME,
        family: Family | str = Family.ED25519,
        validity: dt.timedelta = DEFAULT_AUTHORITY_VALIDITY,
        now: dt.datetime | None = None,
        rng: Random | None = None,
    ) -> Authority:
        """A new authority with a fresh key and a self-signed root certificate.

        Args:
            name: the authority's CN.
            family: ``Family.ED25519`` (default), ``P256`` or ``PQ`` (ML-DSA-65).
            validity: how long the root certificate is valid.
            now: the issue time (default: now).
            rng: deterministic randomness, for test vectors only.

        Raises:
            KeyringValueError: bad name, family or validity.
        """
        key = SigningKey.generate(_family(family), rng=rng)
        cert = build_authority_certificate(
            key, name=name, validity=validity, now=resolve_now(now)
        )
        return cls(key, AuthorityCertificate(cert))

    @property
    def certificate(self) -> AuthorityCertificate:
        """The root certificate (public)."""
        return self._certificate

    def public(self) -> AuthorityCertificate:
        """The root certificate (public); same as :attr:`certificate`."""
        return self._certificate

    @property
    def signing_key(self) -> SigningKey:
        """The private key (for the keystore; never print it)."""
        return self._key

    @property
    def name(self) -> str:
        """The authority's CN."""
        return self._certificate.name

    @property
    def family(self) -> Family:
        """The authority key's family."""
        return self._certificate.family

    def rotate(
        self,
        *,
        name: str | None = None,
        family: Family | str | None = None,
        validity: dt.timedelta = DEFAULT_AUTHORITY_VALIDITY,
        window: dt.timedelta = DEFAULT_TRANSITION_WINDOW,
        now: dt.datetime | None = None,
        rng: Random | None = None,
    ) -> tuple[Authority, AuthorityTransition]:
        """A successor authority (fresh key) and the transition cross-signed by both.

        This authority signs the successor's key (the *forward* certificate a
        node that pins only this authority verifies) and the successor signs
        this one's (the *backward* certificate); both are valid for ``window``
        from ``now``, after which this authority is retired everywhere
        (docs/keystore.md, "Authority rotation").

        Args:
            name: the successor's CN (default: this authority's).
            family: its key family (default: this authority's).
            validity: how long its root certificate is valid.
            window: how long both authorities are accepted.
            now: the start of the window (default: now).
            rng: deterministic randomness, for test vectors only.

        Raises:
            KeyringValueError: bad name, family, validity or window.
        """
        when = resolve_now(now)
        successor = Authority.create(name=self.name if name is None else name,
                                     family=self.family if family is None else family,
                                     validity=validity, now=when, rng=rng)
        transition = AuthorityTransition.sign(self._certificate, self._key,
                                              successor.certificate, successor.signing_key,
                                              window=window, now=when)
        return successor, transition

    def issue(
        self,
        request: NodeRequest,
        *,
        validity: dt.timedelta = DEFAULT_NODE_VALIDITY,
        now: dt.datetime | None = None,
        serial: int | None = None,
    ) -> NodeCertificate:
        """Issue a node certificate for a verified request.

        Args:
            request: the node's request; its signature is checked again here.
            validity: how long the certificate is valid (clipped to the authority's).
            now: the issue time (default: now).
            serial: the serial number (default: 159 fresh random bits, see
                :func:`new_serial`); one this authority already issued is refused.

        Raises:
            CertificateError: the request's signature is invalid, or the authority
                is not valid at ``now``.
            IssueRefusedError: ``serial`` was already issued by this authority.
            KeyringValueError: bad validity or serial.
        """
        if not isinstance(request, NodeRequest):
            raise KeyringValueError("request must be a NodeRequest")
        try:
            valid = request.csr.is_signature_valid
        except (ValueError, TypeError, UnsupportedAlgorithm):
            valid = False
        if not valid:  # pragma: no cover - NodeRequest already refuses this
            raise CertificateError("certificate request signature is invalid")
        if serial is not None and (isinstance(serial, bool) or not isinstance(serial, int)):
            raise KeyringValueError("serial must be a positive integer below 2**159")
        with self._lock:  # two threads of one key service never share a serial
            if serial is None:
                serial = new_serial()
                while serial in self._serials:  # pragma: no cover - 2**-159 per issued serial
                    serial = new_serial()
            elif serial in self._serials:
                raise serial_reused(serial, self.name)
            cert = build_node_certificate(
                request, authority=self._certificate, key=self._key, validity=validity,
                now=resolve_now(now), serial=serial,
            )
            self._serials.add(serial)
        return NodeCertificate(cert)

    def issued_serials(self) -> frozenset[int]:
        """The serials this object issued or was told of (``issued_serials``)."""
        with self._lock:
            return frozenset(self._serials)

    def sign_policy(
        self, grants: Iterable[Grant], *, serial: int, now: dt.datetime | None = None
    ) -> Policy:
        """A signed policy document with these grants.

        Raises:
            KeyringValueError: bad serial or grants.
        """
        return Policy.sign(grants, authority=self._certificate, key=self._key, serial=serial,
                           now=resolve_now(now))

    def revocation_list(
        self,
        revoked: Iterable[Revocation],
        *,
        number: int,
        now: dt.datetime | None = None,
        next_update: dt.timedelta = DEFAULT_CRL_INTERVAL,
    ) -> RevocationList:
        """A signed CRL listing ``revoked``, with CRL number ``number``.

        Raises:
            KeyringValueError: bad number or interval, duplicate serials.
        """
        return RevocationList.sign(revoked, authority=self._certificate, key=self._key,
                                   number=number, now=resolve_now(now), next_update=next_update)

    def __repr__(self) -> str:
        return f"Authority(name={self.name!r}, family={self.family.value})"


class NodeIdentity:
    """A node's private identity: signing key, decryption key, and (once issued) certificate.

    Generated on the node (:meth:`generate`); its private keys never leave it.
    It produces a :meth:`request` for the authority and takes the certificate
    back with :meth:`with_certificate`.
    """

    __slots__ = ("_certificate", "_decryption_key", "_signing_key", "name", "role")

    def __init__(
        self,
        *,
        name: str,
        role: str,
        signing_key: SigningKey,
        decryption_key: DecryptionKey,
        certificate: NodeCertificate | None = None,
    ) -> None:
        """Assemble an identity from its parts.

        Raises:
            KeyringValueError: bad name or role, keys of different families.
            CertificateError: ``certificate`` is not for these keys, name and role.
        """
        self.name = validate_name(name)
        self.role = validate_role(role)
        if signing_key.family is not decryption_key.family:
            raise KeyringValueError("signing key and decryption key are of different families")
        self._signing_key = signing_key
        self._decryption_key = decryption_key
        self._certificate: NodeCertificate | None = None
        if certificate is not None:
            self._check(certificate)
            self._certificate = certificate

    @classmethod
    def generate(
        cls, name: str, *, role: str, family: Family | str = Family.ED25519,
        rng: Random | None = None,
    ) -> NodeIdentity:
        """Fresh keys for a node called ``name`` with ``role``.

        Raises:
            KeyringValueError: bad name, role or family.
        """
        fam = _family(family)
        return cls(
            name=name,
            role=role,
            signing_key=SigningKey.generate(fam, rng=rng),
            decryption_key=DecryptionKey.generate(fam, rng=rng),
        )

    def _check(self, cert: NodeCertificate) -> None:
        if cert.verify_key != self._signing_key.public():
            raise CertificateError(f"certificate of {cert.name!r} is for another signing key")
        if cert.encryption_key != self._decryption_key.public():
            raise CertificateError(f"certificate of {cert.name!r} is for another encryption key")
        if (cert.name, cert.role) != (self.name, self.role):
            raise CertificateError(
                f"certificate is for {cert.name!r} (role {cert.role!r}), not {self.name!r} "
                f"(role {self.role!r})"
            )

    @property
    def family(self) -> Family:
        """The node's key family."""
        return self._signing_key.family

    @property
    def signing_key(self) -> SigningKey:
        """The private signing key (never print it)."""
        return self._signing_key

    @property
    def decryption_key(self) -> DecryptionKey:
        """The private HPKE key (never print it)."""
        return self._decryption_key

    @property
    def certificate(self) -> NodeCertificate | None:
        """The node's certificate, once issued and installed."""
        return self._certificate

    @property
    def sender_id(self) -> bytes:
        """The 16-byte sender id of this node."""
        return self._signing_key.public().sender_id

    def request(self) -> NodeRequest:
        """A certificate request for the authority (signed by the node's key)."""
        return NodeRequest.create(
            name=self.name, role=self.role, signing_key=self._signing_key,
            encryption_key=self._decryption_key.public(),
        )

    def with_certificate(self, certificate: NodeCertificate) -> NodeIdentity:
        """This identity with its issued certificate.

        Raises:
            CertificateError: the certificate is for other keys, another name or role.
        """
        return NodeIdentity(name=self.name, role=self.role, signing_key=self._signing_key,
                            decryption_key=self._decryption_key, certificate=certificate)

    def peer(self) -> Peer:
        """This node as others see it (from its own certificate; not chain-verified).

        Raises:
            CertificateError: no certificate installed yet.
        """
        cert = self._certificate
        if cert is None:
            raise CertificateError(f"node {self.name!r} has no certificate yet")
        return Peer(name=cert.name, role=cert.role, verify_key=cert.verify_key,
                    encryption_key=cert.encryption_key, not_before_us=to_us(cert.not_before),
                    not_after_us=to_us(cert.not_after))

    def __repr__(self) -> str:
        state = "certified" if self._certificate is not None else "no certificate"
        return (
            f"NodeIdentity(name={self.name!r}, role={self.role!r}, family={self.family.value}, "
            f"{state})"
        )
