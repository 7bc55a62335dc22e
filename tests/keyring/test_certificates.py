"""Authority, node requests and certificates: issue, verify, reject."""

from __future__ import annotations

import datetime as dt

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from hypothesis import given, settings
from hypothesis import strategies as st
from keyring_support import NOW

from skyseal.crypto import DecryptionKey, Family, Peer, SigningKey
from skyseal.keyring import (
    NODE_INFO_OID,
    Authority,
    AuthorityCertificate,
    CertificateError,
    KeyringError,
    KeyringValueError,
    NodeCertificate,
    NodeIdentity,
    NodeRequest,
)
from skyseal.keyring._certs import build_node_certificate
from skyseal.keyring._common import to_us

DAY = dt.timedelta(days=1)


def test_issue_and_verify_per_family(any_family: Family) -> None:
    authority = Authority.create(name="fleet-ca", family=any_family, now=NOW)
    node = NodeIdentity.generate("uav1", role="uav", family=any_family)
    cert = authority.issue(node.request(), validity=30 * DAY, now=NOW)

    peer = authority.certificate.verify(cert, now=NOW + DAY)
    assert isinstance(peer, Peer)
    assert (peer.name, peer.role, peer.family) == ("uav1", "uav", any_family)
    assert peer.verify_key == node.signing_key.public()
    assert peer.encryption_key == node.decryption_key.public()
    assert peer.sender_id == node.sender_id
    assert peer.not_before_us == to_us(cert.not_before) <= to_us(NOW)
    assert peer.not_after_us == to_us(NOW + 30 * DAY)
    assert peer.revoked is False
    # the node takes its certificate back
    certified = node.with_certificate(cert)
    assert certified.peer().sender_id == peer.sender_id


def test_x509_profile(authority: Authority, uav: NodeIdentity) -> None:
    ca = authority.certificate.x509
    bc = ca.extensions.get_extension_for_class(x509.BasicConstraints)
    assert bc.critical
    assert bc.value.ca
    assert bc.value.path_length == 0
    ku = ca.extensions.get_extension_for_class(x509.KeyUsage)
    assert ku.critical
    assert ku.value.key_cert_sign
    assert ku.value.crl_sign
    assert not ku.value.digital_signature
    ski = ca.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value.digest
    aki = ca.extensions.get_extension_for_class(x509.AuthorityKeyIdentifier).value
    assert aki.key_identifier == ski

    cert = authority.issue(uav.request(), now=NOW).x509
    assert cert.issuer == ca.subject
    assert cert.subject.rfc4514_string() == "CN=uav1"
    bc = cert.extensions.get_extension_for_class(x509.BasicConstraints)
    assert bc.critical
    assert not bc.value.ca
    ku = cert.extensions.get_extension_for_class(x509.KeyUsage)
    assert ku.critical
    assert ku.value.digital_signature
    assert not ku.value.key_cert_sign
    aki = cert.extensions.get_extension_for_class(x509.AuthorityKeyIdentifier).value
    assert aki.key_identifier == ski
    node_ext = cert.extensions.get_extension_for_oid(NODE_INFO_OID)
    assert not node_ext.critical
    assert NODE_INFO_OID.dotted_string.startswith("2.25.")


def test_serials_unique_and_explicit(authority: Authority, uav: NodeIdentity) -> None:
    a = authority.issue(uav.request(), now=NOW)
    b = authority.issue(uav.request(), now=NOW)
    assert a.serial != b.serial
    c = authority.issue(uav.request(), now=NOW, serial=42)
    assert c.serial == 42
    assert c.serial_hex == "2a"
    with pytest.raises(KeyringValueError):
        authority.issue(uav.request(), now=NOW, serial=0)


def test_validity_clipped_to_authority(uav: NodeIdentity) -> None:
    authority = Authority.create(validity=10 * DAY, now=NOW)
    cert = authority.issue(uav.request(), validity=365 * DAY, now=NOW)
    assert cert.not_after == authority.certificate.not_after
    with pytest.raises(CertificateError, match="not valid"):
        authority.issue(uav.request(), now=NOW + 11 * DAY)


def test_wrong_authority_rejected(authority: Authority, other_authority: Authority,
                                  uav: NodeIdentity) -> None:
    cert = other_authority.issue(uav.request(), now=NOW)
    assert cert.x509.issuer == authority.certificate.x509.subject  # same name...
    with pytest.raises(CertificateError, match="not issued by authority"):
        authority.certificate.verify(cert, now=NOW)  # ...but another key


def test_forged_issuer_fields_still_fail_on_signature(
    authority: Authority, other_authority: Authority, uav: NodeIdentity
) -> None:
    """Issuer name and key id copied from the real authority, signed by another key."""
    forged = NodeCertificate(
        build_node_certificate(uav.request(), authority=authority.certificate,
                               key=other_authority.signing_key, validity=DAY, now=NOW)
    )
    assert authority.certificate.issued(forged)
    with pytest.raises(CertificateError, match="invalid signature"):
        authority.certificate.verify(forged, now=NOW)


@pytest.mark.parametrize(
    ("offset", "message"),
    [(-dt.timedelta(hours=1), "not valid before"), (31 * DAY, "expired")],
)
def test_time_checks(authority: Authority, uav: NodeIdentity, offset: dt.timedelta,
                     message: str) -> None:
    cert = authority.issue(uav.request(), validity=30 * DAY, now=NOW)
    with pytest.raises(CertificateError, match=message):
        authority.certificate.verify(cert, now=NOW + offset)
    # a trust store leaves the time check to the receiver
    peer = authority.certificate.verify(cert, now=NOW + offset, check_time=False)
    assert peer.not_after_us == to_us(NOW + 30 * DAY)


def test_naive_now_is_misuse(authority: Authority, uav: NodeIdentity) -> None:
    cert = authority.issue(uav.request(), now=NOW)
    with pytest.raises(KeyringValueError, match="timezone-aware"):
        authority.certificate.verify(cert, now=dt.datetime(2026, 6, 1))


def test_request_round_trip(uav: NodeIdentity) -> None:
    req = NodeRequest.from_pem(uav.request().to_pem())
    assert (req.name, req.role, req.family) == ("uav1", "uav", Family.ED25519)
    assert req.verify_key == uav.signing_key.public()
    assert req.encryption_key == uav.decryption_key.public()
    assert NodeRequest.from_pem(req.to_der()).sender_id == uav.sender_id


@pytest.mark.parametrize(("old", "new"), [(b"uav1", b"uav9"), (b"uav", b"gcs")])
def test_tampered_request_rejected(uav: NodeIdentity, old: bytes, new: bytes) -> None:
    der = uav.request().to_der()
    assert old in der
    tampered = der.replace(old, new, 1)
    with pytest.raises(CertificateError, match="signature is invalid"):
        NodeRequest.from_pem(tampered)


def test_tampered_encryption_key_rejected(uav: NodeIdentity) -> None:
    der = bytearray(uav.request().to_der())
    raw = uav.decryption_key.public().raw
    i = bytes(der).index(raw)
    der[i] ^= 1
    with pytest.raises(CertificateError):
        NodeRequest.from_pem(bytes(der))


def test_request_signed_by_other_key_rejected(uav: NodeIdentity) -> None:
    """A CSR whose public key is not the key that signed it (no proof of possession)."""
    csr = uav.request().csr
    other = SigningKey.generate()
    swapped = (
        x509.CertificateSigningRequestBuilder()
        .subject_name(csr.subject)
        .add_extension(csr.extensions.get_extension_for_oid(NODE_INFO_OID).value, critical=False)
        .sign(other.crypto_key, None)
    )
    der = swapped.public_bytes(serialization.Encoding.DER)
    # splice the victim's public key into the request signed by another key
    assert other.public().spki_der in der
    der = der.replace(other.public().spki_der, uav.signing_key.public().spki_der)
    with pytest.raises(CertificateError):
        NodeRequest.from_pem(der)


def test_request_without_skyseal_extension_rejected() -> None:
    key = SigningKey.generate()
    csr = (
        x509.CertificateSigningRequestBuilder()
        .subject_name(x509.Name([x509.NameAttribute(x509.NameOID.COMMON_NAME, "uav1")]))
        .sign(key.crypto_key, None)
    )
    with pytest.raises(CertificateError, match="no skyseal node extension"):
        NodeRequest(csr)


def test_mixed_families_refused() -> None:
    with pytest.raises(KeyringValueError):
        NodeIdentity(name="x", role="uav", signing_key=SigningKey.generate(Family.ED25519),
                     decryption_key=DecryptionKey.generate(Family.P256))
    with pytest.raises(KeyringValueError):
        NodeRequest.create(name="x", role="uav", signing_key=SigningKey.generate(Family.P256),
                           encryption_key=DecryptionKey.generate(Family.ED25519).public())


@pytest.mark.parametrize("name", ["", "a/b", "*", "has space", "-lead", "x" * 64, "trail."])
def test_bad_names_refused(name: str) -> None:
    with pytest.raises(KeyringValueError):
        NodeIdentity.generate(name, role="uav")


def test_with_certificate_checks_keys(authority: Authority, uav: NodeIdentity) -> None:
    other = NodeIdentity.generate("uav1", role="uav")
    cert = authority.issue(other.request(), now=NOW)
    with pytest.raises(CertificateError, match="another signing key"):
        uav.with_certificate(cert)
    with pytest.raises(CertificateError, match="no certificate"):
        uav.peer()


def test_certificate_kinds_not_confused(authority: Authority, uav: NodeIdentity) -> None:
    node_pem = authority.issue(uav.request(), now=NOW).to_pem()
    with pytest.raises(CertificateError):
        AuthorityCertificate.from_pem(node_pem)
    with pytest.raises(CertificateError, match="CA certificate"):
        NodeCertificate.from_pem(authority.certificate.to_pem())
    with pytest.raises(CertificateError, match="exactly one"):
        NodeCertificate.from_pem(node_pem + node_pem)


def test_authority_key_must_match(authority: Authority, other_authority: Authority) -> None:
    with pytest.raises(KeyringValueError):
        Authority(other_authority.signing_key, authority.certificate)


def test_reprs_carry_no_secrets(authority: Authority, uav: NodeIdentity) -> None:
    for obj in (authority, uav):
        text = repr(obj)
        assert "PRIVATE" not in text
        assert uav.signing_key.to_pem().decode() not in text


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=600))
def test_garbage_raises_only_keyring_errors(data: bytes) -> None:
    for load in (NodeCertificate.from_pem, NodeRequest.from_pem, AuthorityCertificate.from_pem):
        with pytest.raises(KeyringError):
            load(data)


@given(st.binary(max_size=200))
def test_node_info_decoder_is_strict(data: bytes) -> None:
    from skyseal.keyring._der import DerError, decode_node_info, encode_node_info  # noqa: PLC0415

    try:
        role, family, key = decode_node_info(data)
    except DerError:
        return
    assert encode_node_info(role=role, family=family, encryption_key=key) == data


def test_node_info_round_trip_long_key() -> None:
    from skyseal.keyring._der import decode_node_info, encode_node_info  # noqa: PLC0415

    raw = bytes(range(256)) * 5  # > 1216 bytes: long-form lengths
    der = encode_node_info(role="uav", family="pq", encryption_key=raw)
    assert decode_node_info(der) == ("uav", "pq", raw)
