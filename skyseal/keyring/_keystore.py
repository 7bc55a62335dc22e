"""The on-disk keystore (layout and rules in docs/keystore.md).

::

    <root>/                       0700
      authority/                  0700, only where the authority lives
        authority.crt             root certificate (PEM)
        authority.key             authority signing key (PKCS#8 PEM, 0600, passphrase unless
                                  created with unprotected=True)
        policy.bin                current signed policy
        crl.pem                   current revocation list
        issued/<name>-<serial>.crt  every certificate this authority issued
        tokens/<id>.json          enrollment token records (0600; no secrets)
        tokens/<id>.used          marker created (O_EXCL) when a token is consumed
        .lock                     flock held while bumping policy/CRL serials
        transition.pem            the authority rotation under way (docs/keystore.md, "Authority
                                  rotation"): forward, backward, new root, old root (PEM)
        retiring/                 0700, the old authority during a rotation
          authority.crt, authority.key   its root and key (the key is deleted on retirement)
      nodes/<name>/               0700, one per node identity kept here
        signing.key               node signing key (0600)
        encryption.key            node HPKE key (0600)
        request.csr               the node's certificate request
        node.crt                  the node's certificate, once issued
      peers/
        authority.crt             the pinned authority (on nodes without the authority)
        <name>-<serial>.crt       other nodes' certificates
        policy.bin, crl.pem       the fleet's policy and CRL, as last imported
        transition.pem            an authority rotation learned from the pinned authority
      mavlink/                    0700
        <name>.key                a MAVLink 2 signing key (0600; 64 hex digits and a newline)

Private files are created ``O_WRONLY|O_CREAT|O_EXCL`` with mode 0600 and refused
on load when group or others have any permission, or when they are symlinks.
Every read also checks each directory from the root down to the file
(:meth:`Keystore.check_dirs`): a real directory, not a symlink; ``authority/``,
``authority/tokens/``, ``nodes/<name>/`` and ``mavlink/`` with no group or other
bit (0700), the others (the root, ``nodes/``, ``peers/``, ``issued/``) not
writable by group or others. Public files are refused when they are symlinks or
writable by group or others. The rule and its messages are in
:mod:`skyseal.keyring._files`.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import os
import re
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Final

from cryptography.exceptions import UnsupportedAlgorithm
from cryptography.hazmat.primitives import serialization

from skyseal.crypto import DecryptionKey, Family, KeyFormatError, Random, SigningKey, VerifyKey
from skyseal.keyring._authority import (
    DEFAULT_CRL_INTERVAL,
    DEFAULT_NODE_VALIDITY,
    Authority,
    NodeIdentity,
    serial_reused,
)
from skyseal.keyring._certs import AuthorityCertificate, NodeCertificate, NodeRequest
from skyseal.keyring._common import resolve_now, validate_name, validate_role
from skyseal.keyring._enroll import (
    DEFAULT_TOKEN_TTL,
    EnrollmentToken,
    ProofCheck,
    TokenRecord,
    _check,
    new_token,
)
from skyseal.keyring._files import (
    PRIVATE_MODE,
    check_dir,
    ensure_dir,
    locked,
    read_private,
    read_public,
    replace_file,
    write_new,
)
from skyseal.keyring._policy import Grant, Policy, PolicyStore
from skyseal.keyring._revocation import (
    Revocation,
    RevocationList,
    RevocationReason,
)
from skyseal.keyring._rotation import (
    DEFAULT_TRANSITION_WINDOW,
    AnchoredPolicyStore,
    AnchoredRevocationStore,
    AuthorityTransition,
    TrustAnchors,
)
from skyseal.keyring._trust import FleetTrust, PolicyAuthorizer
from skyseal.keyring.errors import (
    CertificateError,
    CorruptFileError,
    EnrollmentError,
    ForeignFileError,
    IssueRefusedError,
    KeyringValueError,
    KeystoreError,
    KeystoreExistsError,
    KeystoreNotFoundError,
    PassphraseError,
    PolicyError,
    RevocationError,
)

__all__ = ["DiskTokenBook", "Keystore", "default_root"]

MAVLINK_KEY_LEN: Final = 32

_PEM_BLOCK: Final = re.compile(rb"-----BEGIN ([A-Z ]+)-----.+?-----END \1-----", re.DOTALL)


def default_root(environ: Mapping[str, str] | None = None) -> Path:
    """The keystore directory when none is given.

    ``$SKYSEAL_KEYSTORE`` if set and non-empty; else ``$XDG_DATA_HOME/skyseal``
    if ``XDG_DATA_HOME`` is an absolute path; else ``~/.local/share/skyseal``.
    Only called when a command runs, never at import time.
    """
    env = os.environ if environ is None else environ
    if env.get("SKYSEAL_KEYSTORE"):
        return Path(env["SKYSEAL_KEYSTORE"]).expanduser()
    xdg = env.get("XDG_DATA_HOME", "")
    if xdg and Path(xdg).is_absolute():
        return Path(xdg) / "skyseal"
    return Path.home() / ".local" / "share" / "skyseal"


# --- private keys ------------------------------------------------------------------


def _a(family: Family) -> str:
    return {Family.ED25519: "an ed25519", Family.P256: "a p256", Family.PQ: "a pq"}[family]


def _precheck_pem(path: Path, data: bytes, passphrase: bytes | None) -> list[object]:
    """Classify failures before the crypto classes see the data."""
    blocks = [m.group(0) for m in _PEM_BLOCK.finditer(data)]
    if not blocks:
        raise CorruptFileError(f"{path}: not a PEM private key (corrupt file?)")
    keys: list[object] = []
    for block in blocks:
        label = block.split(b"\n", 1)[0]
        if b"PRIVATE KEY" not in label:
            raise ForeignFileError(f"{path}: holds a {label.decode(errors='replace').strip('- ')}"
                                   ", not a private key")
        encrypted = b"ENCRYPTED" in label
        if encrypted and not passphrase:
            raise PassphraseError(f"{path} is passphrase-protected and no passphrase was given")
        try:
            key = serialization.load_pem_private_key(block, passphrase if encrypted else None)
        except (ValueError, TypeError):
            if encrypted:
                raise PassphraseError(f"{path}: wrong passphrase (or corrupt file)") from None
            raise CorruptFileError(f"{path}: corrupt private key") from None
        except UnsupportedAlgorithm:
            raise ForeignFileError(f"{path}: unsupported private key type") from None
        keys.append(key)
    return keys


def _load_signing(path: Path, data: bytes, passphrase: bytes | None,
                  expected: VerifyKey | None, owner: str) -> SigningKey:
    _precheck_pem(path, data, passphrase)
    try:
        key = SigningKey.from_pem(data, passphrase)
    except KeyFormatError:
        raise ForeignFileError(
            f"{path}: not a signing key (expected Ed25519, ECDSA P-256 or ML-DSA-65)"
        ) from None
    if expected is not None and key.public() != expected:
        if key.family is not expected.family:
            raise ForeignFileError(f"{path}: holds {_a(key.family)} key, but {owner} has "
                                   f"{_a(expected.family)} key")
        raise ForeignFileError(f"{path}: key does not belong to {owner}")
    return key


def _load_decryption(path: Path, data: bytes, passphrase: bytes | None, *,
                     expected_family: Family, expected_raw: bytes, owner: str) -> DecryptionKey:
    _precheck_pem(path, data, passphrase)
    try:
        key = DecryptionKey.from_pem(data, passphrase)
    except KeyFormatError:
        raise ForeignFileError(
            f"{path}: not an encryption key (expected X25519, P-256 or ML-KEM-768+X25519)"
        ) from None
    if key.family is not expected_family:
        raise ForeignFileError(f"{path}: holds {_a(key.family)} key, but {owner} has "
                               f"{_a(expected_family)} key")
    if key.public().raw != expected_raw:
        raise ForeignFileError(f"{path}: key does not belong to {owner}")
    return key


# --- public files -------------------------------------------------------------------


def _parse_authority(path: Path, data: bytes) -> AuthorityCertificate:
    try:
        return AuthorityCertificate.from_pem(data)
    except CertificateError as exc:
        raise CorruptFileError(f"{path}: {exc}") from None


def _parse_node_cert(path: Path, data: bytes) -> NodeCertificate:
    try:
        return NodeCertificate.from_pem(data)
    except CertificateError as exc:
        raise CorruptFileError(f"{path}: {exc}") from None


def _parse_request(path: Path, data: bytes) -> NodeRequest:
    try:
        return NodeRequest.from_pem(data)
    except CertificateError as exc:
        raise CorruptFileError(f"{path}: {exc}") from None


_PRIVATE_DIRS: Final = frozenset({("authority",), ("authority", "tokens"),
                                  ("authority", "retiring"), ("mavlink",)})


def _private_dir(parts: tuple[str, ...]) -> bool:
    """Whether the keystore directory at ``parts`` (relative to the root) holds private files."""
    return parts in _PRIVATE_DIRS or (len(parts) == 2 and parts[0] == "nodes")


def _cert_file_name(cert: NodeCertificate) -> str:
    return f"{cert.name}-{cert.serial_hex}.crt"


class DiskTokenBook:
    """Enrollment token records in ``authority/tokens`` (a :class:`TokenBook`).

    ``<id>.json`` (0600) holds the record; consuming creates ``<id>.used`` with
    O_EXCL, which is atomic across processes: only one consumer can succeed.
    ``directory`` is a private directory (0700, not a symlink), checked before
    every read; a :class:`Keystore`'s book checks every directory from the
    keystore root down.
    """

    __slots__ = ("_check", "directory")

    def __init__(self, directory: Path, *,
                 check_dirs: Callable[[Path], None] | None = None) -> None:
        """Records under ``directory``; ``check_dirs(file)`` checks the directories above a file.

        The default checks ``directory`` only (private: 0700, not a symlink).
        """
        self.directory = directory
        self._check: Callable[[Path], None] = check_dirs or (
            lambda path: check_dir(path.parent, private=True, what="token directory"))

    def _path(self, token_id: bytes, suffix: str) -> Path:
        if not isinstance(token_id, bytes) or len(token_id) != 16:
            raise EnrollmentError("unknown enrollment token")
        return self.directory / f"{token_id.hex()}{suffix}"

    def add(self, record: TokenRecord) -> None:
        """Store a new record (0600, never overwriting).

        Raises:
            KeystoreError: it cannot be written, or the id exists.
        """
        ensure_dir(self.directory, private=True)
        write_new(self._path(record.token_id, ".json"), record.to_json(), mode=PRIVATE_MODE)

    def get(self, token_id: bytes) -> TokenRecord | None:
        """The record with this id (``used`` from its marker), or ``None``.

        Raises:
            EnrollmentError: the record is corrupt.
        """
        path = self._path(token_id, ".json")
        try:
            self._check(path)
            data = read_private(path, what="token record")
        except KeystoreNotFoundError:
            return None
        record = TokenRecord.from_json(data)
        if record.token_id != token_id:
            raise EnrollmentError(f"{path}: token record does not match its file name")
        if os.path.lexists(self._path(token_id, ".used")):  # a symlinked marker counts too
            record = dataclasses.replace(record, used=True)
        return record

    def records(self) -> Iterator[TokenRecord]:
        """All records, oldest first."""
        if not os.path.lexists(self.directory):
            return iter(())
        self._check(self.directory / "x.json")
        out = []
        for path in self.directory.glob("*.json"):
            try:
                token_id = bytes.fromhex(path.stem)
            except ValueError:
                continue
            record = self.get(token_id)
            if record is not None:
                out.append(record)
        return iter(sorted(out, key=lambda r: (r.created_at, r.name, r.token_id)))

    def consume(self, token_id: bytes, proof_check: ProofCheck, *,
                now: dt.datetime | None = None) -> TokenRecord:
        """Verify-and-consume (see :meth:`MemoryTokenBook.consume`).

        Raises:
            EnrollmentError: unknown, used, expired, or the proof fails.
        """
        when = resolve_now(now)
        record = _check(self.get(token_id), proof_check, when)
        stamp = f"used {when.isoformat()}\n".encode()
        try:
            write_new(self._path(token_id, ".used"), stamp, mode=PRIVATE_MODE)
        except KeystoreExistsError:
            raise EnrollmentError(f"enrollment token {record.id_hex} was already used") from None
        return dataclasses.replace(record, used=True)


class Keystore:
    """A keystore directory: authority, node identities, peers (see the module docstring).

    Constructing one does no I/O; each method reads or writes what it needs, so
    the files are the state and several processes can share a keystore
    (serial bumps are serialised by a lock file).
    """

    __slots__ = ("root",)

    def __init__(self, root: str | os.PathLike[str]) -> None:
        """A keystore rooted at ``root`` (need not exist yet)."""
        self.root = Path(root).expanduser()

    # --- paths --------------------------------------------------------------------

    @property
    def authority_dir(self) -> Path:
        """``<root>/authority``."""
        return self.root / "authority"

    @property
    def nodes_dir(self) -> Path:
        """``<root>/nodes``."""
        return self.root / "nodes"

    @property
    def peers_dir(self) -> Path:
        """``<root>/peers``."""
        return self.root / "peers"

    def node_dir(self, name: str) -> Path:
        """``<root>/nodes/<name>``.

        Raises:
            KeyringValueError: not a valid node name.
        """
        return self.nodes_dir / validate_name(name)

    def _require_root(self) -> None:
        try:
            check_dir(self.root, what="keystore directory")
        except KeystoreNotFoundError:
            raise KeystoreNotFoundError(f"no keystore at {self.root}") from None

    def check_dirs(self, path: Path) -> None:
        """Check every directory from the root down to ``path``'s own (the file rule).

        Each is opened ``O_DIRECTORY|O_NOFOLLOW`` and refused if it is a symlink
        or not a directory; ``authority/``, ``authority/tokens/``,
        ``nodes/<name>/`` and ``mavlink/`` also if group or others have any bit
        (they hold private files: 0700), every other one if group or others may
        write it. With every directory above a file safe, nobody else can swap
        the file between this check and its (descriptor-checked) read.

        Raises:
            KeystoreNotFoundError: the keystore (or a directory on the way) is missing.
            KeyPermissionError: a directory's mode breaks the rule (the message has the fix).
            KeystoreError: a symlink or not a directory; ``path`` is not in the keystore.
        """
        try:
            parts = path.relative_to(self.root).parts[:-1]
        except ValueError:
            raise KeystoreError(f"{path} is not in the keystore {self.root}") from None
        self._require_root()
        d = self.root
        for i, part in enumerate(parts):
            d = d / part
            check_dir(d, private=_private_dir(parts[:i + 1]))

    def _public(self, path: Path, what: str) -> bytes:
        self.check_dirs(path)
        return read_public(path, what=what)

    def _private(self, path: Path, what: str = "private key") -> bytes:
        self.check_dirs(path)
        return read_private(path, what=what)

    def _present(self, path: Path) -> bool:
        """Whether ``path`` exists (a dangling symlink too), after checking the dirs above it."""
        try:
            self.check_dirs(path)
        except KeystoreNotFoundError:
            return False
        return os.path.lexists(path)

    def _read_authority(self, path: Path) -> AuthorityCertificate:
        return _parse_authority(path, self._public(path, "authority certificate"))

    def _read_node_cert(self, path: Path) -> NodeCertificate:
        return _parse_node_cert(path, self._public(path, "certificate"))

    def _read_request(self, path: Path) -> NodeRequest:
        return _parse_request(path, self._public(path, "certificate request"))

    # --- authority ----------------------------------------------------------------

    def has_authority(self) -> bool:
        """Whether this keystore holds a fleet authority."""
        return (self.authority_dir / "authority.crt").is_file()

    def create_authority(self, authority: Authority, *, passphrase: bytes | None = None,
                         unprotected: bool = False, now: dt.datetime | None = None) -> Path:
        """Store a new authority: key (0600), certificate and an empty CRL (number 1).

        The key is passphrase-protected: whoever reads an unprotected
        ``authority.key`` can issue certificates for the whole fleet. Writing it
        without a passphrase must be asked for with ``unprotected=True``.

        Args:
            authority: the authority, with its key.
            passphrase: encrypts the key (PKCS#8, see docs/keystore.md §3).
            unprotected: store the key without a passphrase instead (demos, tests).
            now: the time of the first (empty) CRL.

        Returns:
            The authority directory.

        Raises:
            KeyringValueError: no passphrase and not ``unprotected``, or both.
            KeystoreExistsError: an authority exists here already.
            KeystoreError: files cannot be written.
        """
        if not isinstance(unprotected, bool):
            raise KeyringValueError("unprotected must be a bool")
        if not passphrase and not unprotected:
            raise KeyringValueError("the authority key needs a passphrase (or unprotected=True "
                                    "to store it without one)")
        if passphrase and unprotected:
            raise KeyringValueError("give a passphrase or unprotected=True, not both")
        d = self.authority_dir
        for name in ("authority.key", "authority.crt"):
            if (d / name).exists():
                raise KeystoreExistsError(f"{d / name} already exists; refusing to overwrite it")
        ensure_dir(self.root)
        ensure_dir(d, private=True)
        write_new(d / "authority.key", authority.signing_key.to_pem(passphrase or None),
                  mode=PRIVATE_MODE)
        write_new(d / "authority.crt", authority.certificate.to_pem())
        crl = authority.revocation_list((), number=1, now=now)
        write_new(d / "crl.pem", crl.to_pem())
        ensure_dir(d / "issued")
        ensure_dir(d / "tokens", private=True)
        return d

    def authority_certificate(self) -> AuthorityCertificate:
        """This keystore's own authority certificate.

        Raises:
            KeystoreNotFoundError: no authority here.
            CorruptFileError: the certificate cannot be read.
        """
        self._require_root()
        path = self.authority_dir / "authority.crt"
        if not self._present(path):
            raise KeystoreNotFoundError(f"no fleet authority in {self.root} (no {path})")
        return self._read_authority(path)

    def load_authority(self, *, passphrase: bytes | None = None) -> Authority:
        """The authority with its private key.

        Raises:
            KeystoreNotFoundError: no authority here.
            KeyPermissionError: the key file is group/world accessible.
            PassphraseError: passphrase needed or wrong.
            CorruptFileError, ForeignFileError: the key is unreadable or not this
                certificate's key.
        """
        cert = self.authority_certificate()
        path = self.authority_dir / "authority.key"
        key = _load_signing(path, self._private(path), passphrase, cert.verify_key,
                            f"authority {cert.name!r}")
        return Authority(key, cert)

    def authority_key_protected(self) -> bool:
        """Whether ``authority/authority.key`` is passphrase-protected (encrypted PKCS#8).

        Raises:
            KeystoreNotFoundError: no authority key here.
            KeyPermissionError: the key file is group/world accessible.
        """
        data = self._private(self.authority_dir / "authority.key")
        return b"-----BEGIN ENCRYPTED PRIVATE KEY-----" in data

    def trusted_authority(self) -> AuthorityCertificate:
        """The authority this keystore trusts: its own, else the pinned ``peers/authority.crt``.

        Raises:
            KeystoreNotFoundError: neither exists.
            ForeignFileError: both exist and differ.
        """
        self._require_root()
        own = self.authority_dir / "authority.crt"
        pinned = self.peers_dir / "authority.crt"
        if self._present(own):
            cert = self._read_authority(own)
            if self._present(pinned) and self._read_authority(pinned) != cert:
                raise ForeignFileError(f"{pinned} is another authority than {own}")
            return cert
        if self._present(pinned):
            return self._read_authority(pinned)
        raise KeystoreNotFoundError(
            f"no authority certificate in {self.root}: create one (init-authority) or import "
            "the fleet's authority certificate"
        )

    def pin_authority(self, cert: AuthorityCertificate) -> Path:
        """Trust ``cert`` as the fleet authority (``peers/authority.crt``).

        Pinning the same certificate again is a no-op.

        Raises:
            ForeignFileError: another authority is already trusted here.
        """
        try:
            current = self.trusted_authority()
        except KeystoreNotFoundError:
            current = None
        if current is not None:
            if current != cert:
                raise ForeignFileError(
                    f"{self.root} already trusts authority {current.name!r} "
                    f"(pin {current.pin}); refusing {cert.name!r} (pin {cert.pin})"
                )
            return self.peers_dir / "authority.crt"
        ensure_dir(self.root)
        ensure_dir(self.peers_dir)
        return write_new(self.peers_dir / "authority.crt", cert.to_pem())

    # --- authority rotation (docs/keystore.md, "Authority rotation") ----------------

    def transition(self) -> AuthorityTransition | None:
        """The rotation kept here (``authority/`` or ``peers/transition.pem``), or ``None``.

        Raises:
            CorruptFileError: the file is not a valid transition.
        """
        self._require_root()
        path = self._fleet_file("transition.pem")
        if not self._present(path):
            return None
        try:
            return AuthorityTransition.from_pem(self._public(path, "authority transition"))
        except CertificateError as exc:
            raise CorruptFileError(f"{path}: {exc}") from None

    def anchors(self) -> TrustAnchors:
        """The authorities trusted here: the own or pinned one, and the rotation kept here.

        Raises:
            KeystoreNotFoundError: no trusted authority.
            ForeignFileError: the kept transition does not start or end at it.
        """
        pinned = self.trusted_authority()
        transition = self.transition()
        try:
            return TrustAnchors(pinned, transition=transition)
        except CertificateError as exc:
            raise ForeignFileError(f"{self._fleet_file('transition.pem')}: {exc}") from None

    def learn_transition(self, transition: AuthorityTransition) -> bool:
        """Keep a rotation learned from the key service (on a node: ``peers/transition.pem``).

        It must start or end at the authority trusted here (checked by
        :meth:`TrustAnchors.learn`). A second rotation moves the pin: the first
        one's successor becomes ``peers/authority.crt``.

        Returns:
            ``True`` if it was new.

        Raises:
            ForeignFileError: not a rotation to or from the authority trusted here.
            KeystoreError: this keystore holds the authority (it makes rotations), or
                files cannot be written.
        """
        if self.has_authority():
            raise KeystoreError(f"{self.root} holds the authority: rotate it with "
                                "rotate_authority, not learn_transition")
        anchors = self.anchors()
        held = anchors.transition
        try:
            if not anchors.learn(transition):
                return False
        except CertificateError as exc:
            raise ForeignFileError(str(exc)) from None
        ensure_dir(self.peers_dir)
        if held is not None and transition.old == held.new:
            replace_file(self.peers_dir / "authority.crt", held.new.to_pem())
        replace_file(self.peers_dir / "transition.pem", transition.to_pem())
        return True

    def rotate_authority(self, old: Authority, *, passphrase: bytes | None = None,
                         unprotected: bool = False,
                         window: dt.timedelta = DEFAULT_TRANSITION_WINDOW,
                         name: str | None = None,
                         now: dt.datetime | None = None) -> tuple[Authority, AuthorityTransition]:
        """Replace this keystore's authority by a cross-signed successor.

        Under ``authority/.lock``: the old key and root move to
        ``authority/retiring/``; the successor's key (passphrase-protected as for
        :meth:`create_authority`) and root become ``authority.key`` and
        ``authority.crt``; ``transition.pem`` is written; the current CRL and
        policy are signed again by the successor under the next number, so the
        old authority signs nothing current. Certificates under ``issued/`` stay
        (the old authority's are accepted until the window closes).

        Returns:
            The successor (with its key) and the transition.

        Raises:
            KeystoreExistsError: a rotation is under way already (retire it first).
            KeyringValueError: ``old`` is not this keystore's authority, bad passphrase
                arguments, name or window.
            KeystoreError: files cannot be written.
        """
        if not passphrase and not unprotected:
            raise KeyringValueError("the new authority key needs a passphrase (or "
                                    "unprotected=True to store it without one)")
        if passphrase and unprotected:
            raise KeyringValueError("give a passphrase or unprotected=True, not both")
        if old.certificate != self.authority_certificate():
            raise KeyringValueError("rotate_authority needs this keystore's own authority")
        when = resolve_now(now)
        d = self.authority_dir
        retiring = d / "retiring"
        with locked(d / ".lock"):
            if self._present(d / "transition.pem") or self._present(retiring / "authority.crt"):
                raise KeystoreExistsError(
                    f"{d} has an authority rotation under way already; retire the old "
                    "authority first (retire_authority)")
            crl, policy = self.revocations(), self.policy()
            new, transition = old.rotate(name=name, window=window, now=when)
            key_pem = self._private(d / "authority.key")
            ensure_dir(retiring, private=True)
            write_new(retiring / "authority.key", key_pem, mode=PRIVATE_MODE)
            write_new(retiring / "authority.crt", old.certificate.to_pem())
            write_new(d / "transition.pem", transition.to_pem())
            replace_file(d / "authority.key", new.signing_key.to_pem(passphrase or None),
                         mode=PRIVATE_MODE)
            replace_file(d / "authority.crt", new.certificate.to_pem())
            replace_file(d / "crl.pem", new.revocation_list(
                () if crl is None else crl.entries,
                number=1 if crl is None else crl.number + 1, now=when).to_pem())
            if policy is not None:
                replace_file(d / "policy.bin", new.sign_policy(
                    policy.grants, serial=policy.serial + 1, now=when).to_bytes())
        return new, transition

    def retire_authority(self, current: Authority, *, compromised: bool = False,
                         now: dt.datetime | None = None) -> RevocationList | None:
        """End the rotation: destroy the old authority's key, stop accepting it.

        When the window is still open (or ``compromised``), the successor's next
        CRL lists the backward cross-certificate (reason ``superseded``, or
        ``key-compromise``): every node that has it stops accepting the old
        authority at once. ``transition.pem`` and ``retiring/authority.crt``
        stay, so that a node that was offline still learns the successor.

        Returns:
            The new CRL, or ``None`` when the window had closed already.

        Raises:
            KeystoreNotFoundError: no rotation under way.
            KeyringValueError: ``current`` is not this keystore's authority.
            KeystoreError: files cannot be written.
        """
        transition = self.transition()
        if transition is None:
            raise KeystoreNotFoundError(f"no authority rotation in {self.authority_dir}")
        if current.certificate != self.authority_certificate() or \
                current.certificate != transition.new:
            raise KeyringValueError("retire_authority needs this keystore's (new) authority")
        when = resolve_now(now)
        crl = None
        if compromised or when <= transition.retire_at:
            reason = (RevocationReason.KEY_COMPROMISE if compromised
                      else RevocationReason.SUPERSEDED)
            with locked(self.authority_dir / ".lock"):
                crl = self._revoke_locked(current, [transition.backward_serial], reason=reason,
                                          now=when, next_update=DEFAULT_CRL_INTERVAL)
        key = self.authority_dir / "retiring" / "authority.key"
        if self._present(key):
            try:
                size = key.stat().st_size
                with key.open("r+b") as f:  # overwrite before unlinking (best effort: the
                    f.write(b"\0" * size)   # file system may keep old blocks elsewhere)
                    f.flush()
                    os.fsync(f.fileno())
                key.unlink()
            except OSError as exc:
                raise KeystoreError(f"cannot delete {key}: {exc.strerror}") from None
        return crl

    def _verify(self, authority: AuthorityCertificate | TrustAnchors, cert: NodeCertificate,
                path: Path) -> None:
        try:
            if isinstance(authority, TrustAnchors):
                authority.verify(cert, check_retired=False)
            else:
                authority.verify(cert, check_time=False)
        except CertificateError as exc:
            raise ForeignFileError(f"{path}: {exc}") from None

    def issued_path(self, cert: NodeCertificate) -> Path:
        """Where :meth:`save_issued` records ``cert`` (under ``authority/issued``)."""
        return self.authority_dir / "issued" / _cert_file_name(cert)

    def save_issued(self, cert: NodeCertificate) -> Path:
        """Record an issued certificate under ``authority/issued``.

        Raises:
            ForeignFileError: not issued by this keystore's authority.
            KeystoreExistsError: a certificate with its serial is recorded already
                (the same one, or another: a serial names one certificate).
        """
        authority = self.authority_certificate()
        path = self.issued_path(cert)
        self._verify(authority, cert, path)
        if any(c.serial == cert.serial for c in self.issued()):
            raise KeystoreExistsError(str(serial_reused(cert.serial, authority.name)))
        ensure_dir(path.parent)
        return write_new(path, cert.to_pem())

    def issue(self, authority: Authority, request: NodeRequest, *, role: str,
              replace: bool = False, validity: dt.timedelta = DEFAULT_NODE_VALIDITY,
              now: dt.datetime | None = None,
              serial: int | None = None) -> tuple[NodeCertificate, Path]:
        """Issue a certificate for ``request`` and record it, refusing impersonation.

        A request says which name and role it wants; only the operator grants
        them. Refused (:class:`IssueRefusedError`, nothing written) when:

        - the request's role is not ``role``, the role the operator grants;
        - its signing key is already in a valid certificate of another name;
        - its signing key is in a certificate this authority revoked for any reason
          but ``superseded`` (revoked keys are never certified again, even with
          ``replace``; a ``superseded`` certificate was replaced, not distrusted);
        - its name already has a valid (unexpired, unrevoked) certificate,
          unless ``replace``: then those certificates are revoked (reason
          ``superseded``, next CRL number) in the same locked step, before the
          new one is recorded. The same request offered twice is therefore
          never two valid certificates;
        - ``serial`` is given and a certificate with it is recorded under
          ``authority/issued`` already (live, expired or revoked: revoking a
          serial revokes every certificate that carries it).

        Args:
            authority: the authority, with its key.
            request: the node's certificate request.
            role: the role the operator grants; must equal the request's.
            replace: revoke the name's valid certificates and issue anew.
            validity: how long the certificate is valid.
            now: the issue time (default: now).
            serial: the serial (default: 159 fresh random bits, never one recorded here).

        Returns:
            The certificate and the file it was recorded in.

        Raises:
            IssueRefusedError: see above.
            CertificateError: the request is invalid.
            KeyringValueError: ``role`` is not a valid role.
            KeystoreError: it cannot be recorded.
        """
        granted = validate_role(role)
        self.authority_certificate()
        when = resolve_now(now)
        if request.role != granted:
            raise IssueRefusedError(
                f"the request for {request.name!r} asks for role {request.role!r}, but the role "
                f"granted is {granted!r}; refusing to issue a role that was not granted"
            )
        with locked(self.authority_dir / ".lock"):
            issued = self.issued()
            crl = self.revocations()
            live = [c for c in issued if when <= c.not_after
                    and (crl is None or not crl.is_revoked(c.serial))]
            if serial is not None and any(c.serial == serial for c in issued):
                raise serial_reused(serial, authority.name)
            for c in live:
                if c.verify_key == request.verify_key and c.name != request.name:
                    raise IssueRefusedError(
                        f"the signing key of this request for {request.name!r} is already "
                        f"certified as {c.name!r} (serial {c.serial_hex}); refusing to issue it "
                        "under a second name"
                    )
            revoked = {e.serial: e.reason for e in (crl.entries if crl else ())}
            for c in issued:
                reason = revoked.get(c.serial)
                if reason not in (None, RevocationReason.SUPERSEDED) and \
                        c.verify_key == request.verify_key:
                    assert reason is not None
                    raise IssueRefusedError(
                        f"the keys of this request for {request.name!r} were revoked (serial "
                        f"{c.serial_hex}, {reason.value}); refusing to certify them again: "
                        "make new keys on the node and issue their request"
                    )
            current = [c for c in live if c.name == request.name]
            if current and not replace:
                c = current[-1]
                raise IssueRefusedError(
                    f"{request.name!r} already has a valid certificate (serial {c.serial_hex}, "
                    f"role {c.role}, expires {c.not_after:%Y-%m-%d}); refusing to issue a second "
                    "one (--replace revokes it as superseded and issues the new one)"
                )
            cert = authority.issue(request, validity=validity, now=when, serial=serial)
            while any(c.serial == cert.serial for c in issued):  # pragma: no cover - 2**-159
                cert = authority.issue(request, validity=validity, now=when)
            if current:
                self._revoke_locked(authority, [c.serial for c in current],
                                    reason=RevocationReason.SUPERSEDED, now=when,
                                    next_update=DEFAULT_CRL_INTERVAL)
            return cert, self.save_issued(cert)

    def live_certificates(self, name: str | None = None, *,
                          now: dt.datetime | None = None) -> list[NodeCertificate]:
        """Issued certificates (of ``name``, or all) not revoked and not expired at ``now``.

        A certificate whose validity has not begun yet counts as live too.

        Raises:
            CorruptFileError: a file cannot be read.
        """
        when = resolve_now(now)
        crl = self.revocations()
        return [c for c in self.issued()
                if (name is None or c.name == name) and when <= c.not_after
                and (crl is None or not crl.is_revoked(c.serial))]

    def issued(self) -> list[NodeCertificate]:
        """Every certificate this authority issued, by name then issue time.

        Raises:
            CorruptFileError: a file cannot be read.
        """
        d = self.authority_dir / "issued"
        if not self._present(d):
            return []
        self.check_dirs(d / "x.crt")
        certs = [self._read_node_cert(p) for p in sorted(d.glob("*.crt"))]
        return sorted(certs, key=lambda c: (c.name, c.not_before, c.serial))

    # --- policy and revocation ---------------------------------------------------

    def _fleet_file(self, name: str) -> Path:
        return (self.authority_dir if self.has_authority() else self.peers_dir) / name

    def policy(self) -> Policy | None:
        """The current policy (the authority's, else the imported one), or ``None``.

        Raises:
            CorruptFileError: the file is not a valid policy of the trusted authority.
        """
        path = self._fleet_file("policy.bin")
        if not self._present(path):
            return None
        anchors = self.anchors()
        try:
            return anchors.load_policy(self._public(path, "policy"), offered=False)
        except PolicyError as exc:
            raise CorruptFileError(f"{path}: {exc}") from None

    def revocations(self) -> RevocationList | None:
        """The current revocation list (the authority's, else the imported one), or ``None``.

        Raises:
            CorruptFileError: the file is not a valid CRL of the trusted authority.
        """
        path = self._fleet_file("crl.pem")
        if not self._present(path):
            return None
        anchors = self.anchors()
        try:
            return anchors.load_crl(self._public(path, "revocation list"), offered=False)
        except RevocationError as exc:
            raise CorruptFileError(f"{path}: {exc}") from None

    def publish_policy(self, authority: Authority, grants: Iterable[Grant], *,
                       now: dt.datetime | None = None, replace_damaged: bool = False) -> Policy:
        """Sign ``grants`` with the next serial and make it the current policy.

        With ``replace_damaged``, a current ``policy.bin`` that cannot be read as
        this authority's policy (:class:`CorruptFileError`, e.g. truncated) is
        replaced: its serial cannot be trusted, so the new serial is one above the
        larger of the serial in the damaged file's header (when its first 16 bytes
        are still a policy header) and the current Unix time in seconds (above any
        serial a counter reaches), so that nodes holding the lost policy still take
        the new one as newer.

        Raises:
            CorruptFileError: the current policy is damaged and not ``replace_damaged``.
            KeystoreError: files cannot be read or written.
        """
        self.authority_certificate()
        when = resolve_now(now)
        with locked(self.authority_dir / ".lock"):
            try:
                current = self.policy()
            except CorruptFileError:
                if not replace_damaged:
                    raise
                serial = self._damaged_policy_serial(when) + 1
            else:
                serial = 1 if current is None else current.serial + 1
            policy = authority.sign_policy(grants, serial=serial, now=when)
            replace_file(self.authority_dir / "policy.bin", policy.to_bytes())
        return policy

    def _damaged_policy_serial(self, now: dt.datetime) -> int:
        """The highest serial a damaged ``authority/policy.bin`` may have had (see above)."""
        path = self.authority_dir / "policy.bin"
        try:
            head = self._public(path, "policy")[:16]
        except KeystoreError:
            head = b""
        floor = int(now.timestamp())
        if len(head) == 16 and head[:4] == b"SKSP":
            serial = int.from_bytes(head[8:16], "big")
            if serial < 2**64 - 1:
                return max(serial, floor)
        return floor

    def unknown_grant_targets(self, grants: Iterable[Grant]) -> list[str]:
        """Grant selectors (``role=R``, ``name=N``) that match nothing this keystore knows of.

        A role (a name) is *known* when it is the role (the name) of a certificate
        recorded under ``authority/issued/`` (in any state: valid, expired or
        revoked), of a peer certificate under ``peers/``, of a node request kept
        under ``nodes/``, or of an enrollment token record (used or not). A grant
        for anything else grants nothing to any node the fleet has, e.g. a typo.

        Raises:
            CorruptFileError: a file cannot be read.
        """
        certs = [*self.issued(), *self.peer_certificates()]
        members = [(c.name, c.role) for c in certs]
        members += [(r.name, r.role) for r in map(self.node_request, self.node_names())]
        if self.has_authority():
            members += [(r.name, r.role) for r in self.tokens().records()]
        names = {n for n, _ in members}
        roles = {r for _, r in members}
        return [g.selector for g in grants
                if (g.role is not None and g.role not in roles)
                or (g.name is not None and g.name not in names)]

    def revoke(self, authority: Authority, serials: Iterable[int], *,
               reason: RevocationReason = RevocationReason.UNSPECIFIED,
               now: dt.datetime | None = None,
               next_update: dt.timedelta = DEFAULT_CRL_INTERVAL) -> RevocationList:
        """Add ``serials`` to the revocation list under the next CRL number.

        Serials already revoked keep their original entry.

        Raises:
            KeystoreError: files cannot be read or written.
        """
        self.authority_certificate()
        when = resolve_now(now)
        with locked(self.authority_dir / ".lock"):
            return self._revoke_locked(authority, serials, reason=reason, now=when,
                                       next_update=next_update)

    def _revoke_locked(self, authority: Authority, serials: Iterable[int], *,
                       reason: RevocationReason, now: dt.datetime,
                       next_update: dt.timedelta) -> RevocationList:
        """:meth:`revoke`, with ``authority/.lock`` already held by the caller."""
        current = self.revocations()
        entries = {e.serial: e for e in (current.entries if current else ())}
        for serial in serials:
            entries.setdefault(serial, Revocation(serial=serial, revoked_at=now, reason=reason))
        number = 1 if current is None else current.number + 1
        crl = authority.revocation_list(entries.values(), number=number, now=now,
                                        next_update=next_update)
        replace_file(self.authority_dir / "crl.pem", crl.to_pem())
        return crl

    def import_policy(self, policy: Policy) -> bool:
        """Store a fleet policy received from the authority (on a node).

        Returns:
            ``True`` if it became current, ``False`` if it already was.

        Raises:
            RollbackError: older than (or conflicting with) the stored one.
            PolicyError: not from the trusted authority.
        """
        store = AnchoredPolicyStore(self.anchors(), self.policy())
        if not store.update(policy):
            return False
        ensure_dir(self.peers_dir)
        replace_file(self.peers_dir / "policy.bin", policy.to_bytes())
        return True

    def import_revocations(self, crl: RevocationList) -> bool:
        """Store a revocation list received from the authority (on a node).

        Returns:
            ``True`` if it became current, ``False`` if it already was.

        Raises:
            RollbackError: older than (or conflicting with) the stored one.
            RevocationError: not from the trusted authority.
        """
        store = AnchoredRevocationStore(self.anchors(), self.revocations())
        if not store.update(crl):
            return False
        ensure_dir(self.peers_dir)
        replace_file(self.peers_dir / "crl.pem", crl.to_pem())
        return True

    # --- enrollment tokens -------------------------------------------------------

    def tokens(self) -> DiskTokenBook:
        """The authority's token records."""
        return DiskTokenBook(self.authority_dir / "tokens", check_dirs=self.check_dirs)

    def new_token(self, *, name: str, role: str, ttl: dt.timedelta = DEFAULT_TOKEN_TTL,
                  now: dt.datetime | None = None, replace: bool = False,
                  authority: Authority | None = None) -> tuple[EnrollmentToken, TokenRecord]:
        """Make and record a one-time enrollment token; returns token and record.

        The token binds ``name`` and ``role``: the key service issues exactly
        those. A name that already has a valid certificate is refused, so that
        a token cannot mint a second identity for a live node, unless
        ``replace``: then that name's valid certificates are revoked now
        (reason ``superseded``, signed with ``authority``) and the token is
        made; the node is out until it enrolls with it.

        Raises:
            KeystoreNotFoundError: no authority here.
            IssueRefusedError: ``name`` has a valid certificate and no ``replace``.
            KeyringValueError: bad name, role or ttl; ``replace`` without this
                keystore's ``authority``.
        """
        cert = self.authority_certificate()
        if replace and (authority is None or authority.certificate != cert):
            raise KeyringValueError("replace=True needs this keystore's authority (with its key)")
        token, record = new_token(name=name, role=role, authority=cert, ttl=ttl, now=now)
        when = resolve_now(now)
        with locked(self.authority_dir / ".lock"):
            current = self.live_certificates(name, now=when)
            if current and not replace:
                c = current[-1]
                raise IssueRefusedError(
                    f"{name!r} already has a valid certificate (serial {c.serial_hex}, role "
                    f"{c.role}, expires {c.not_after:%Y-%m-%d}); refusing a token that would "
                    "enroll a second one (--replace revokes it as superseded first)"
                )
            if current:
                assert authority is not None
                self._revoke_locked(authority, [c.serial for c in current],
                                    reason=RevocationReason.SUPERSEDED, now=when,
                                    next_update=DEFAULT_CRL_INTERVAL)
            self.tokens().add(record)
        return token, record

    # --- node identities ---------------------------------------------------------

    def node_names(self) -> list[str]:
        """Names of the node identities kept here."""
        if not self._present(self.nodes_dir):
            return []
        self.check_dirs(self.nodes_dir / "x")
        return sorted(p.name for p in self.nodes_dir.iterdir()
                      if os.path.lexists(p / "signing.key"))

    def create_node(self, identity: NodeIdentity, *, passphrase: bytes | None = None) -> Path:
        """Store a node identity: keys (0600), request, and certificate if it has one.

        Returns:
            The node directory.

        Raises:
            KeystoreExistsError: a node of that name exists here already.
        """
        d = self.node_dir(identity.name)
        for name in ("signing.key", "encryption.key"):
            if (d / name).exists():
                raise KeystoreExistsError(
                    f"node {identity.name!r} already exists in {d}; refusing to overwrite it"
                )
        ensure_dir(self.root)
        ensure_dir(self.nodes_dir)
        ensure_dir(d, private=True)
        write_new(d / "signing.key", identity.signing_key.to_pem(passphrase or None),
                  mode=PRIVATE_MODE)
        write_new(d / "encryption.key", identity.decryption_key.to_pem(passphrase or None),
                  mode=PRIVATE_MODE)
        replace_file(d / "request.csr", identity.request().to_pem())
        if identity.certificate is not None:
            replace_file(d / "node.crt", identity.certificate.to_pem())
        return d

    def _no_node(self, name: str) -> KeystoreNotFoundError:
        """The error for a node that is not here, naming a keystore directory that is missing."""
        if not os.path.lexists(self.root):
            return KeystoreNotFoundError(f"no keystore at {self.root}: the directory does not "
                                         "exist (check --keystore / $SKYSEAL_KEYSTORE)")
        names = self.node_names()
        held = f"it holds {', '.join(names)}" if names else "it holds no node"
        return KeystoreNotFoundError(f"no node {name!r} in {self.root} ({held})")

    def node_request(self, name: str) -> NodeRequest:
        """The stored request of node ``name``.

        Raises:
            KeystoreNotFoundError: no such node here.
        """
        d = self.node_dir(name)
        if not self._present(d):
            raise self._no_node(name)
        return self._read_request(d / "request.csr")

    def node_certificate(self, name: str) -> NodeCertificate | None:
        """The installed certificate of node ``name``, or ``None`` before it is issued.

        Raises:
            KeystoreNotFoundError: no such node here.
        """
        d = self.node_dir(name)
        if not self._present(d):
            raise self._no_node(name)
        path = d / "node.crt"
        return self._read_node_cert(path) if self._present(path) else None

    def load_node(self, name: str, *, passphrase: bytes | None = None) -> NodeIdentity:
        """A node identity with its private keys (and certificate once installed).

        Raises:
            KeystoreNotFoundError: no such node here.
            KeyPermissionError: a key file is group/world accessible.
            PassphraseError: passphrase needed or wrong.
            CorruptFileError, ForeignFileError: unreadable files, keys of another
                family or node, a certificate from another authority.
        """
        request = self.node_request(name)
        cert = self.node_certificate(name)
        d = self.node_dir(name)
        owner = f"node {name!r}"
        ref_key = cert.verify_key if cert is not None else request.verify_key
        ref_enc = cert.encryption_key if cert is not None else request.encryption_key
        if request.name != name or (cert is not None and cert.name != name):
            raise ForeignFileError(f"{d}: request or certificate is for another node")
        signing = _load_signing(d / "signing.key", self._private(d / "signing.key"), passphrase,
                                ref_key, owner)
        decryption = _load_decryption(d / "encryption.key", self._private(d / "encryption.key"),
                                      passphrase, expected_family=ref_enc.family,
                                      expected_raw=ref_enc.raw, owner=owner)
        if cert is not None:
            try:
                authority = self.trusted_authority()
            except KeystoreNotFoundError:
                authority = None
            if authority is not None:
                self._verify(self.anchors(), cert, d / "node.crt")
        role = cert.role if cert is not None else request.role
        try:
            return NodeIdentity(name=name, role=role, signing_key=signing,
                                decryption_key=decryption, certificate=cert)
        except (CertificateError, KeyringValueError) as exc:
            raise ForeignFileError(f"{d}: {exc}") from None

    def discard_node(self, name: str) -> Path:
        """Delete a node identity that never got a certificate (e.g. a failed enrollment's).

        Removes ``signing.key``, ``encryption.key`` and ``request.csr`` and then the
        (now empty) node directory. Keys that were never certified sign nothing
        anyone accepts, so nothing is overwritten first.

        Returns:
            The directory that was removed.

        Raises:
            KeystoreNotFoundError: no such node here.
            KeystoreExistsError: the node has a certificate (``node.crt``): it is enrolled.
            KeystoreError: the directory holds other files, or cannot be deleted.
        """
        d = self.node_dir(name)
        if not self._present(d / "signing.key"):
            raise self._no_node(name)
        if self._present(d / "node.crt"):
            raise KeystoreExistsError(f"node {name!r} in {d} has a certificate; refusing to "
                                      "delete an enrolled node's keys")
        known = {"signing.key", "encryption.key", "request.csr"}
        others = sorted(p.name for p in d.iterdir() if p.name not in known)
        if others:
            raise KeystoreError(f"{d} holds other files ({', '.join(others)}); not deleting it")
        try:
            for file in known:
                (d / file).unlink(missing_ok=True)
            d.rmdir()
        except OSError as exc:
            raise KeystoreError(f"cannot delete {d}: {exc.strerror}") from None
        return d

    def install_certificate(self, cert: NodeCertificate) -> Path:
        """Install an issued certificate for a node kept here (``nodes/<name>/node.crt``).

        The certificate must be from the trusted authority and for the node's keys.

        Raises:
            KeystoreNotFoundError: no such node here, or no trusted authority.
            ForeignFileError: another authority's, or for other keys.
        """
        request = self.node_request(cert.name)
        path = self.node_dir(cert.name) / "node.crt"
        self._verify(self.anchors(), cert, path)
        if cert.verify_key != request.verify_key or cert.encryption_key != request.encryption_key:
            raise ForeignFileError(
                f"certificate of {cert.name!r} (serial {cert.serial_hex}) is for other keys "
                f"than the node in {path.parent}"
            )
        return replace_file(path, cert.to_pem())

    # --- MAVLink 2 signing keys --------------------------------------------------

    @property
    def mavlink_dir(self) -> Path:
        """``<root>/mavlink``."""
        return self.root / "mavlink"

    def mavlink_key_path(self, name: str) -> Path:
        """``<root>/mavlink/<name>.key``.

        Raises:
            KeyringValueError: not a valid name.
        """
        return self.mavlink_dir / f"{validate_name(name)}.key"

    def create_mavlink_key(self, name: str, *, rng: Random | None = None) -> Path:
        """Make a MAVLink 2 signing key: 32 random bytes, stored as 64 hex digits (0600).

        The format is the one ``skyseal sim --mavlink-key-file`` and a gateway
        route's ``signing_key_file`` read. The key is never printed.

        Args:
            name: what the key is for, e.g. the vehicle's node name.
            rng: deterministic randomness, for tests only (default ``os.urandom``).

        Returns:
            The key file.

        Raises:
            KeyringValueError: bad name, or ``rng`` gave an all-zero key.
            KeystoreExistsError: a key of that name exists already (never overwritten).
            KeystoreError: it cannot be written.
        """
        path = self.mavlink_key_path(name)
        key = (rng or os.urandom)(MAVLINK_KEY_LEN)
        if len(key) != MAVLINK_KEY_LEN or not any(key):
            # MAVLink reads an all-zero key as "signing off".
            raise KeyringValueError("a MAVLink signing key is 32 bytes, not all zero")
        ensure_dir(self.root)
        ensure_dir(self.mavlink_dir, private=True)
        return write_new(path, key.hex().encode("ascii") + b"\n", mode=PRIVATE_MODE)

    def copy_mavlink_key(self, name: str, dest: str | os.PathLike[str]) -> Path:
        """Copy a MAVLink key kept here to ``dest`` (0600, O_EXCL) to hand it to the vehicle.

        Raises:
            KeystoreNotFoundError: no such key here.
            KeyPermissionError: the stored key is group/world accessible.
            KeystoreExistsError: ``dest`` exists (never overwritten).
            KeystoreError: it cannot be read or written.
        """
        data = self._private(self.mavlink_key_path(name), "MAVLink signing key")
        return write_new(Path(dest).expanduser(), data, mode=PRIVATE_MODE)

    # --- peers ---------------------------------------------------------------------

    def add_peer(self, cert: NodeCertificate) -> Path:
        """Keep another node's certificate under ``peers/`` (verified first).

        Raises:
            ForeignFileError: not from the trusted authority.
        """
        path = self.peers_dir / _cert_file_name(cert)
        self._verify(self.anchors(), cert, path)
        if self._present(path) and self._read_node_cert(path) == cert:
            return path
        ensure_dir(self.peers_dir)
        return write_new(path, cert.to_pem())

    def peer_certificates(self) -> list[NodeCertificate]:
        """Certificates under ``peers/`` (other than the authority's)."""
        if not self._present(self.peers_dir):
            return []
        self.check_dirs(self.peers_dir / "x.crt")
        return [self._read_node_cert(p) for p in sorted(self.peers_dir.glob("*.crt"))
                if p.name != "authority.crt"]

    def certificate_files(self) -> list[tuple[Path, NodeCertificate]]:
        """Every node certificate in the keystore with its file: issued, nodes, peers."""
        paths: list[Path] = []
        for d in (self.authority_dir / "issued", self.nodes_dir, self.peers_dir):
            if self._present(d):
                self.check_dirs(d / "x")  # before listing it
        issued = self.authority_dir / "issued"
        if issued.is_dir():
            paths += sorted(issued.glob("*.crt"))
        if self.nodes_dir.is_dir():
            # a symlinked node directory is listed, then refused when its file is read
            paths += sorted(p for p in self.nodes_dir.glob("*/node.crt"))
        if self.peers_dir.is_dir():
            paths += sorted(p for p in self.peers_dir.glob("*.crt") if p.name != "authority.crt")
        return [(p, self._read_node_cert(p)) for p in paths]

    # --- receiver hooks ----------------------------------------------------------

    def trust(self, *, now: dt.datetime | None = None) -> FleetTrust:
        """A trust store over every certificate here and the current CRL.

        During an authority rotation, certificates of the old authority are left
        out once it is retired at ``now`` (default: now).

        Raises:
            KeystoreNotFoundError: no trusted authority.
            ForeignFileError: a certificate here is not from the trusted authority.
        """
        anchors = self.anchors()
        trust = FleetTrust(anchors.pinned, transition=anchors.transition,
                           revocations=self.revocations())
        seen: set[str] = set()
        for path, cert in self.certificate_files():
            if cert.fingerprint in seen:
                continue
            seen.add(cert.fingerprint)
            self._verify(trust.anchors, cert, path)
            try:
                trust.add(cert, now=now)
            except CertificateError:
                continue  # of an old authority now retired: not a peer any more
        return trust

    def policies(self) -> PolicyStore:
        """A policy store holding the current policy (it follows an authority rotation)."""
        return AnchoredPolicyStore(self.anchors(), self.policy())

    def authorizer(self) -> PolicyAuthorizer:
        """An authorizer over :meth:`policies`."""
        return PolicyAuthorizer(self.policies())

    def __repr__(self) -> str:
        return f"Keystore({str(self.root)!r})"
