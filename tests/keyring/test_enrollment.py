"""Enrollment tokens: format, pinning, single use, expiry (injected clock), concurrency."""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import threading
from pathlib import Path

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from keyring_support import NOW

from skyseal.crypto import SigningKey
from skyseal.keyring import (
    Authority,
    DiskTokenBook,
    EnrollmentError,
    EnrollmentToken,
    Fleet,
    KeyringValueError,
    Keystore,
    MemoryTokenBook,
    TokenBook,
    TokenRecord,
    new_token,
)

MIN = dt.timedelta(minutes=1)


def test_token_string_round_trip(authority: Authority) -> None:
    token, record = new_token(name="uav7", role="uav", authority=authority.certificate, now=NOW)
    text = token.to_string()
    prefix, body, pin = text.split("-")
    assert prefix == "sks1"
    assert pin == authority.certificate.pin
    assert len(pin) == 32
    assert len(body) == 77
    assert body == body.lower()
    parsed = EnrollmentToken.parse(text)
    assert parsed == token
    assert parsed.pins(authority.certificate)
    assert not parsed.pins(Authority.create(now=NOW).certificate)
    assert record.expires_at == NOW + 10 * MIN  # default ttl
    assert record.check_secret(token.secret)
    assert not record.check_secret(b"\0" * 32)


def test_secret_not_in_record_or_repr(authority: Authority) -> None:
    token, record = new_token(name="uav7", role="uav", authority=authority.certificate, now=NOW)
    assert token.secret.hex() not in repr(token)
    assert token.secret.hex() not in record.to_json().decode()
    assert token.secret not in record.to_json()
    assert "verifier" not in record.to_json().decode()
    assert TokenRecord.from_json(record.to_json()) == record


def test_the_record_holds_a_public_key_that_checks_but_cannot_make_a_proof(
        authority: Authority) -> None:
    """Issue 10: the record of the first format yielded the proof key itself."""
    token, record = new_token(name="uav7", role="uav", authority=authority.certificate, now=NOW)
    doc = json.loads(record.to_json())
    assert set(doc) == {"id", "proof_public", "name", "role", "created_us", "expires_us", "used"}
    assert bytes.fromhex(doc["proof_public"]) == token.proof_public
    message = b"a request"
    assert record.verify_key.verify(token.proof_key.sign(message), message)
    # every 32-byte value the record holds, taken as a private seed, signs nothing it accepts
    for value in doc.values():
        if isinstance(value, str) and len(value) == 64:
            forger = SigningKey(Ed25519PrivateKey.from_private_bytes(bytes.fromhex(value)))
            assert not record.verify_key.verify(forger.sign(message), message)


def test_a_record_of_the_first_format_is_refused_with_the_fix(authority: Authority) -> None:
    _, record = new_token(name="uav7", role="uav", authority=authority.certificate, now=NOW)
    doc = json.loads(record.to_json())
    del doc["proof_public"]
    doc["verifier"] = "ab" * 32
    with pytest.raises(EnrollmentError, match=r"old format.*issue a new token"):
        TokenRecord.from_json(json.dumps(doc).encode())


@pytest.mark.parametrize("bad", [b"", b"[]", b'"verifier"', b"{}", b'{"id": 1}'])
def test_corrupt_records(bad: bytes) -> None:
    with pytest.raises(EnrollmentError, match="corrupt"):
        TokenRecord.from_json(bad)


def test_a_record_with_a_bad_proof_key_is_refused(authority: Authority) -> None:
    _, record = new_token(name="uav7", role="uav", authority=authority.certificate, now=NOW)
    for bad in (b"", b"\x00" * 31, b"\x00" * 33, "ab" * 16):
        with pytest.raises(KeyringValueError):
            dataclasses.replace(record, proof_public=bad)  # type: ignore[arg-type]  # wrong types on purpose


@pytest.mark.parametrize(
    "bad",
    ["", "sks1", "sks2-aaaa-" + "0" * 32, "sks1-!!!!-" + "0" * 32,
     "sks1-" + "a" * 10 + "-" + "0" * 32, "sks1-" + "a" * 77 + "-xyz"],
)
def test_malformed_tokens(bad: str) -> None:
    with pytest.raises(EnrollmentError):
        EnrollmentToken.parse(bad)


def test_bad_arguments(authority: Authority) -> None:
    with pytest.raises(KeyringValueError):
        new_token(name="a/b", role="uav", authority=authority.certificate)
    with pytest.raises(KeyringValueError):
        new_token(name="x", role="uav", authority=authority.certificate, ttl=dt.timedelta(0))


def _exercise(book: TokenBook, authority: Authority) -> None:
    token, record = new_token(name="uav7", role="uav", authority=authority.certificate,
                              ttl=5 * MIN, now=NOW)
    book.add(record)
    proof = lambda r: r.check_secret(token.secret)  # noqa: E731 - a one-line proof check

    with pytest.raises(EnrollmentError, match="proof"):
        book.consume(token.token_id, lambda r: r.check_secret(b"x" * 32), now=NOW)
    # a failed proof does not burn the token
    got = book.consume(token.token_id, proof, now=NOW + MIN)
    assert got.used
    assert (got.name, got.role) == ("uav7", "uav")
    with pytest.raises(EnrollmentError, match="already used"):
        book.consume(token.token_id, proof, now=NOW + MIN)
    stored = book.get(token.token_id)
    assert stored is not None
    assert stored.used

    late, late_record = new_token(name="uav8", role="uav", authority=authority.certificate,
                                  ttl=5 * MIN, now=NOW)
    book.add(late_record)
    with pytest.raises(EnrollmentError, match="expired"):
        book.consume(late.token_id, lambda r: r.check_secret(late.secret), now=NOW + 5 * MIN)
    with pytest.raises(EnrollmentError, match="unknown"):
        book.consume(b"\x01" * 16, proof, now=NOW)
    assert [r.name for r in book.records()] == ["uav7", "uav8"]


def test_memory_book(authority: Authority) -> None:
    _exercise(MemoryTokenBook(), authority)


def test_disk_book(tmp_path: Path, authority: Authority) -> None:
    book = DiskTokenBook(tmp_path / "tokens")
    _exercise(book, authority)
    for path in (tmp_path / "tokens").iterdir():
        assert path.stat().st_mode & 0o077 == 0
    # a second process's view of the same directory sees the used flag
    token_ids = [r.token_id for r in DiskTokenBook(tmp_path / "tokens").records()]
    assert DiskTokenBook(tmp_path / "tokens").get(token_ids[0]).used  # type: ignore[union-attr]  # a None here fails the test anyway


@pytest.mark.parametrize("kind", ["memory", "disk"])
def test_concurrent_consumers_one_wins(tmp_path: Path, authority: Authority, kind: str) -> None:
    book: TokenBook = MemoryTokenBook() if kind == "memory" else DiskTokenBook(tmp_path / "t")
    token, record = new_token(name="uav7", role="uav", authority=authority.certificate, now=NOW)
    book.add(record)
    barrier = threading.Barrier(8)
    wins: list[TokenRecord] = []
    losses: list[EnrollmentError] = []

    def worker() -> None:
        barrier.wait()
        try:
            wins.append(book.consume(token.token_id, lambda r: r.check_secret(token.secret),
                                     now=NOW))
        except EnrollmentError as exc:
            losses.append(exc)

    threads = [threading.Thread(target=worker) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=10)
    assert len(wins) == 1
    assert len(losses) == 7


def test_keystore_and_fleet_tokens(tmp_path: Path, authority: Authority) -> None:
    ks = Keystore(tmp_path / "ks")
    ks.create_authority(authority, unprotected=True, now=NOW)
    token, record = ks.new_token(name="uav7", role="uav", now=NOW)
    assert ks.tokens().get(token.token_id) == record
    fleet = Fleet(authority)
    t = fleet.new_token("uav9", role="uav", now=NOW)
    assert fleet.token_record(t) is not None
    assert fleet.tokens.consume(t.token_id, lambda r: r.check_secret(t.secret), now=NOW).used
