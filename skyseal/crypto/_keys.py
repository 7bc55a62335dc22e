"""Key objects for the three suite families.

Private and public halves are separate classes (``SigningKey.generate()``,
``key.public()``). Signing keys sign; encryption keys wrap 32-byte content
keys with HPKE (RFC 9180) and decryption keys unwrap them. All third-party
exceptions are translated here: a bad key encoding raises
:class:`KeyFormatError`, a failed signature returns ``False``, a failed unwrap
returns ``None``.

Ed25519 signing and verification run on libsodium (PyNaCl) rather than on
OpenSSL through ``cryptography``: on the project's reference machine libsodium
verifies about 1.7x faster, which is what brings the default suite's receiver
cost under the target (see docs/performance.md and ``skyseal bench crypto``).
The keys are the same RFC 8032 keys either way; ``cryptography`` still parses,
serialises and certifies them.
"""

from __future__ import annotations

import hashlib
import os
import re
from collections.abc import Callable
from typing import Final

import nacl.bindings
import nacl.exceptions
from cryptography.exceptions import InvalidSignature, InvalidTag, UnsupportedAlgorithm
from cryptography.hazmat.primitives import hashes, hpke, serialization
from cryptography.hazmat.primitives.asymmetric import ec, ed25519, mldsa, mlkem, x25519
from cryptography.hazmat.primitives.asymmetric.utils import (
    decode_dss_signature,
    encode_dss_signature,
)

from skyseal.crypto._suites import Family
from skyseal.crypto.errors import KeyFormatError

__all__ = [
    "DecryptionKey",
    "EncryptionKey",
    "Random",
    "SigningKey",
    "VerifyKey",
    "recipient_id",
    "sender_id",
]

Random = Callable[[int], bytes]
"""Injected randomness: ``rng(n)`` returns ``n`` random bytes (default ``os.urandom``)."""

_SENDER_LABEL: Final = b"skyseal/v1/sender-id\x00"
_RCPT_LABEL: Final = b"skyseal/v1/recipient-id\x00"
_P256_ORDER: Final = 0xFFFFFFFF00000000FFFFFFFFFFFFFFFFBCE6FAADA7179E84F3B9CAC2FC632551
_P256_HALF: Final = _P256_ORDER // 2  # low-S: 1 <= s <= n // 2 (envelope-v1 §3)
_PEM_BLOCK = re.compile(rb"-----BEGIN [A-Z ]+-----.+?-----END [A-Z ]+-----\s*", re.DOTALL)

_HPKE: Final = {
    Family.ED25519: hpke.Suite(hpke.KEM.X25519, hpke.KDF.HKDF_SHA256, hpke.AEAD.AES_256_GCM),
    Family.P256: hpke.Suite(hpke.KEM.P256, hpke.KDF.HKDF_SHA256, hpke.AEAD.AES_256_GCM),
    Family.PQ: hpke.Suite(hpke.KEM.MLKEM768_X25519, hpke.KDF.HKDF_SHA256, hpke.AEAD.AES_256_GCM),
}

_SignPriv = ed25519.Ed25519PrivateKey | ec.EllipticCurvePrivateKey | mldsa.MLDSA65PrivateKey
_SignPub = ed25519.Ed25519PublicKey | ec.EllipticCurvePublicKey | mldsa.MLDSA65PublicKey
_HpkePriv = x25519.X25519PrivateKey | ec.EllipticCurvePrivateKey | hpke.MLKEM768X25519PrivateKey
_HpkePub = x25519.X25519PublicKey | ec.EllipticCurvePublicKey | hpke.MLKEM768X25519PublicKey


def sender_id(spki_der: bytes) -> bytes:
    """The 16-byte sender id of a signing public key (spec §4.1)."""
    return hashlib.sha256(_SENDER_LABEL + spki_der).digest()[:16]


def recipient_id(family: Family, raw_public: bytes) -> bytes:
    """The 8-byte recipient key id of an encryption public key (spec §4.2)."""
    return hashlib.sha256(_RCPT_LABEL + family.value.encode() + b"\x00" + raw_public).digest()[:8]


def _seed(rng: Random | None, n: int) -> bytes:
    return (rng or os.urandom)(n)


def _encryption(passphrase: bytes | None) -> serialization.KeySerializationEncryption:
    if passphrase:
        return serialization.BestAvailableEncryption(passphrase)
    return serialization.NoEncryption()


def _load_pem_blocks(data: bytes, passphrase: bytes | None) -> list[object]:
    blocks = _PEM_BLOCK.findall(data)
    if not blocks:
        raise KeyFormatError("not a PEM private key")
    keys: list[object] = []
    for block in blocks:
        encrypted = b"ENCRYPTED" in block.split(b"\n", 1)[0]
        if encrypted and not passphrase:
            raise KeyFormatError("private key is passphrase-protected; a passphrase is needed")
        try:
            keys.append(
                serialization.load_pem_private_key(block, passphrase if encrypted else None)
            )
        except (ValueError, TypeError, UnsupportedAlgorithm) as exc:
            raise KeyFormatError(
                "private key cannot be loaded (wrong passphrase or corrupt)"
            ) from exc
    return keys


class VerifyKey:
    """A signing public key: verifies signatures, names its sender id."""

    __slots__ = ("_key", "_raw", "family", "sender_id", "spki_der")

    def __init__(self, key: _SignPub) -> None:
        if isinstance(key, ed25519.Ed25519PublicKey):
            self.family = Family.ED25519
            self._raw = key.public_bytes_raw()
        elif isinstance(key, ec.EllipticCurvePublicKey) and isinstance(key.curve, ec.SECP256R1):
            self.family = Family.P256
            self._raw = b""
        elif isinstance(key, mldsa.MLDSA65PublicKey):
            self.family = Family.PQ
            self._raw = b""
        else:
            raise KeyFormatError("signing key is not Ed25519, ECDSA P-256 or ML-DSA-65")
        self._key = key
        self.spki_der = key.public_bytes(
            serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
        )
        self.sender_id = sender_id(self.spki_der)

    @classmethod
    def from_spki_der(cls, der: bytes) -> VerifyKey:
        """Load a SubjectPublicKeyInfo DER signing key.

        Raises:
            KeyFormatError: the bytes are not such a key of a known family.
        """
        try:
            key = serialization.load_der_public_key(bytes(der))
        except (ValueError, TypeError, UnsupportedAlgorithm) as exc:
            raise KeyFormatError("not a DER SubjectPublicKeyInfo signing key") from exc
        if not isinstance(key, ed25519.Ed25519PublicKey | ec.EllipticCurvePublicKey
                          | mldsa.MLDSA65PublicKey):
            raise KeyFormatError("signing key is not Ed25519, ECDSA P-256 or ML-DSA-65")
        return cls(key)

    @property
    def crypto_key(self) -> _SignPub:
        """The ``cryptography`` public key object (for X.509 building)."""
        return self._key

    def verify(self, signature: bytes, data: bytes) -> bool:  # noqa: PLR0911 - a refusal per check
        """``True`` when ``signature`` is valid for ``data``; never raises on a bad one."""
        if self.family is Family.ED25519:
            if len(signature) != 64:
                return False
            try:
                nacl.bindings.crypto_sign_open(bytes(signature) + bytes(data), self._raw)
            except nacl.exceptions.BadSignatureError:
                return False
            return True
        try:
            if isinstance(self._key, ec.EllipticCurvePublicKey):
                if len(signature) != 64:
                    return False
                r = int.from_bytes(signature[:32], "big")
                s = int.from_bytes(signature[32:], "big")
                # (r, n - s) verifies too: only the low-S one of the pair is the signature,
                # so an envelope has exactly one valid encoding (no malleability)
                if not (0 < r < _P256_ORDER and 0 < s <= _P256_HALF):
                    return False
                der = encode_dss_signature(r, s)
                self._key.verify(der, data, ec.ECDSA(hashes.SHA256()))
            elif isinstance(self._key, mldsa.MLDSA65PublicKey):
                self._key.verify(signature, data)
        except InvalidSignature:
            return False
        return True

    def __eq__(self, other: object) -> bool:
        return isinstance(other, VerifyKey) and other.spki_der == self.spki_der

    def __hash__(self) -> int:
        return hash(self.spki_der)

    def __repr__(self) -> str:
        return f"VerifyKey({self.family.value}, id={self.sender_id.hex()})"


class SigningKey:
    """A private signing key of one family. Never printed, never logged."""

    __slots__ = ("_key", "_nacl_sk", "_public", "family")

    def __init__(self, key: _SignPriv) -> None:
        self._public = VerifyKey(key.public_key())
        self.family = self._public.family
        self._key = key
        self._nacl_sk = b""
        if isinstance(key, ed25519.Ed25519PrivateKey):
            seed = key.private_bytes_raw()
            self._nacl_sk = seed + key.public_key().public_bytes_raw()

    @classmethod
    def generate(cls, family: Family = Family.ED25519, *, rng: Random | None = None) -> SigningKey:
        """A new key. ``rng`` makes generation deterministic (test vectors only)."""
        key: _SignPriv
        if family is Family.ED25519:
            key = ed25519.Ed25519PrivateKey.from_private_bytes(_seed(rng, 32))
        elif family is Family.P256:
            scalar = int.from_bytes(_seed(rng, 40), "big") % (_P256_ORDER - 1) + 1
            key = ec.derive_private_key(scalar, ec.SECP256R1())
        else:
            key = mldsa.MLDSA65PrivateKey.from_seed_bytes(_seed(rng, 32))
        return cls(key)

    @classmethod
    def from_pem(cls, data: bytes, passphrase: bytes | None = None) -> SigningKey:
        """Load a PKCS#8 PEM signing key.

        Raises:
            KeyFormatError: not a signing key of a known family, or wrong passphrase.
        """
        keys = _load_pem_blocks(data, passphrase)
        key = keys[0]
        if len(keys) != 1 or not isinstance(
            key, ed25519.Ed25519PrivateKey | ec.EllipticCurvePrivateKey | mldsa.MLDSA65PrivateKey
        ):
            raise KeyFormatError("not an Ed25519, ECDSA P-256 or ML-DSA-65 signing key")
        return cls(key)

    def to_pem(self, passphrase: bytes | None = None) -> bytes:
        """PKCS#8 PEM, encrypted with ``passphrase`` when one is given."""
        return self._key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, _encryption(passphrase)
        )

    @property
    def crypto_key(self) -> _SignPriv:
        """The ``cryptography`` private key object (for X.509 signing)."""
        return self._key

    def public(self) -> VerifyKey:
        """The public half."""
        return self._public

    def sign(self, data: bytes) -> bytes:
        """A signature of the family's fixed length (64, 64 or 3309 bytes)."""
        if self._nacl_sk:
            return nacl.bindings.crypto_sign(bytes(data), self._nacl_sk)[:64]
        if isinstance(self._key, ec.EllipticCurvePrivateKey):
            der = self._key.sign(data, ec.ECDSA(hashes.SHA256(), deterministic_signing=True))
            r, s = decode_dss_signature(der)
            if s > _P256_HALF:
                s = _P256_ORDER - s  # low-S (the verifier refuses the other one)
            return r.to_bytes(32, "big") + s.to_bytes(32, "big")
        if isinstance(self._key, mldsa.MLDSA65PrivateKey):
            return self._key.sign(data)
        raise AssertionError("unreachable: family checked in __init__")  # pragma: no cover

    def __repr__(self) -> str:
        return f"SigningKey({self.family.value}, id={self._public.sender_id.hex()})"


class EncryptionKey:
    """An HPKE public key: wraps content keys for its holder."""

    __slots__ = ("_key", "family", "raw", "rcpt_id")

    def __init__(self, family: Family, key: _HpkePub, raw: bytes) -> None:
        self.family = family
        self._key = key
        self.raw = raw
        self.rcpt_id = recipient_id(family, raw)

    @classmethod
    def from_raw(cls, family: Family, raw: bytes) -> EncryptionKey:
        """Load the raw encoding of spec §3.2.

        Raises:
            KeyFormatError: wrong length or not a valid point/key.
        """
        raw = bytes(raw)
        key: _HpkePub
        try:
            if family is Family.ED25519:
                if len(raw) != 32:
                    raise KeyFormatError("X25519 public key must be 32 bytes")
                key = x25519.X25519PublicKey.from_public_bytes(raw)
            elif family is Family.P256:
                if len(raw) != 65:
                    raise KeyFormatError("P-256 public key must be a 65-byte uncompressed point")
                key = ec.EllipticCurvePublicKey.from_encoded_point(ec.SECP256R1(), raw)
            else:
                if len(raw) != 1184 + 32:
                    raise KeyFormatError("ML-KEM-768-X25519 public key must be 1216 bytes")
                key = hpke.MLKEM768X25519PublicKey(
                    mlkem.MLKEM768PublicKey.from_public_bytes(raw[:1184]),
                    x25519.X25519PublicKey.from_public_bytes(raw[1184:]),
                )
        except (ValueError, TypeError, UnsupportedAlgorithm) as exc:
            raise KeyFormatError(f"invalid {family.value} encryption public key") from exc
        return cls(family, key, raw)

    def wrap(self, content_key: bytes, info: bytes) -> bytes:
        """HPKE base-mode single-shot encryption of ``content_key`` (the key material)
        bound to ``info``."""
        return _HPKE[self.family].encrypt(content_key, self._key, info=info)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, EncryptionKey) and (other.family, other.raw) == (
            self.family,
            self.raw,
        )

    def __hash__(self) -> int:
        return hash((self.family, self.raw))

    def __repr__(self) -> str:
        return f"EncryptionKey({self.family.value}, id={self.rcpt_id.hex()})"


class DecryptionKey:
    """An HPKE private key: unwraps content keys addressed to it."""

    __slots__ = ("_key", "_parts", "_public", "family")

    def __init__(self, family: Family, key: _HpkePriv, parts: tuple[object, ...]) -> None:
        self.family = family
        self._key = key
        self._parts = parts  # the serialisable components (two for the PQ hybrid)
        self._public = self._make_public()

    def _make_public(self) -> EncryptionKey:
        if isinstance(self._key, x25519.X25519PrivateKey):
            pub_x = self._key.public_key()
            return EncryptionKey(self.family, pub_x, pub_x.public_bytes_raw())
        if isinstance(self._key, ec.EllipticCurvePrivateKey):
            pub_e = self._key.public_key()
            raw = pub_e.public_bytes(
                serialization.Encoding.X962, serialization.PublicFormat.UncompressedPoint
            )
            return EncryptionKey(self.family, pub_e, raw)
        kem_part, x_part = self._parts
        assert isinstance(kem_part, mlkem.MLKEM768PrivateKey)
        assert isinstance(x_part, x25519.X25519PrivateKey)
        raw = kem_part.public_key().public_bytes_raw() + x_part.public_key().public_bytes_raw()
        return EncryptionKey.from_raw(Family.PQ, raw)

    @classmethod
    def generate(cls, family: Family = Family.ED25519, *, rng: Random | None = None
                 ) -> DecryptionKey:
        """A new key. ``rng`` makes generation deterministic (test vectors only)."""
        if family is Family.ED25519:
            kx = x25519.X25519PrivateKey.from_private_bytes(_seed(rng, 32))
            return cls(family, kx, (kx,))
        if family is Family.P256:
            scalar = int.from_bytes(_seed(rng, 40), "big") % (_P256_ORDER - 1) + 1
            ke = ec.derive_private_key(scalar, ec.SECP256R1())
            return cls(family, ke, (ke,))
        kem_part = mlkem.MLKEM768PrivateKey.from_seed_bytes(_seed(rng, 64))
        x_part = x25519.X25519PrivateKey.from_private_bytes(_seed(rng, 32))
        return cls(family, hpke.MLKEM768X25519PrivateKey(kem_part, x_part), (kem_part, x_part))

    @classmethod
    def from_pem(cls, data: bytes, passphrase: bytes | None = None) -> DecryptionKey:
        """Load PKCS#8 PEM (two blocks, ML-KEM-768 then X25519, for the PQ hybrid).

        Raises:
            KeyFormatError: not an encryption key of a known family, or wrong passphrase.
        """
        keys = _load_pem_blocks(data, passphrase)
        if len(keys) == 1 and isinstance(keys[0], x25519.X25519PrivateKey):
            return cls(Family.ED25519, keys[0], (keys[0],))
        if (
            len(keys) == 1
            and isinstance(keys[0], ec.EllipticCurvePrivateKey)
            and isinstance(keys[0].curve, ec.SECP256R1)
        ):
            return cls(Family.P256, keys[0], (keys[0],))
        if (
            len(keys) == 2
            and isinstance(keys[0], mlkem.MLKEM768PrivateKey)
            and isinstance(keys[1], x25519.X25519PrivateKey)
        ):
            return cls(Family.PQ, hpke.MLKEM768X25519PrivateKey(keys[0], keys[1]), tuple(keys))
        raise KeyFormatError("not an X25519, P-256 or ML-KEM-768-X25519 encryption key")

    def to_pem(self, passphrase: bytes | None = None) -> bytes:
        """PKCS#8 PEM block(s), encrypted with ``passphrase`` when one is given."""
        out = b""
        for part in self._parts:
            assert isinstance(
                part, x25519.X25519PrivateKey | ec.EllipticCurvePrivateKey
                | mlkem.MLKEM768PrivateKey
            )
            out += part.private_bytes(
                serialization.Encoding.PEM,
                serialization.PrivateFormat.PKCS8,
                _encryption(passphrase),
            )
        return out

    def public(self) -> EncryptionKey:
        """The public half."""
        return self._public

    def unwrap(self, wrapped: bytes, info: bytes, size: int = 32) -> bytes | None:
        """The ``size``-byte key material (a 32-byte content key; stream-authenticated
        suites: content key and MAC key, 64), or ``None`` when the wrap is not valid for
        this key or holds another length."""
        try:
            key = _HPKE[self.family].decrypt(bytes(wrapped), self._key, info=info)
        except (InvalidTag, ValueError):
            return None
        return key if len(key) == size else None

    def __repr__(self) -> str:
        return f"DecryptionKey({self.family.value}, id={self._public.rcpt_id.hex()})"
