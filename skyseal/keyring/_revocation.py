"""Revocation: the authority's X.509 CRL, and a holder that never goes backwards.

The CRL number (RFC 5280 §5.2.3) is the list's serial. A :class:`RevocationList`
object exists only verified (:meth:`RevocationList.load`) or freshly signed by
the authority. :class:`RevocationStore` keeps the newest one and refuses an
older number, or the same number with different content, with
:class:`RollbackError`. A list whose ``next_update`` has passed is still
enforced: an out-of-date list is better than none, and the store only ever
moves forward.
"""

from __future__ import annotations

import datetime as dt
import enum
import hashlib
import threading
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Final

from cryptography import x509
from cryptography.hazmat.primitives import serialization

from skyseal.crypto import CHANGES, SigningKey
from skyseal.keyring._certs import AuthorityCertificate, hash_for
from skyseal.keyring._common import moves_forward
from skyseal.keyring.errors import KeyringValueError, RevocationError

__all__ = ["Revocation", "RevocationList", "RevocationReason", "RevocationStore"]

_PEM_CRL: Final = b"-----BEGIN X509 CRL-----"


class RevocationReason(enum.StrEnum):
    """Why a certificate was revoked (the RFC 5280 reason codes skyseal uses)."""

    UNSPECIFIED = "unspecified"
    KEY_COMPROMISE = "key-compromise"
    AFFILIATION_CHANGED = "affiliation-changed"
    SUPERSEDED = "superseded"
    CESSATION_OF_OPERATION = "cessation-of-operation"


_TO_X509: Final = {
    RevocationReason.UNSPECIFIED: x509.ReasonFlags.unspecified,
    RevocationReason.KEY_COMPROMISE: x509.ReasonFlags.key_compromise,
    RevocationReason.AFFILIATION_CHANGED: x509.ReasonFlags.affiliation_changed,
    RevocationReason.SUPERSEDED: x509.ReasonFlags.superseded,
    RevocationReason.CESSATION_OF_OPERATION: x509.ReasonFlags.cessation_of_operation,
}
_FROM_X509: Final = {v: k for k, v in _TO_X509.items()}


@dataclass(frozen=True, slots=True, kw_only=True)
class Revocation:
    """One revoked certificate.

    Attributes:
        serial: the certificate's serial number.
        revoked_at: when it was revoked (aware datetime).
        reason: why.
    """

    serial: int
    revoked_at: dt.datetime
    reason: RevocationReason = RevocationReason.UNSPECIFIED

    def __post_init__(self) -> None:
        if not isinstance(self.serial, int) or self.serial <= 0:
            raise KeyringValueError("a revoked serial must be a positive integer")
        if not isinstance(self.revoked_at, dt.datetime) or self.revoked_at.tzinfo is None:
            raise KeyringValueError("revoked_at must be a timezone-aware datetime")
        if not isinstance(self.reason, RevocationReason):
            raise KeyringValueError("reason must be a RevocationReason")


def _reason(entry: x509.RevokedCertificate) -> RevocationReason:
    try:
        flag = entry.extensions.get_extension_for_class(x509.CRLReason).value.reason
    except x509.ExtensionNotFound:
        return RevocationReason.UNSPECIFIED
    return _FROM_X509.get(flag, RevocationReason.UNSPECIFIED)


class RevocationList:
    """A verified certificate revocation list of one authority."""

    __slots__ = ("_crl", "_der", "_serials", "authority", "entries", "last_update", "next_update",
                 "number")

    def __init__(self, crl: x509.CertificateRevocationList, authority: AuthorityCertificate
                 ) -> None:
        """Verify ``crl`` against ``authority``.

        Raises:
            RevocationError: another issuer, a bad signature, no CRL number, bad entries.
        """
        try:
            issuer = crl.issuer  # parsed on first use
        except (ValueError, TypeError):  # TypeError: a BitString attribute of another OID
            raise RevocationError("revocation list has a malformed issuer name") from None
        if issuer != authority.x509.subject:
            raise RevocationError(f"revocation list was not issued by authority {authority.name!r}")
        try:
            exts = crl.extensions
            aki = exts.get_extension_for_class(x509.AuthorityKeyIdentifier).value.key_identifier
            number = exts.get_extension_for_class(x509.CRLNumber).value.crl_number
        except (ValueError, x509.ExtensionNotFound, x509.DuplicateExtension):
            raise RevocationError("revocation list lacks a CRL number or key identifier") from None
        if aki != authority.key_id:
            raise RevocationError(f"revocation list was not issued by authority {authority.name!r}")
        try:
            valid = crl.is_signature_valid(authority.verify_key.crypto_key)
        except (ValueError, TypeError):
            valid = False
        if not valid:
            raise RevocationError("revocation list signature is invalid")
        try:
            entries = [
                Revocation(
                    serial=entry.serial_number,
                    revoked_at=entry.revocation_date_utc,
                    reason=_reason(entry),
                )
                for entry in crl
            ]
        except (ValueError, KeyringValueError, x509.DuplicateExtension):
            raise RevocationError("revocation list has a malformed entry") from None
        self._crl = crl
        self._der = crl.public_bytes(serialization.Encoding.DER)
        self.authority = authority
        self.number: int = number
        self.last_update: dt.datetime = crl.last_update_utc
        self.next_update: dt.datetime | None = crl.next_update_utc
        self.entries: tuple[Revocation, ...] = tuple(sorted(entries, key=lambda e: e.serial))
        self._serials = frozenset(e.serial for e in entries)

    @classmethod
    def load(cls, data: bytes, *, authority: AuthorityCertificate) -> RevocationList:
        """Parse a PEM or DER CRL and verify it against ``authority``.

        Raises:
            RevocationError: not a CRL, or not a valid CRL of this authority.
        """
        data = bytes(data)
        try:
            if data.lstrip().startswith(b"-----"):
                if data.count(_PEM_CRL) != 1:
                    raise RevocationError("expected exactly one PEM revocation list")
                crl = x509.load_pem_x509_crl(data)
            else:
                crl = x509.load_der_x509_crl(data)
        except (ValueError, x509.InvalidVersion):  # InvalidVersion is no ValueError
            raise RevocationError("not an X.509 revocation list") from None
        return cls(crl, authority)

    @classmethod
    def sign(
        cls,
        entries: Iterable[Revocation],
        *,
        authority: AuthorityCertificate,
        key: SigningKey,
        number: int,
        now: dt.datetime,
        next_update: dt.timedelta,
    ) -> RevocationList:
        """Build and sign a CRL (used by :meth:`skyseal.keyring.Authority.revocation_list`).

        Raises:
            KeyringValueError: bad number, interval or duplicate serials.
        """
        if not isinstance(number, int) or number < 1:
            raise KeyringValueError("CRL number must be a positive integer")
        if next_update <= dt.timedelta(0):
            raise KeyringValueError("next_update must be a positive timedelta")
        start = now.replace(microsecond=0)
        builder = (
            x509.CertificateRevocationListBuilder()
            .issuer_name(authority.x509.subject)
            .last_update(start)
            .next_update(start + next_update)
            .add_extension(x509.CRLNumber(number), critical=False)
            .add_extension(
                x509.AuthorityKeyIdentifier(
                    key_identifier=authority.key_id, authority_cert_issuer=None,
                    authority_cert_serial_number=None,
                ),
                critical=False,
            )
        )
        seen: set[int] = set()
        for entry in entries:
            if entry.serial in seen:
                raise KeyringValueError(f"serial {entry.serial:x} is listed twice")
            seen.add(entry.serial)
            revoked = (
                x509.RevokedCertificateBuilder()
                .serial_number(entry.serial)
                .revocation_date(entry.revoked_at.replace(microsecond=0))
            )
            if entry.reason is not RevocationReason.UNSPECIFIED:  # RFC 5280: omit unspecified
                revoked = revoked.add_extension(
                    x509.CRLReason(_TO_X509[entry.reason]), critical=False
                )
            builder = builder.add_revoked_certificate(revoked.build())
        return cls(builder.sign(key.crypto_key, hash_for(key.family)), authority)

    def is_revoked(self, serial: int) -> bool:
        """Whether the certificate with this serial number is revoked."""
        return serial in self._serials

    @property
    def serials(self) -> frozenset[int]:
        """All revoked serial numbers."""
        return self._serials

    def is_current(self, now: dt.datetime) -> bool:
        """Whether ``now`` is before ``next_update`` (an older list is still enforced)."""
        return self.next_update is None or now <= self.next_update

    def to_pem(self) -> bytes:
        """PEM encoding (``openssl crl -text`` reads it)."""
        return self._crl.public_bytes(serialization.Encoding.PEM)

    def to_der(self) -> bytes:
        """DER encoding."""
        return self._der

    @property
    def digest(self) -> bytes:
        """SHA-256 of the DER."""
        return hashlib.sha256(self._der).digest()

    def __repr__(self) -> str:
        return f"RevocationList(number={self.number}, revoked={len(self._serials)})"


class RevocationStore:
    """The current revocation list of one authority; only ever moves forward.

    Reads (:attr:`current`, :meth:`is_revoked`) take no lock and see either the
    old or the new list; :meth:`update` is serialised, and bumps
    :data:`skyseal.crypto.CHANGES`.
    """

    __slots__ = ("_authority", "_current", "_lock")
    follows_changes: Final = True  # update() bumps CHANGES

    def __init__(self, authority: AuthorityCertificate, current: RevocationList | None = None
                 ) -> None:
        """Hold revocation lists of ``authority``, starting from ``current``.

        Raises:
            RevocationError: ``current`` belongs to another authority.
        """
        self._authority = authority
        self._lock = threading.Lock()
        self._current: RevocationList | None = None
        if current is not None:
            self.update(current)

    @property
    def authority(self) -> AuthorityCertificate:
        """Whose lists this store holds."""
        return self._authority

    @property
    def current(self) -> RevocationList | None:
        """The newest accepted list, or ``None``."""
        return self._current

    def is_revoked(self, serial: int) -> bool:
        """Whether the current list revokes ``serial``."""
        current = self._current
        return current is not None and current.is_revoked(serial)

    def update(self, crl: RevocationList | bytes) -> bool:
        """Offer a new list (an object or PEM/DER bytes, verified here).

        Returns:
            ``True`` when it replaced the current list, ``False`` when it is the
            current list again.

        Raises:
            RevocationError: not a valid list of this store's authority.
            RollbackError: an older CRL number, or the same number with other content.
        """
        if not isinstance(crl, RevocationList):
            crl = RevocationList.load(crl, authority=self._authority)
        elif crl.authority != self._authority:
            raise RevocationError("revocation list belongs to another authority")
        with self._lock:
            current = self._current
            if not moves_forward("revocation list number", crl.number, crl.digest,
                                 None if current is None else (current.number, current.digest)):
                return False
            self._current = crl
        CHANGES.bump()
        return True
