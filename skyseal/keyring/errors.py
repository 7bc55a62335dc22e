"""Errors of :mod:`skyseal.keyring`.

Every message is one line that names the file or object at fault and, where
there is one, the fix. No message contains key material::

    SkysealError
    └── KeyringError                   anything the keyring refuses
        ├── KeystoreError              an on-disk keystore problem
        │   ├── KeystoreNotFoundError  a keystore directory or file is missing
        │   ├── KeystoreExistsError    refusing to overwrite an existing file
        │   ├── KeyPermissionError     a file or directory mode breaks the file rule
        │   │                          (a private file group/world accessible, a
        │   │                          directory or public file group/world writable)
        │   ├── PassphraseError        passphrase missing or wrong
        │   ├── CorruptFileError       a file cannot be parsed
        │   └── ForeignFileError       a valid file that does not belong here
        │                              (wrong key family, another authority, ...)
        ├── CertificateError           a certificate or request failed verification
        ├── IssueRefusedError          the authority refuses to issue: the name has a
        │                              valid certificate, the role was not granted, the
        │                              key is certified already
        ├── PolicyError                a grants file or signed policy was refused
        ├── RevocationError            a revocation list was refused
        ├── RollbackError              an older (or conflicting) policy/CRL was offered
        ├── EnrollmentError            an enrollment token is unknown, used or expired
        └── KeyringValueError          caller misuse (also ValueError)
            └── KeyExprError           not a valid Zenoh key expression (also ValueError)
"""

from __future__ import annotations

from skyseal.errors import SkysealError

__all__ = [
    "CertificateError",
    "CorruptFileError",
    "EnrollmentError",
    "ForeignFileError",
    "IssueRefusedError",
    "KeyExprError",
    "KeyPermissionError",
    "KeyringError",
    "KeyringValueError",
    "KeystoreError",
    "KeystoreExistsError",
    "KeystoreNotFoundError",
    "PassphraseError",
    "PolicyError",
    "RevocationError",
    "RollbackError",
]


class KeyringError(SkysealError):
    """Base class of every error :mod:`skyseal.keyring` raises."""


class KeystoreError(KeyringError):
    """An on-disk keystore problem."""


class KeystoreNotFoundError(KeystoreError):
    """A keystore directory or file does not exist."""


class KeystoreExistsError(KeystoreError):
    """A file that would be created already exists; nothing is overwritten."""


class KeyPermissionError(KeystoreError):
    """A file or directory mode breaks the file rule (docs/keystore.md §3).

    A private file (key, token record, passphrase file) or private directory
    that group or others may access, or a public file or other keystore
    directory that group or others may write. The message ends with the
    ``chmod`` that fixes it.
    """


class PassphraseError(KeystoreError):
    """A private key needs a passphrase that was not given, or the passphrase is wrong."""


class CorruptFileError(KeystoreError):
    """A keystore file cannot be parsed as what it should be."""


class ForeignFileError(KeystoreError):
    """A well-formed file that does not belong: another key family, another authority."""


class CertificateError(KeyringError):
    """A certificate or certificate request failed verification."""


class IssueRefusedError(KeyringError):
    """Issuing (or an enrollment token) was refused: it would impersonate or widen a node.

    The name already has a valid (unexpired, unrevoked) certificate and no
    replacement was asked for, the request's role is not the role the operator
    granted, or the request's signing key is already certified.
    """


class PolicyError(KeyringError):
    """A grants file or a signed policy document was refused."""


class RevocationError(KeyringError):
    """A certificate revocation list was refused."""


class RollbackError(KeyringError):
    """An update older than (or conflicting with) the current one was offered."""


class EnrollmentError(KeyringError):
    """An enrollment token is malformed, unknown, already used or expired."""


class KeyringValueError(ValueError, KeyringError):
    """The caller passed an invalid argument (bad name, role, validity, ...)."""


class KeyExprError(KeyringValueError):
    """A string is not a valid (canonical) Zenoh key expression."""
