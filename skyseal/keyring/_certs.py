"""X.509 for the fleet: the authority's root certificate, node requests and node certificates.

Profile (see docs/keystore.md, "Certificates"):

- Authority: self-signed, subject ``CN=<authority name>``, BasicConstraints
  ``CA:TRUE, pathlen:0`` (critical), KeyUsage ``keyCertSign, cRLSign``
  (critical), SubjectKeyIdentifier, AuthorityKeyIdentifier.
- Node request: a PKCS#10 CSR signed by the node's signing key (proof of
  possession), subject ``CN=<node name>``, the ``SkysealNode`` extension in its
  extension request.
- Node certificate: subject ``CN=<node name>``, the node's signing key as the
  SubjectPublicKeyInfo, BasicConstraints ``CA:FALSE`` (critical), KeyUsage
  ``digitalSignature`` (critical), SKI, AKI = the authority's SKI, and the
  non-critical ``SkysealNode`` extension binding role, key family and the HPKE
  encryption public key (raw encoding of envelope-v1 §3.2).

``SkysealNode`` lives under ``2.25.161134681306247004054399487406293613080``, a
UUID-derived OID (ITU-T X.667 / RFC 9562 §4): it needs no registration and
cannot collide with anyone else's arc. It is skyseal's own, unregistered with
IANA. Arc ``.1`` is ``SkysealNode``; no other arcs are used.

Signing algorithms follow the key: Ed25519 and ML-DSA-65 sign X.509 directly
(no separate hash), ECDSA P-256 uses SHA-256.
"""

from __future__ import annotations

import datetime as dt
from typing import TYPE_CHECKING, Final

from cryptography import x509
from cryptography.exceptions import InvalidSignature, UnsupportedAlgorithm
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.x509.oid import NameOID

from skyseal.crypto import EncryptionKey, Family, KeyFormatError, Peer, SigningKey, VerifyKey
from skyseal.keyring._common import (
    fingerprint,
    resolve_now,
    to_us,
    validate_name,
    validate_role,
)
from skyseal.keyring._der import DerError, decode_node_info, encode_node_info
from skyseal.keyring.errors import CertificateError, KeyringValueError

if TYPE_CHECKING:
    from skyseal.keyring._revocation import RevocationList

__all__ = [
    "NODE_INFO_OID",
    "SKYSEAL_ARC",
    "AuthorityCertificate",
    "NodeCertificate",
    "NodeRequest",
    "build_authority_certificate",
    "build_node_certificate",
    "hash_for",
]

SKYSEAL_ARC: Final = "2.25.161134681306247004054399487406293613080"
"""skyseal's private OID arc (UUID-derived, unregistered)."""

NODE_INFO_OID: Final = x509.ObjectIdentifier(f"{SKYSEAL_ARC}.1")
ENVELOPE_EKU_OID: Final = x509.ObjectIdentifier(f"{SKYSEAL_ARC}.2")
"""Extended key usage of node certificates: signing skyseal envelopes, nothing else."""
"""The ``SkysealNode`` extension: role, family, encryption public key."""

_BACKDATE: Final = dt.timedelta(minutes=5)  # tolerate a little clock skew between nodes
_PEM_CERT: Final = b"-----BEGIN CERTIFICATE-----"


def hash_for(family: Family) -> hashes.SHA256 | None:
    """The ``algorithm`` argument of ``cryptography``'s ``sign`` for a key family."""
    return hashes.SHA256() if family is Family.P256 else None


def _cn(name: x509.Name, what: str) -> str:
    attrs = name.get_attributes_for_oid(NameOID.COMMON_NAME)
    if len(attrs) != 1 or len(name.rdns) != 1:
        raise CertificateError(f"{what} must have exactly one subject attribute, CN")
    value = attrs[0].value
    if not isinstance(value, str):
        raise CertificateError(f"{what} has a non-text CN")
    try:
        return validate_name(value)
    except KeyringValueError as exc:
        raise CertificateError(f"{what}: {exc}") from None


def _subject(name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])


def _node_info(exts: x509.Extensions, what: str) -> tuple[str, Family, bytes]:
    try:
        ext = exts.get_extension_for_oid(NODE_INFO_OID)
    except x509.ExtensionNotFound:
        raise CertificateError(f"{what} has no skyseal node extension") from None
    value = ext.value
    if not isinstance(value, x509.UnrecognizedExtension):  # pragma: no cover - defensive
        raise CertificateError(f"{what} has an unreadable skyseal node extension")
    try:
        role, family_name, raw = decode_node_info(value.value)
    except DerError:
        raise CertificateError(f"{what} has a malformed skyseal node extension") from None
    try:
        family = Family(family_name)
    except ValueError:
        raise CertificateError(f"{what} names an unknown key family {family_name!r}") from None
    try:
        validate_role(role)
    except KeyringValueError as exc:
        raise CertificateError(f"{what}: {exc}") from None
    return role, family, raw


def _verify_key(public: object, what: str) -> VerifyKey:
    try:
        return VerifyKey(public)  # type: ignore[arg-type]  # VerifyKey checks the type itself
    except KeyFormatError:
        raise CertificateError(
            f"{what} has a public key that is not Ed25519, ECDSA P-256 or ML-DSA-65"
        ) from None


def _public_key(obj: x509.Certificate | x509.CertificateSigningRequest, what: str) -> VerifyKey:
    try:
        public = obj.public_key()
    except (ValueError, UnsupportedAlgorithm):
        raise CertificateError(f"{what} has an unreadable public key") from None
    return _verify_key(public, what)


def _encryption_key(family: Family, raw: bytes, what: str) -> EncryptionKey:
    try:
        return EncryptionKey.from_raw(family, raw)
    except KeyFormatError:
        raise CertificateError(f"{what} has an invalid {family.value} encryption key") from None


def _load_cert(data: bytes, what: str) -> x509.Certificate:
    data = bytes(data)
    try:
        if data.lstrip().startswith(b"-----"):
            if data.count(_PEM_CERT) != 1:
                raise CertificateError(f"{what}: expected exactly one PEM certificate")
            return x509.load_pem_x509_certificate(data)
        return x509.load_der_x509_certificate(data)
    except (ValueError, x509.InvalidVersion):  # InvalidVersion is no ValueError
        raise CertificateError(f"{what}: not an X.509 certificate") from None


def _subject_of(obj: x509.Certificate | x509.CertificateSigningRequest, what: str) -> x509.Name:
    """The subject name (parsed on first use, like the issuer's)."""
    try:
        return obj.subject
    except (ValueError, TypeError):  # TypeError: a BitString attribute of another OID
        raise CertificateError(f"{what} has a malformed subject name") from None


def _issuer(cert: x509.Certificate, what: str) -> x509.Name:
    """The issuer name (``cryptography`` parses it on first use, and raises ValueError,
    or TypeError for a BitString attribute of another OID)."""
    try:
        return cert.issuer
    except (ValueError, TypeError):
        raise CertificateError(f"{what} has a malformed issuer name") from None


def _exts(obj: x509.Certificate | x509.CertificateSigningRequest, what: str) -> x509.Extensions:
    try:
        return obj.extensions
    except (ValueError, x509.DuplicateExtension):  # DuplicateExtension is no ValueError
        raise CertificateError(f"{what} has malformed or duplicate extensions") from None


def _ski(cert: x509.Certificate, what: str) -> bytes:
    try:
        return _exts(cert, what).get_extension_for_class(x509.SubjectKeyIdentifier).value.digest
    except x509.ExtensionNotFound:
        raise CertificateError(f"{what} has no subject key identifier") from None


def _aki(cert: x509.Certificate, what: str) -> bytes:
    try:
        aki = _exts(cert, what).get_extension_for_class(x509.AuthorityKeyIdentifier).value
    except x509.ExtensionNotFound:
        raise CertificateError(f"{what} has no authority key identifier") from None
    if aki.key_identifier is None:
        raise CertificateError(f"{what} has no authority key identifier")
    return aki.key_identifier


def _basic_constraints(cert: x509.Certificate, what: str) -> x509.BasicConstraints:
    try:
        return _exts(cert, what).get_extension_for_class(x509.BasicConstraints).value
    except x509.ExtensionNotFound:
        raise CertificateError(f"{what} has no basic constraints") from None


def _key_usage(cert: x509.Certificate, what: str) -> x509.KeyUsage:
    try:
        return _exts(cert, what).get_extension_for_class(x509.KeyUsage).value
    except x509.ExtensionNotFound:
        raise CertificateError(f"{what} has no key usage") from None


class NodeRequest:
    """A node's certificate request (PKCS#10 CSR), made on the node.

    Holds only public material: name, role, the signing public key (the CSR's
    key, whose signature over the request proves the node holds it) and the
    HPKE encryption public key. Load one with :meth:`from_pem`; the signature
    and contents are checked on load.

    The encryption key is asserted, not proven: a node that puts someone else's
    encryption key in its request only makes messages to itself unreadable to
    itself.
    """

    __slots__ = ("_csr", "encryption_key", "family", "name", "role", "verify_key")

    def __init__(self, csr: x509.CertificateSigningRequest) -> None:
        """Wrap and check a ``cryptography`` CSR.

        Raises:
            CertificateError: bad signature, missing or inconsistent skyseal fields.
        """
        what = "certificate request"
        try:
            valid = csr.is_signature_valid
        except (ValueError, UnsupportedAlgorithm, TypeError):
            valid = False
        if not valid:
            raise CertificateError(
                "certificate request signature is invalid (tampered, or not signed by its key)"
            )
        self.name = _cn(_subject_of(csr, what), what)
        what = f"certificate request of {self.name!r}"
        self.verify_key = _public_key(csr, what)
        role, family, raw = _node_info(_exts(csr, what), what)
        if family is not self.verify_key.family:
            raise CertificateError(
                f"{what} pairs a {self.verify_key.family.value} signing key with "
                f"a {family.value} encryption key"
            )
        self.role = role
        self.family = family
        self.encryption_key = _encryption_key(family, raw, what)
        self._csr = csr

    @classmethod
    def create(cls, *, name: str, role: str, signing_key: SigningKey,
               encryption_key: EncryptionKey) -> NodeRequest:
        """Build and sign a request (on the node: it needs the private signing key).

        Raises:
            KeyringValueError: bad name or role, or keys of different families.
        """
        validate_name(name)
        validate_role(role)
        if signing_key.family is not encryption_key.family:
            raise KeyringValueError("signing key and encryption key are of different families")
        info = encode_node_info(
            role=role, family=signing_key.family.value, encryption_key=encryption_key.raw
        )
        csr = (
            x509.CertificateSigningRequestBuilder()
            .subject_name(_subject(name))
            .add_extension(x509.UnrecognizedExtension(NODE_INFO_OID, info), critical=False)
            .sign(signing_key.crypto_key, hash_for(signing_key.family))
        )
        return cls(csr)

    @classmethod
    def from_pem(cls, data: bytes) -> NodeRequest:
        """Load and check a PEM (or DER) request.

        Raises:
            CertificateError: not a CSR, bad signature, or not a skyseal node request.
        """
        data = bytes(data)
        try:
            if data.lstrip().startswith(b"-----"):
                csr = x509.load_pem_x509_csr(data)
            else:
                csr = x509.load_der_x509_csr(data)
        except (ValueError, x509.InvalidVersion):  # InvalidVersion is no ValueError
            raise CertificateError("not a certificate request (PKCS#10 CSR)") from None
        return cls(csr)

    def to_pem(self) -> bytes:
        """PEM encoding."""
        return self._csr.public_bytes(serialization.Encoding.PEM)

    def to_der(self) -> bytes:
        """DER encoding."""
        return self._csr.public_bytes(serialization.Encoding.DER)

    @property
    def csr(self) -> x509.CertificateSigningRequest:
        """The underlying ``cryptography`` CSR."""
        return self._csr

    @property
    def sender_id(self) -> bytes:
        """The sender id the node will have."""
        return self.verify_key.sender_id

    def __repr__(self) -> str:
        return f"NodeRequest(name={self.name!r}, role={self.role!r}, family={self.family.value})"


class NodeCertificate:
    """A node certificate as parsed: name, role, keys, validity, serial.

    Parsing checks the skyseal profile, not the issuer: use
    :meth:`AuthorityCertificate.verify` for that.
    """

    __slots__ = (
        "_cert",
        "authority_key_id",
        "encryption_key",
        "family",
        "name",
        "not_after",
        "not_before",
        "role",
        "serial",
        "verify_key",
    )

    def __init__(self, cert: x509.Certificate) -> None:
        """Wrap and check a ``cryptography`` certificate against the node profile.

        Raises:
            CertificateError: not a skyseal node certificate.
        """
        what = "node certificate"
        self.name = _cn(_subject_of(cert, what), what)
        what = f"certificate of {self.name!r}"
        if _basic_constraints(cert, what).ca:
            raise CertificateError(f"{what} is a CA certificate, not a node certificate")
        if not _key_usage(cert, what).digital_signature:
            raise CertificateError(f"{what} does not allow digitalSignature")
        self.verify_key = _public_key(cert, what)
        role, family, raw = _node_info(_exts(cert, what), what)
        if family is not self.verify_key.family:
            raise CertificateError(f"{what} mixes key families")
        self.role = role
        self.family = family
        self.encryption_key = _encryption_key(family, raw, what)
        self.authority_key_id = _aki(cert, what)
        _issuer(cert, what)  # parsed now: issued() compares it
        self.serial: int = cert.serial_number
        self.not_before: dt.datetime = cert.not_valid_before_utc
        self.not_after: dt.datetime = cert.not_valid_after_utc
        self._cert = cert

    @classmethod
    def from_pem(cls, data: bytes) -> NodeCertificate:
        """Load one PEM (or DER) node certificate.

        Raises:
            CertificateError: not exactly one certificate, or not a skyseal node certificate.
        """
        return cls(_load_cert(data, "node certificate"))

    def to_pem(self) -> bytes:
        """PEM encoding."""
        return self._cert.public_bytes(serialization.Encoding.PEM)

    def to_der(self) -> bytes:
        """DER encoding."""
        return self._cert.public_bytes(serialization.Encoding.DER)

    @property
    def x509(self) -> x509.Certificate:
        """The underlying ``cryptography`` certificate."""
        return self._cert

    @property
    def sender_id(self) -> bytes:
        """The 16-byte sender id of the node's signing key."""
        return self.verify_key.sender_id

    @property
    def fingerprint(self) -> str:
        """SHA-256 of the DER, hex."""
        return fingerprint(self.to_der())

    @property
    def serial_hex(self) -> str:
        """The serial number as lower-case hex (as ``list`` and ``revoke`` show it)."""
        return f"{self.serial:x}"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, NodeCertificate) and other._cert == self._cert

    def __hash__(self) -> int:
        return hash(self._cert)

    def __repr__(self) -> str:
        return (
            f"NodeCertificate(name={self.name!r}, role={self.role!r}, "
            f"family={self.family.value}, serial={self.serial_hex})"
        )


class AuthorityCertificate:
    """The fleet authority's self-signed root certificate: the fleet's trust anchor."""

    __slots__ = ("_cert", "_der", "family", "key_id", "name", "not_after", "not_before",
                 "verify_key")

    def __init__(self, cert: x509.Certificate) -> None:
        """Wrap and check a ``cryptography`` certificate against the authority profile.

        Raises:
            CertificateError: not a self-signed skyseal authority certificate.
        """
        what = "authority certificate"
        self.name = _cn(_subject_of(cert, what), what)
        what = f"authority certificate {self.name!r}"
        bc = _basic_constraints(cert, what)
        usage = _key_usage(cert, what)
        if not bc.ca or not usage.key_cert_sign or not usage.crl_sign:
            raise CertificateError(f"{what} is not a CA certificate with keyCertSign and cRLSign")
        if _issuer(cert, what) != cert.subject:
            raise CertificateError(f"{what} is not self-signed")
        self.verify_key = _public_key(cert, what)
        self.family = self.verify_key.family
        self.key_id = _ski(cert, what)
        if _aki(cert, what) != self.key_id:
            raise CertificateError(f"{what} is not self-signed (key identifiers differ)")
        try:
            cert.verify_directly_issued_by(cert)
        except (ValueError, TypeError, InvalidSignature, UnsupportedAlgorithm):
            raise CertificateError(f"{what} has an invalid self-signature") from None
        self.not_before: dt.datetime = cert.not_valid_before_utc
        self.not_after: dt.datetime = cert.not_valid_after_utc
        self._cert = cert
        self._der = cert.public_bytes(serialization.Encoding.DER)

    @classmethod
    def from_pem(cls, data: bytes) -> AuthorityCertificate:
        """Load one PEM (or DER) authority certificate.

        Raises:
            CertificateError: not exactly one certificate, or not a skyseal authority.
        """
        return cls(_load_cert(data, "authority certificate"))

    def to_pem(self) -> bytes:
        """PEM encoding."""
        return self._cert.public_bytes(serialization.Encoding.PEM)

    def to_der(self) -> bytes:
        """DER encoding."""
        return self._der

    @property
    def x509(self) -> x509.Certificate:
        """The underlying ``cryptography`` certificate."""
        return self._cert

    @property
    def fingerprint(self) -> str:
        """SHA-256 of the certificate DER, hex (64 characters)."""
        return fingerprint(self._der)

    @property
    def pin(self) -> str:
        """The first 16 bytes of :attr:`fingerprint`, hex: what enrollment tokens carry."""
        return self.fingerprint[:32]

    def issued(self, cert: NodeCertificate) -> bool:
        """Whether ``cert`` names this authority as issuer (name and key id); no signature check."""
        return cert.x509.issuer == self._cert.subject and cert.authority_key_id == self.key_id

    def verify(
        self,
        cert: NodeCertificate,
        *,
        now: dt.datetime | None = None,
        check_time: bool = True,
        revocations: RevocationList | None = None,
    ) -> Peer:
        """Verify that this authority issued ``cert`` and return the node as a :class:`Peer`.

        The peer's validity is the intersection of the node's and the
        authority's; ``revoked`` is set from ``revocations``.

        Args:
            cert: the node certificate.
            now: the time to check validity at (default: the current time).
            check_time: ``False`` skips the validity check (a trust store leaves it
                to the receiver, which rejects with ``EXPIRED``).
            revocations: the current revocation list of this authority, if any.

        Returns:
            The node as a receiver sees it.

        Raises:
            CertificateError: another issuer, a bad signature, or not valid at ``now``.
            KeyringValueError: ``revocations`` is another authority's list.
        """
        what = f"certificate of {cert.name!r} (serial {cert.serial_hex})"
        if revocations is not None and revocations.authority != self:
            raise KeyringValueError("the revocation list belongs to another authority")
        if not self.issued(cert):
            raise CertificateError(f"{what} was not issued by authority {self.name!r}")
        try:
            cert.x509.verify_directly_issued_by(self._cert)
        except (ValueError, TypeError, InvalidSignature, UnsupportedAlgorithm):
            raise CertificateError(f"{what} has an invalid signature") from None
        not_before = max(cert.not_before, self.not_before)
        not_after = min(cert.not_after, self.not_after)
        if check_time:
            when = resolve_now(now)
            if when < not_before:
                raise CertificateError(f"{what} is not valid before {not_before.isoformat()}")
            if when > not_after:
                raise CertificateError(f"{what} expired at {not_after.isoformat()}")
        revoked = revocations is not None and revocations.is_revoked(cert.serial)
        return Peer(
            name=cert.name,
            role=cert.role,
            verify_key=cert.verify_key,
            encryption_key=cert.encryption_key,
            not_before_us=to_us(not_before),
            not_after_us=to_us(not_after),
            revoked=revoked,
        )

    def __eq__(self, other: object) -> bool:
        return isinstance(other, AuthorityCertificate) and other._der == self._der

    def __hash__(self) -> int:
        return hash(self._der)

    def __repr__(self) -> str:
        return f"AuthorityCertificate(name={self.name!r}, family={self.family.value}, " \
               f"pin={self.pin})"


def _window(now: dt.datetime, validity: dt.timedelta) -> tuple[dt.datetime, dt.datetime]:
    if not isinstance(validity, dt.timedelta) or validity <= dt.timedelta(0):
        raise KeyringValueError("validity must be a positive timedelta")
    start = now.replace(microsecond=0)
    return start - _BACKDATE, start + validity


def build_ca_certificate(
    *, subject: x509.Name, subject_key: VerifyKey, subject_key_id: bytes, issuer: x509.Name,
    issuer_key_id: bytes, signing_key: SigningKey, not_before: dt.datetime,
    not_after: dt.datetime,
) -> x509.Certificate:
    """An authority's CA certificate (keyCertSign, cRLSign, path length 0) for
    ``subject_key``, signed by ``signing_key``: self-signed, or an authority's
    cross-certificate for another (docs/keystore.md §7.1)."""
    return (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(issuer)
        .public_key(subject_key.crypto_key)
        .serial_number(x509.random_serial_number())
        .not_valid_before(not_before)
        .not_valid_after(not_after)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=False, content_commitment=False, key_encipherment=False,
                data_encipherment=False, key_agreement=False, key_cert_sign=True,
                crl_sign=True, encipher_only=False, decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier(subject_key_id), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier(
                key_identifier=issuer_key_id, authority_cert_issuer=None,
                authority_cert_serial_number=None,
            ),
            critical=False,
        )
        .sign(signing_key.crypto_key, hash_for(signing_key.family))
    )


def build_authority_certificate(
    key: SigningKey, *, name: str, validity: dt.timedelta, now: dt.datetime
) -> x509.Certificate:
    """A self-signed authority certificate for ``key`` (see the module docstring)."""
    subject = _subject(validate_name(name))
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public().crypto_key).digest
    not_before, not_after = _window(now, validity)
    return build_ca_certificate(subject=subject, subject_key=key.public(), subject_key_id=ski,
                                issuer=subject, issuer_key_id=ski, signing_key=key,
                                not_before=not_before, not_after=not_after)


def build_node_certificate(
    request: NodeRequest,
    *,
    authority: AuthorityCertificate,
    key: SigningKey,
    validity: dt.timedelta,
    now: dt.datetime,
    serial: int | None = None,
) -> x509.Certificate:
    """A node certificate for ``request`` signed by the authority's ``key``.

    The end of validity is clipped to the authority's own.

    Raises:
        CertificateError: the authority is not valid at ``now``.
        KeyringValueError: bad validity or serial.
    """
    if not authority.not_before <= now <= authority.not_after:
        raise CertificateError(f"authority {authority.name!r} is not valid at {now.isoformat()}")
    not_before, not_after = _window(now, validity)
    not_after = min(not_after, authority.not_after)
    if serial is None:
        serial = x509.random_serial_number()
    elif not isinstance(serial, int) or not 0 < serial < 2**159:
        raise KeyringValueError("serial must be a positive integer below 2**159")
    public = request.verify_key.crypto_key
    info = encode_node_info(
        role=request.role, family=request.family.value, encryption_key=request.encryption_key.raw
    )
    return (
        x509.CertificateBuilder()
        .subject_name(_subject(request.name))
        .issuer_name(authority.x509.subject)
        .public_key(public)
        .serial_number(serial)
        .not_valid_before(not_before)
        .not_valid_after(not_after)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True, content_commitment=False, key_encipherment=False,
                data_encipherment=False, key_agreement=False, key_cert_sign=False,
                crl_sign=False, encipher_only=False, decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(public), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier(
                key_identifier=authority.key_id, authority_cert_issuer=None,
                authority_cert_serial_number=None,
            ),
            critical=False,
        )
        .add_extension(x509.UnrecognizedExtension(NODE_INFO_OID, info), critical=False)
        # An explicit purpose that is neither TLS client nor server: an envelope
        # identity certificate can then never serve as a Zenoh link certificate.
        .add_extension(x509.ExtendedKeyUsage([ENVELOPE_EKU_OID]), critical=False)
        .sign(key.crypto_key, hash_for(key.family))
    )
