"""Inputs the fuzzer found (tests/fuzz/findings/, docs/fuzzing.md): each is now the
module's clear rejection, not a stray exception from cryptography.

Each file is a fuzz-harness input: a control byte, then the bytes the parser got.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from skyseal.keyring import (
    AuthorityCertificate,
    CertificateError,
    NodeCertificate,
    NodeRequest,
    RevocationError,
    RevocationList,
)
from skyseal.lab.fuzz import build
from skyseal.lab.fuzz._fixtures import T0_DT, keyring_fleet
from skyseal.transport._ksproto import decode_request

FINDINGS = Path(__file__).resolve().parents[1] / "fuzz" / "findings"


def _data(name: str) -> bytes:
    return (FINDINGS / name).read_bytes()[1:]


@pytest.fixture(scope="module")
def authority() -> AuthorityCertificate:
    return AuthorityCertificate(keyring_fleet().certificate)


def test_node_certificate_with_a_malformed_issuer_is_refused(
        authority: AuthorityCertificate) -> None:
    # was: from_pem accepted it and verify() raised ValueError from cryptography
    with pytest.raises(CertificateError, match="malformed issuer"):
        authority.verify(NodeCertificate.from_pem(_data("cert-node-malformed-issuer.bin")),
                         now=T0_DT)


def test_certificate_with_a_duplicate_extension_is_refused() -> None:
    # was: cryptography's DuplicateExtension (not a ValueError) escaped _exts
    with pytest.raises(CertificateError, match="duplicate extensions"):
        NodeCertificate.from_pem(_data("cert-duplicate-extension.bin"))


def test_crl_with_a_malformed_issuer_is_refused(authority: AuthorityCertificate) -> None:
    # was: ValueError from the lazily parsed issuer name
    with pytest.raises(RevocationError, match="malformed issuer"):
        RevocationList.load(_data("crl-malformed-issuer.bin"), authority=authority)


def test_crl_of_an_unknown_version_is_refused(authority: AuthorityCertificate) -> None:
    # was: cryptography's InvalidVersion (not a ValueError) escaped load()
    with pytest.raises(RevocationError, match=r"not an X\.509 revocation list"):
        RevocationList.load(_data("crl-invalid-version.bin"), authority=authority)


def test_enrollment_request_with_a_csr_of_an_unknown_version_is_refused() -> None:
    # a key service's enrollment path: decode the request, then load its CSR
    request = decode_request(_data("enroll-csr-invalid-version.bin"))
    with pytest.raises(CertificateError, match="not a certificate request"):
        NodeRequest.from_pem(request.csr_der)


@pytest.mark.parametrize("path", sorted(FINDINGS.iterdir()), ids=lambda p: p.name)
def test_every_finding_holds_the_fuzz_invariant(path: Path) -> None:
    build(path.name.split("-", 1)[0])(path.read_bytes())


@pytest.mark.parametrize(("target", "name"), [
    # was: TypeError "oid must be X500_UNIQUE_IDENTIFIER for BitString type" from a
    # subject or issuer name parsed on first use
    ("cert", "cert-name-bitstring.bin"),
    ("crl", "crl-name-bitstring.bin"),
    # was: OverflowError from from_us for a time past the year 9999
    ("enroll", "enroll-record-year-overflow.bin"),
    ("policy", "policy-issued-year-overflow.bin"),
])
def test_the_harness_holds_its_invariant_on_a_finding(target: str, name: str) -> None:
    """The fuzz target itself on the saved input: a clear rejection or a result, nothing
    else escapes (the harness raises on any other exception)."""
    from skyseal.lab.fuzz._targets import TARGETS  # noqa: PLC0415 - the harness, built here

    TARGETS[target].make()((FINDINGS / name).read_bytes())


def test_times_out_of_range_are_value_errors() -> None:
    from skyseal.keyring._common import from_us  # noqa: PLC0415 - the unit itself

    with pytest.raises(ValueError, match="out of range"):
        from_us(2**62)
    with pytest.raises(ValueError, match="out of range"):
        from_us(-(2**62))
