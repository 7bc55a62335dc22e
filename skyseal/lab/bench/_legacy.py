"""The earlier research scheme, re-implemented for the benchmark only.

It is what skyseal replaces (DESIGN.md, "Known failures"): per message a fresh
AES-256 key wrapped with RSA-2048 OAEP(SHA-1), AES-256-CBC with PKCS#7, an
RSA-2048 PKCS#1 v1.5 SHA-256 signature over the *plaintext*, every field
base64 and joined with ``|`` into one string. It has no freshness, no replay
protection and no binding of the signature to the ciphertext. Never use it for
anything but measuring; nothing but the crypto bench
(:mod:`skyseal.lab.bench.crypto`) imports it.
"""

from __future__ import annotations

import base64
import os

from cryptography.hazmat.primitives import hashes, padding
from cryptography.hazmat.primitives.asymmetric import padding as rsa_padding
from cryptography.hazmat.primitives.asymmetric import rsa
from cryptography.hazmat.primitives.ciphers import Cipher, algorithms, modes

__all__ = ["LegacyNode"]

_OAEP = rsa_padding.OAEP(
    mgf=rsa_padding.MGF1(algorithm=hashes.SHA1()),  # noqa: S303 - reproducing the old scheme
    algorithm=hashes.SHA1(),  # noqa: S303
    label=None,
)


class LegacyNode:
    """One end of the old scheme: an RSA-2048 key pair used for both roles."""

    def __init__(self) -> None:
        self._key = rsa.generate_private_key(public_exponent=65537, key_size=2048)
        self.public = self._key.public_key()

    def seal(self, plaintext: bytes, recipient: rsa.RSAPublicKey) -> str:
        """Encrypt for ``recipient`` and sign, as the old publisher did."""
        key, iv = os.urandom(32), os.urandom(16)
        padder = padding.PKCS7(128).padder()
        padded = padder.update(plaintext) + padder.finalize()
        enc = Cipher(algorithms.AES(key), modes.CBC(iv)).encryptor()
        ciphertext = enc.update(padded) + enc.finalize()
        wrapped = recipient.encrypt(key, _OAEP)
        signature = self._key.sign(plaintext, rsa_padding.PKCS1v15(), hashes.SHA256())
        return "|".join(
            base64.b64encode(part).decode("ascii") for part in (wrapped, iv, ciphertext, signature)
        )

    def open(self, message: str, sender: rsa.RSAPublicKey) -> bytes:
        """Decrypt and verify, as the old subscriber did (raises on any failure)."""
        wrapped, iv, ciphertext, signature = (
            base64.b64decode(part) for part in message.split("|")
        )
        key = self._key.decrypt(wrapped, _OAEP)
        dec = Cipher(algorithms.AES(key), modes.CBC(iv)).decryptor()
        padded = dec.update(ciphertext) + dec.finalize()
        unpadder = padding.PKCS7(128).unpadder()
        plaintext = unpadder.update(padded) + unpadder.finalize()
        sender.verify(signature, plaintext, rsa_padding.PKCS1v15(), hashes.SHA256())
        return plaintext
