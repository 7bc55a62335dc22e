"""Everything X.509 the keyring writes is readable by the system's OpenSSL.

OpenSSL 3.0 cannot decode ML-DSA public keys, but still prints the rest of a
post-quantum certificate; for ``pq`` only a successful print is required.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
from keyring_support import NOW

from skyseal.crypto import Family
from skyseal.keyring import Authority, NodeIdentity, Revocation, RevocationReason

OPENSSL = shutil.which("openssl")


def openssl(*args: str) -> subprocess.CompletedProcess[str]:
    assert OPENSSL is not None, "the openssl command is needed by these tests"
    return subprocess.run([OPENSSL, *args], capture_output=True, text=True, timeout=30,
                          check=False)


@pytest.fixture
def issued(tmp_path: Path, any_family: Family) -> dict[str, Path]:
    authority = Authority.create(name="fleet-ca", family=any_family, now=NOW)
    node = NodeIdentity.generate("uav1", role="uav", family=any_family)
    request = node.request()
    cert = authority.issue(request, now=NOW)
    crl = authority.revocation_list(
        [Revocation(serial=cert.serial, revoked_at=NOW, reason=RevocationReason.KEY_COMPROMISE)],
        number=3, now=NOW,
    )
    files = {"ca": authority.certificate.to_pem(), "node": cert.to_pem(),
             "csr": request.to_pem(), "crl": crl.to_pem()}
    out = {}
    for name, data in files.items():
        out[name] = tmp_path / f"{name}.pem"
        out[name].write_bytes(data)
    return out


def test_x509_text(issued: dict[str, Path], any_family: Family) -> None:
    ca = openssl("x509", "-text", "-noout", "-in", str(issued["ca"]))
    node = openssl("x509", "-text", "-noout", "-in", str(issued["node"]))
    assert ca.returncode == 0, ca.stderr
    assert node.returncode == 0, node.stderr
    assert "Subject: CN = fleet-ca" in ca.stdout
    assert "Subject: CN = uav1" in node.stdout
    assert "Issuer: CN = fleet-ca" in node.stdout
    if any_family is not Family.PQ:
        assert "CA:TRUE, pathlen:0" in ca.stdout
        assert "Certificate Sign, CRL Sign" in ca.stdout
        assert "CA:FALSE" in node.stdout
        assert "Digital Signature" in node.stdout
        assert "X509v3 Authority Key Identifier" in node.stdout
        assert "2.25.161134681306247004054399487406293613080.1" in node.stdout


def test_openssl_verifies_the_chain(issued: dict[str, Path], any_family: Family) -> None:
    if any_family is Family.PQ:
        # OpenSSL 3.0 has no ML-DSA: it must refuse, not crash
        result = openssl("verify", "-CAfile", str(issued["ca"]), str(issued["node"]))
        assert result.returncode != 0
        return
    result = openssl("verify", "-CAfile", str(issued["ca"]), str(issued["node"]))
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.strip().endswith("OK")


def test_crl_text(issued: dict[str, Path], any_family: Family) -> None:
    result = openssl("crl", "-text", "-noout", "-in", str(issued["crl"]))
    assert result.returncode == 0, result.stderr
    assert "Issuer: CN = fleet-ca" in result.stdout
    assert "X509v3 CRL Number" in result.stdout
    if any_family is not Family.PQ:
        assert "Key Compromise" in result.stdout
        check = openssl("crl", "-noout", "-in", str(issued["crl"]), "-CAfile", str(issued["ca"]))
        assert check.returncode == 0
        assert "verify OK" in check.stdout + check.stderr


def test_csr_text(issued: dict[str, Path], any_family: Family) -> None:
    result = openssl("req", "-text", "-noout", "-in", str(issued["csr"]))
    assert "Subject: CN = uav1" in result.stdout
    if any_family is not Family.PQ:
        assert result.returncode == 0, result.stderr
        verify = openssl("req", "-verify", "-noout", "-in", str(issued["csr"]))
        assert verify.returncode == 0, verify.stderr
