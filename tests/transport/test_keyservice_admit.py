"""The key service's enrollment admission (``KeyService._admit``), without a Zenoh query.

Issue 10: junk requests (random token ids, or a known id with junk proofs)
spent the global and the per-token rate limits before the proof was checked,
so a flood refused the legitimate owner. Only a valid proof may spend them.
"""

from __future__ import annotations

import datetime as dt
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING

from skyseal.crypto import SigningKey
from skyseal.keyring import (
    Authority,
    DiskTokenBook,
    EnrollmentToken,
    Fleet,
    Keystore,
    NodeIdentity,
    TokenRecord,
)
from skyseal.transport import EnrollStatus, KeyService, KeyServiceEvent
from skyseal.transport._ksproto import KE_ENROLL, EnrollRequest, encode_request

if TYPE_CHECKING:
    from conftest import Net


def request(token: EnrollmentToken, *, key: SigningKey | None = None,
            nonce: bytes | None = None) -> tuple[str, bytes]:
    csr = NodeIdentity.generate("uav7", role="uav").request().to_der()
    payload = encode_request(token_id=token.token_id, proof_key=key or token.proof_key,
                             nonce=nonce or os.urandom(16), csr_der=csr)
    return f"{KE_ENROLL}/{token.id_hex}", payload


def junk_for(token: EnrollmentToken) -> tuple[str, bytes]:
    """A well-formed request for ``token``'s id with a proof by some other key."""
    return request(token, key=SigningKey.generate())


def test_junk_proofs_spend_neither_rate_limit(net: Net) -> None:
    fleet = Fleet.create(name="admit")
    token = fleet.new_token("uav7", role="uav")
    session, _ = net.listener()
    service = KeyService.from_fleet(session, fleet, token_burst=2, token_rate=0.0,
                                    enroll_burst=2, enroll_rate=0.0)
    for _ in range(50):  # far more than either burst
        assert service._admit(*junk_for(token)) == (EnrollStatus.REFUSED, token.token_id)
        stranger = EnrollmentToken(token_id=os.urandom(16), secret=os.urandom(32),
                                   authority_pin=token.authority_pin)
        assert service._admit(*request(stranger)) == (EnrollStatus.REFUSED,
                                                      stranger.token_id)
    counts = service.counters()
    assert counts["bad_proof"] == 50
    assert counts["unknown_token"] == 50
    # the owner's valid requests still have the whole per-token burst (2), then are limited
    verdicts = [service._admit(*request(token)) for _ in range(3)]
    assert [isinstance(v, EnrollRequest) for v in verdicts] == [True, True, False]
    assert verdicts[2] == (EnrollStatus.BUSY, token.token_id)


def test_a_replayed_valid_request_spends_nothing(net: Net) -> None:
    fleet = Fleet.create(name="admit")
    token = fleet.new_token("uav7", role="uav")
    session, _ = net.listener()
    service = KeyService.from_fleet(session, fleet, token_burst=2, token_rate=0.0)
    captured = request(token)
    assert isinstance(service._admit(*captured), EnrollRequest)
    for _ in range(10):
        assert service._admit(*captured) == (EnrollStatus.REFUSED, token.token_id)
    assert service.counters()["replayed"] == 10
    assert isinstance(service._admit(*request(token)), EnrollRequest)  # a fresh nonce: fine


def test_malformed_and_misaddressed_requests(net: Net) -> None:
    fleet = Fleet.create(name="admit")
    token = fleet.new_token("uav7", role="uav")
    other = fleet.new_token("uav8", role="uav")
    session, _ = net.listener()
    service = KeyService.from_fleet(session, fleet)
    for payload in (b"", b"junk", b"SKEQ\x02" + b"\x00" * 100, b"SKEQ\x01" + b"\x00" * 100):
        assert service._admit(f"{KE_ENROLL}/{token.id_hex}", payload) == (
            EnrollStatus.MALFORMED, None)
    _, payload = request(token)
    assert service._admit(f"{KE_ENROLL}/{other.id_hex}", payload) == (
        EnrollStatus.MALFORMED, None)
    assert service._admit(f"{KE_ENROLL}/xyz", payload) == (EnrollStatus.MALFORMED, None)


class CountingBook(DiskTokenBook):
    """A disk token book that counts record reads."""

    __slots__ = ("reads",)

    def __init__(self, directory: Path) -> None:
        super().__init__(directory)
        self.reads = 0

    def get(self, token_id: bytes) -> TokenRecord | None:
        self.reads += 1
        return super().get(token_id)


def test_no_disk_read_per_junk_request(tmp_path: Path, net: Net) -> None:
    ks = Keystore(tmp_path)
    authority = Authority.create(name="fleet-ca")
    ks.create_authority(authority, unprotected=True)
    token, _ = ks.new_token(name="uav7", role="uav")
    book = CountingBook(ks.authority_dir / "tokens")
    session, _ = net.listener()
    service = KeyService(session, authority.certificate, issuer=authority, tokens=book)
    assert service._admit(*junk_for(token)) == (EnrollStatus.REFUSED, token.token_id)
    first = book.reads
    assert first == 1  # the one record, read once
    # make the directory's stamp settle (an mtime in the last 2 s is not trusted)
    old = (dt.datetime.now(dt.UTC) - dt.timedelta(minutes=1)).timestamp()
    os.utime(book.directory, (old, old))
    for _ in range(20):
        service._admit(*junk_for(token))
        stranger = EnrollmentToken(token_id=os.urandom(16), secret=os.urandom(32),
                                   authority_pin=token.authority_pin)
        service._admit(*request(stranger))
    assert book.reads == first
    # a token made now (the directory changes) is found at once
    fresh, _ = ks.new_token(name="uav8", role="uav")
    assert isinstance(service._admit(*request(fresh)), EnrollRequest)


def test_a_record_of_the_first_format_is_refused_and_reported_once(
        tmp_path: Path, net: Net) -> None:
    ks = Keystore(tmp_path)
    authority = Authority.create(name="fleet-ca")
    ks.create_authority(authority, unprotected=True)
    token, _ = ks.new_token(name="uav7", role="uav")
    path = ks.authority_dir / "tokens" / f"{token.id_hex}.json"
    doc = json.loads(path.read_bytes())
    del doc["proof_public"]
    doc["verifier"] = "ab" * 32  # what the first format stored
    path.write_text(json.dumps(doc))
    events: list[KeyServiceEvent] = []
    session, _ = net.listener()
    service = KeyService(session, authority.certificate, issuer=authority, tokens=ks.tokens(),
                         on_event=events.append)
    for _ in range(3):
        assert service._admit(*request(token)) == (EnrollStatus.REFUSED, token.token_id)
    assert service.counters()["bad_record"] == 3
    errors = [e for e in events if e.kind == "error"]
    assert len(errors) == 1
    assert errors[0].token == token.id_hex
    assert "old format" in errors[0].detail
    assert "issue a new token" in errors[0].detail
