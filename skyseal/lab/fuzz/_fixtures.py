"""The fuzz harnesses' fleet: throwaway keys derived from labels when a harness starts.

Nothing here is read from the repository and nothing is written to it. Every
key comes from a labelled deterministic byte source, so the seed corpus made
by :mod:`skyseal.lab.fuzz._seeds` (public material and data signed by these
keys) verifies in every later run:

- the envelope keys use the labels and the generator of the envelope test
  vectors (``SHA-256("skyseal/test-vector/<label>/<counter>")``,
  tests/vectors/README.md), so the vectors' envelopes are seeds that open;
- the fleet authority (Ed25519) and its certificate use
  ``skyseal/fuzz/<label>/<counter>``; its certificate is built with a fixed
  serial and fixed dates, so its DER, and with it the pin that policies carry,
  never changes.

These keys are test keys by construction and must never protect anything.
"""

from __future__ import annotations

import datetime as dt
import functools
import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

from cryptography import x509
from cryptography.x509.oid import NameOID

from skyseal.crypto import DecryptionKey, Family, Peer, SigningKey, StaticTrust

__all__ = [
    "CT",
    "GRANTS",
    "KE",
    "STARTED_AT_US",
    "T0",
    "T0_DT",
    "Fleet",
    "KeyringFleet",
    "derive",
    "fleet",
    "keyring_fleet",
]

T0: Final = 1_800_000_000_000_000
"""The receivers' clock, µs since the Unix epoch (the envelope vectors' clock)."""
T0_DT: Final = dt.datetime(2027, 1, 15, 8, 0, tzinfo=dt.UTC)
"""The keyring targets' clock (inside the fixed authority's validity)."""
STARTED_AT_US: Final = T0 - 10_000_000
"""The receivers' start: 10 s before the clock (so a 3 s old envelope is late, not stale)."""
KE: Final = "fleet/uav1/cmd/setpoint"
CT: Final = "ros2:px4_msgs/msg/TrajectorySetpoint"
GRANTS: Final = {"gcs1": frozenset({"fleet/uav1/cmd/setpoint", "fleet/uav1/cmd/land"})}


def derive(label: str, *, space: str = "test-vector") -> Callable[[int], bytes]:
    """A deterministic byte source: SHA-256 in counter mode over ``label``."""
    counter = 0

    def rng(n: int) -> bytes:
        nonlocal counter
        out = b""
        while len(out) < n:
            out += hashlib.sha256(f"skyseal/{space}/{label}/{counter}".encode()).digest()
            counter += 1
        return out[:n]

    return rng


def _node_keys(name: str, family: Family) -> tuple[SigningKey, DecryptionKey]:
    return (SigningKey.generate(family, rng=derive(f"{name}/{family.value}/signing")),
            DecryptionKey.generate(family, rng=derive(f"{name}/{family.value}/encryption")))


@dataclass(frozen=True, slots=True)
class Fleet:
    """The envelope vectors' fleet: who signs, who receives, who is trusted."""

    signing: dict[tuple[str, Family], SigningKey]
    decryption: dict[tuple[str, Family], DecryptionKey]
    trust: StaticTrust

    def authorize(self, peer: Peer, keyexpr: str) -> bool:
        """The vectors' grants: exact key expressions per node name."""
        return keyexpr in GRANTS.get(peer.name, frozenset())


@functools.cache
def fleet() -> Fleet:
    """The fleet of tests/vectors/envelope-v1.json, its private keys re-derived."""
    signing: dict[tuple[str, Family], SigningKey] = {}
    decryption: dict[tuple[str, Family], DecryptionKey] = {}
    trust = StaticTrust()

    def add(name: str, role: str, family: Family, **extra: object) -> None:
        sk, dk = _node_keys(name, family)
        signing[name, family] = sk
        decryption[name, family] = dk
        trust.add(Peer(name=name, role=role, verify_key=sk.public(),
                       encryption_key=dk.public(), **extra))  # type: ignore[arg-type]  # Peer's optional fields, passed through

    for fam in Family:
        add("gcs1", "gcs", fam)
        add("uav1", "uav", fam)
    add("uav2", "uav", Family.ED25519)
    add("gcs9", "gcs", Family.ED25519, revoked=True)
    add("gcs8", "gcs", Family.ED25519, not_after_us=T0 - 1)
    add("insider", "gcs", Family.ED25519)
    osk, odk = _node_keys("outsider", Family.ED25519)  # not trusted: unknown sender
    signing["outsider", Family.ED25519] = osk
    decryption["outsider", Family.ED25519] = odk
    return Fleet(signing=signing, decryption=decryption, trust=trust)


@dataclass(frozen=True, slots=True)
class KeyringFleet:
    """A throwaway fleet authority (Ed25519) with a fixed certificate, and one of another
    name (same key) to be refused as foreign."""

    key: SigningKey
    certificate: x509.Certificate
    other_key: SigningKey


def _authority_certificate(key: SigningKey, name: str) -> x509.Certificate:
    """As :func:`skyseal.keyring._certs.build_authority_certificate`, with a fixed serial
    and dates (that one draws a random serial: the DER, and so the pin, would change)."""
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    public = key.public().crypto_key
    ski = x509.SubjectKeyIdentifier.from_public_key(public)
    return (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(public)
        .serial_number(0x5EED)
        .not_valid_before(dt.datetime(2026, 1, 1, tzinfo=dt.UTC))
        .not_valid_after(dt.datetime(2036, 1, 1, tzinfo=dt.UTC))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=False, content_commitment=False, key_encipherment=False,
                data_encipherment=False, key_agreement=False, key_cert_sign=True,
                crl_sign=True, encipher_only=False, decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(ski, critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ski),
                       critical=False)
        .sign(key.crypto_key, None)
    )


@functools.cache
def keyring_fleet() -> KeyringFleet:
    """The keyring targets' authority, derived from labels."""
    key = SigningKey.generate(Family.ED25519, rng=derive("authority/signing", space="fuzz"))
    other = SigningKey.generate(Family.ED25519, rng=derive("other/signing", space="fuzz"))
    return KeyringFleet(key=key, certificate=_authority_certificate(key, "fuzz-authority"),
                        other_key=other)
