"""Enrollment over real Zenoh sessions: success, reuse, wrong/expired tokens, rogue services."""

from __future__ import annotations

import dataclasses
import datetime as dt
import hashlib
import json
import os
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from skyseal.crypto import SigningKey
from skyseal.keyring import (
    Authority,
    EnrollmentToken,
    Fleet,
    Keystore,
    MemoryTokenBook,
    NodeIdentity,
    new_token,
    parse_grants,
)
from skyseal.transport import (
    BadReplyError,
    EnrollmentRefusedError,
    EnrollStatus,
    KeyService,
    KeyServiceEvent,
    NoReplyError,
    PinMismatchError,
    Query,
    Session,
    enroll,
)
from skyseal.transport._ksproto import (
    KE_ENROLL,
    decode_reply,
    encode_reply,
    encode_request,
    iter_replies,
)

if TYPE_CHECKING:
    from conftest import Net

GRANTS = '[[grant]]\nrole = "uav"\nsubscribe = ["fleet/${name}/cmd/**"]\n'
PAST = dt.datetime.now(dt.UTC) - dt.timedelta(hours=1)


def wait_for(predicate: Callable[[], object], timeout: float = 3.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() >= deadline:
            raise AssertionError(f"not true within {timeout} s")
        time.sleep(0.005)


OUR_THREADS = ("skyseal-ks-", "skyseal-trustsync")


@pytest.fixture(autouse=True)
def no_threads_left() -> Iterator[None]:
    """Every KeyService and TrustSync a test starts has stopped its threads when it ends."""
    yield
    wait_for(lambda: not [t for t in threading.enumerate() if t.name.startswith(OUR_THREADS)],
             timeout=5.0)


@dataclasses.dataclass
class Setup:
    fleet: Fleet
    service_session: Session
    node_session: Session
    endpoint: str
    events: list[KeyServiceEvent]


@pytest.fixture
def setup(net: Net) -> Setup:
    fleet = Fleet.create(name="enroll-test")
    fleet.set_policy(GRANTS)
    fleet.revoke(fleet.enroll("old1", role="uav"))  # a CRL with one entry
    service_session, endpoint = net.listener()
    return Setup(fleet, service_session, net.connector(endpoint, mode="client"), endpoint, [])


@pytest.fixture
def service(setup: Setup) -> Iterator[KeyService]:
    with KeyService.from_fleet(setup.service_session, setup.fleet,
                               on_event=setup.events.append) as ks:
        yield ks


def ask(session: Session, token: EnrollmentToken, identity: NodeIdentity, *,
        proof_key: SigningKey | None = None) -> list[EnrollStatus]:
    """One raw enrollment query; the statuses of the replies."""
    request = encode_request(token_id=token.token_id, proof_key=proof_key or token.proof_key,
                             nonce=os.urandom(16), csr_der=identity.request().to_der())
    replies = iter_replies(session, f"{KE_ENROLL}/{token.id_hex}", payload=request,
                           timeout=2.0)
    return [decode_reply(r).status for r in replies]


def wrong_secret(token: EnrollmentToken) -> EnrollmentToken:
    return dataclasses.replace(token, secret=os.urandom(32))


def probe(fleet: Fleet) -> EnrollmentToken:
    """A token no service knows: every enrolling service answers it REFUSED."""
    return new_token(name="probe", role="uav", authority=fleet.authority.certificate)[0]


def wait_services(session: Session, fleet: Fleet, n: int = 1) -> None:
    """Wait until ``n`` enrolling services answer ``session`` (declarations propagate)."""
    who = NodeIdentity.generate("probe", role="uav")
    wait_for(lambda: len(ask(session, probe(fleet), who)) >= n)


# --- success ----------------------------------------------------------------------------


def test_enrollment_end_to_end_with_keystores(tmp_path: Path, net: Net) -> None:
    """Authority keystore on the ground, node keystore on the drone, Zenoh in between."""
    ground = Keystore(tmp_path / "ground")
    authority = Authority.create(name="fleet-ca")
    ground.create_authority(authority, unprotected=True)
    ground.publish_policy(authority, parse_grants(GRANTS))
    token, record = ground.new_token(name="uav7", role="uav")
    text = token.to_string()

    service_session, endpoint = net.listener()
    node_session = net.connector(endpoint, mode="client")
    events: list[KeyServiceEvent] = []
    with KeyService.from_keystore(service_session, ground, on_event=events.append) as service:
        # --- on the drone: keys made here, only the token string came from the ground
        drone = Keystore(tmp_path / "drone")
        identity = NodeIdentity.generate("uav7", role="uav")
        drone.create_node(identity)
        result = enroll(node_session, identity, EnrollmentToken.parse(text), timeout=5.0)
        path = result.save(drone)
        assert service.counters()["enrolled"] == 1

    cert = result.certificate
    assert path == drone.node_dir("uav7") / "node.crt"
    assert (cert.name, cert.role) == ("uav7", "uav")
    assert cert.verify_key == identity.signing_key.public()  # the node's own keys
    assert cert.encryption_key == identity.decryption_key.public()
    loaded = drone.load_node("uav7")
    assert loaded.certificate == cert
    assert drone.trusted_authority() == authority.certificate
    assert result.revocations is not None
    revocations = drone.revocations()
    assert revocations is not None
    assert revocations.number == result.revocations.number
    # the authority's private key never reached the drone; nothing private left it
    assert not drone.authority_dir.exists()
    drone_files = b"".join(p.read_bytes() for p in drone.root.rglob("*") if p.is_file())
    assert b"PRIVATE KEY" not in drone_files.replace(
        (drone.node_dir("uav7") / "signing.key").read_bytes(), b"").replace(
        (drone.node_dir("uav7") / "encryption.key").read_bytes(), b"")
    # on the ground: recorded, token used
    assert [c.serial for c in ground.issued()] == [cert.serial]
    stored = ground.tokens().get(record.token_id)
    assert stored is not None
    assert stored.used
    assert [e.kind for e in events] == ["enrolled"]
    assert events[0].name == "uav7"


def test_enrollment_brings_policy_and_crl(setup: Setup, service: KeyService) -> None:
    token = setup.fleet.new_token("uav7", role="uav")
    identity = NodeIdentity.generate("uav7", role="uav")
    result = enroll(setup.node_session, identity, token, timeout=5.0)
    assert result.identity.certificate == result.certificate
    assert result.authority == setup.fleet.authority.certificate
    assert result.policy is not None
    assert result.policy.serial == 1
    assert result.revocations is not None
    assert result.revocations.number == 1
    assert result.certificate in service.certificates()


@pytest.mark.parametrize("family", ["p256", "pq"])
def test_enrollment_other_families(setup: Setup, service: KeyService, family: str) -> None:
    token = setup.fleet.new_token("uav7", role="uav")
    identity = NodeIdentity.generate("uav7", role="uav", family=family)
    assert enroll(setup.node_session, identity, token, timeout=5.0).certificate.family.value \
        == family


# --- refusals -----------------------------------------------------------------------------


def test_token_reuse_is_refused_but_a_retry_of_the_same_node_gets_its_certificate(
        setup: Setup, service: KeyService) -> None:
    token = setup.fleet.new_token("uav7", role="uav")
    first = NodeIdentity.generate("uav7", role="uav")
    cert = enroll(setup.node_session, first, token, timeout=5.0).certificate
    # the same node again (its reply was lost, say): same certificate, not a new one
    again = enroll(setup.node_session, first, token, timeout=5.0).certificate
    assert again == cert
    assert service.counters()["resent"] == 1
    # anyone else with the same token: refused
    second = NodeIdentity.generate("uav7", role="uav")
    with pytest.raises(EnrollmentRefusedError, match="already used") as info:
        enroll(setup.node_session, second, token, timeout=5.0)
    assert info.value.status is EnrollStatus.USED
    assert service.counters()["enrolled"] == 1
    assert [e.kind for e in setup.events] == ["enrolled", "resent", "refused"]


def test_wrong_token_is_refused_counted_and_does_not_burn_the_real_one(
        setup: Setup, service: KeyService) -> None:
    token = setup.fleet.new_token("uav7", role="uav")
    identity = NodeIdentity.generate("uav7", role="uav")
    with pytest.raises(EnrollmentRefusedError, match="refused the token") as info:
        enroll(setup.node_session, identity, wrong_secret(token), timeout=5.0)
    assert info.value.status is EnrollStatus.REFUSED
    counts = service.counters()
    assert counts["bad_proof"] == 1
    assert counts["refused_refused"] == 1
    record = setup.fleet.token_record(token)
    assert record is not None
    assert not record.used  # a failed proof does not burn the token
    assert enroll(setup.node_session, identity, token, timeout=5.0).certificate.name == "uav7"


def test_unknown_token_is_refused(setup: Setup, service: KeyService) -> None:
    token, _ = new_token(name="uav7", role="uav", authority=setup.fleet.authority.certificate)
    identity = NodeIdentity.generate("uav7", role="uav")
    with pytest.raises(EnrollmentRefusedError) as info:
        enroll(setup.node_session, identity, token, timeout=5.0)
    assert info.value.status is EnrollStatus.REFUSED
    assert service.counters()["unknown_token"] == 1


def test_valid_requests_are_rate_limited_per_token_and_globally(setup: Setup, net: Net) -> None:
    fleet = setup.fleet
    token = fleet.new_token("uav7", role="uav")
    identity = NodeIdentity.generate("uav7", role="uav")
    with KeyService.from_fleet(setup.service_session, fleet, token_burst=3, token_rate=0.01,
                               enroll_burst=6, enroll_rate=0.01) as service:
        wait_services(setup.node_session, fleet)
        # one holder's requests: the first enrolls, retries get the certificate again, then busy
        statuses = [ask(setup.node_session, token, identity)[0] for _ in range(4)]
        assert statuses == [EnrollStatus.OK] * 3 + [EnrollStatus.BUSY]
        # global: other tokens drain the shared bucket (3 spent so far, 6 in all)
        others = [fleet.new_token(f"uav{i}", role="uav") for i in range(4)]
        got = [ask(setup.node_session, t, NodeIdentity.generate(f"uav{i}", role="uav"))[0]
               for i, t in enumerate(others)]
        assert got == [EnrollStatus.OK] * 3 + [EnrollStatus.BUSY]
        counts = service.counters()
        assert counts["enrolled"] == 4
        assert counts["refused_busy"] == 2
        # the node side keeps retrying while busy, then reports it
        with pytest.raises(EnrollmentRefusedError, match="rate limiting") as info:
            enroll(setup.node_session, NodeIdentity.generate("uav3", role="uav"), others[3],
                   timeout=0.5)
        assert info.value.status is EnrollStatus.BUSY


def test_expired_token_is_refused(setup: Setup, service: KeyService) -> None:
    token = setup.fleet.new_token("uav7", role="uav", ttl=dt.timedelta(minutes=10), now=PAST)
    identity = NodeIdentity.generate("uav7", role="uav")
    with pytest.raises(EnrollmentRefusedError, match="expired") as info:
        enroll(setup.node_session, identity, token, timeout=5.0)
    assert info.value.status is EnrollStatus.EXPIRED


def test_request_for_another_name_or_role_is_refused(setup: Setup, service: KeyService) -> None:
    token = setup.fleet.new_token("uav7", role="uav")
    for name, role in (("uav8", "uav"), ("uav7", "gcs")):
        with pytest.raises(EnrollmentRefusedError, match="another node name or role") as info:
            enroll(setup.node_session, NodeIdentity.generate(name, role=role), token,
                   timeout=5.0)
        assert info.value.status is EnrollStatus.MISMATCH
    assert enroll(setup.node_session, NodeIdentity.generate("uav7", role="uav"), token,
                  timeout=5.0).certificate.name == "uav7"


def test_a_token_cannot_enroll_a_second_identity_for_a_live_name(
        setup: Setup, service: KeyService) -> None:
    """A token made before the name was certified (by `keys issue`) enrolls nothing more."""
    token = setup.fleet.new_token("uav7", role="uav")
    meanwhile = setup.fleet.enroll("uav7", role="uav")
    assert meanwhile.certificate is not None
    service.add_certificate(meanwhile.certificate)
    impostor = NodeIdentity.generate("uav7", role="uav")
    with pytest.raises(EnrollmentRefusedError, match="already has a valid certificate") as info:
        enroll(setup.node_session, impostor, token, timeout=5.0)
    assert info.value.status is EnrollStatus.MISMATCH
    refused = [e for e in setup.events if e.kind == "refused"]
    assert refused[-1].detail.startswith("the name has a valid certificate (serial ")
    assert service.counters().get("enrolled", 0) == 0
    # once that certificate is revoked, the (unburned) token enrolls the node
    service.update_crl(setup.fleet.revoke(meanwhile.certificate))
    assert enroll(setup.node_session, impostor, token, timeout=5.0).certificate.name == "uav7"


def test_malformed_requests(setup: Setup, service: KeyService) -> None:
    token = setup.fleet.new_token("uav7", role="uav")
    identity = NodeIdentity.generate("uav7", role="uav")
    wait_services(setup.node_session, setup.fleet)
    for payload in (b"", b"junk", b"SKEQ\x01" + b"\x00" * 100):
        replies = list(iter_replies(setup.node_session, f"{KE_ENROLL}/{token.id_hex}",
                                    payload=payload, timeout=2.0))
        assert [decode_reply(r).status for r in replies] == [EnrollStatus.MALFORMED]
    # a request for one token id sent to another id's key
    other = setup.fleet.new_token("uav8", role="uav")
    request = encode_request(token_id=token.token_id, proof_key=token.proof_key,
                             nonce=os.urandom(16), csr_der=identity.request().to_der())
    replies = list(iter_replies(setup.node_session, f"{KE_ENROLL}/{other.id_hex}",
                                payload=request, timeout=2.0))
    assert [decode_reply(r).status for r in replies] == [EnrollStatus.MALFORMED]


def test_no_service_is_no_reply(setup: Setup) -> None:
    token = setup.fleet.new_token("uav7", role="uav")
    started = time.monotonic()
    with pytest.raises(NoReplyError, match="no key service answered"):
        enroll(setup.node_session, NodeIdentity.generate("uav7", role="uav"), token,
               timeout=0.5)
    assert time.monotonic() - started < 2.0


# --- rogue services -------------------------------------------------------------------------


def rogue_service(session: Session, token: EnrollmentToken | None,
                  fleet: Fleet) -> KeyService:
    """A key service of another authority; with ``token``, it even knows the token's record."""
    rogue = Authority.create(name=fleet.authority.name)  # the same name: only keys differ
    book = MemoryTokenBook()
    if token is not None:
        record = fleet.token_record(token)
        assert record is not None
        book.add(record)
    return KeyService(session, rogue.certificate, issuer=rogue, tokens=book)


def test_pin_mismatch_is_detected(setup: Setup, net: Net) -> None:
    token = setup.fleet.new_token("uav7", role="uav")
    rogue_session = net.connector(setup.endpoint, mode="client")
    with rogue_service(rogue_session, token, setup.fleet), \
            pytest.raises(PinMismatchError, match="not the one the token pins"):
        enroll(setup.node_session, NodeIdentity.generate("uav7", role="uav"), token,
               timeout=5.0)


def test_rogue_services_cannot_hide_the_real_one(setup: Setup, net: Net) -> None:
    fleet = setup.fleet
    token = fleet.new_token("uav7", role="uav")
    s1 = net.connector(setup.endpoint, mode="client")
    s2 = net.connector(setup.endpoint, mode="client")
    s3 = net.connector(setup.endpoint, mode="client")
    forged = encode_reply(authority_key=SigningKey.generate(), request=b"guess",
                          cert_der=b"\x30\x00",
                          authority_der=fleet.authority.certificate.to_der(), policy=b"",
                          crl_der=b"")  # the right pin, but not the authority's signature

    def fake_ok(q: Query) -> None:
        q.reply(forged)

    s3.serve(f"{KE_ENROLL}/*", fake_ok)
    with rogue_service(s1, token, fleet), rogue_service(s2, None, fleet), \
            KeyService.from_fleet(setup.service_session, fleet):
        identity = NodeIdentity.generate("uav7", role="uav")
        wait_services(setup.node_session, fleet, n=4)
        result = enroll(setup.node_session, identity, token, timeout=5.0)
        assert result.authority == fleet.authority.certificate
        fleet.authority.certificate.verify(result.certificate)


def test_a_reply_signed_for_another_request_is_refused(setup: Setup, net: Net) -> None:
    fleet = setup.fleet
    token = fleet.new_token("uav7", role="uav")
    identity = NodeIdentity.generate("uav7", role="uav")
    # a genuine OK reply, captured from an earlier exchange with a sibling token
    sibling = fleet.new_token("uav7", role="uav")
    with KeyService.from_fleet(setup.service_session, fleet):
        request = encode_request(token_id=sibling.token_id, proof_key=sibling.proof_key,
                                 nonce=os.urandom(16), csr_der=identity.request().to_der())
        wait_services(setup.node_session, fleet)
        captured = next(iter_replies(setup.node_session, f"{KE_ENROLL}/{sibling.id_hex}",
                                     payload=request, timeout=2.0))
    assert decode_reply(captured).status is EnrollStatus.OK
    replayer = net.connector(setup.endpoint, mode="client")
    replayer.serve(f"{KE_ENROLL}/*", lambda q: q.reply(captured))
    wait_for(lambda: ask(setup.node_session, token, identity) != [])
    with pytest.raises(BadReplyError, match="authentication"):
        enroll(setup.node_session, identity, token, timeout=5.0)
    record = fleet.token_record(token)
    assert record is not None
    assert not record.used


# --- issue 10: a token record cannot enroll; junk cannot refuse an enrollment ---------------


def test_the_token_record_alone_cannot_enroll(tmp_path: Path, net: Net) -> None:
    """Whoever reads ``tokens/<id>.json`` (but not the token) makes no valid proof."""
    ground = Keystore(tmp_path / "ground")
    authority = Authority.create(name="fleet-ca")
    ground.create_authority(authority, unprotected=True)
    token, _ = ground.new_token(name="uav7", role="uav")
    doc = json.loads((ground.authority_dir / "tokens" / f"{token.id_hex}.json").read_bytes())
    service_session, endpoint = net.listener()
    node_session = net.connector(endpoint, mode="client")
    identity = NodeIdentity.generate("uav7", role="uav")
    with KeyService.from_keystore(service_session, ground) as service:
        wait_for(lambda: ask(node_session, token, identity,
                             proof_key=SigningKey.generate()) != [])
        # every key a reader of the record could make from its bytes, used as a proof key
        candidates = [bytes.fromhex(v) for v in doc.values()
                      if isinstance(v, str) and len(v) == 64]
        assert candidates  # the public proof key at least
        forgers = [SigningKey(Ed25519PrivateKey.from_private_bytes(c)) for c in candidates]
        forgers += [SigningKey(Ed25519PrivateKey.from_private_bytes(
            hashlib.sha256(token.token_id + c).digest())) for c in candidates]
        before = service.counters()["bad_proof"]
        for forger in forgers:
            assert ask(node_session, token, identity, proof_key=forger) == [
                EnrollStatus.REFUSED]
        assert service.counters()["bad_proof"] - before == len(forgers)
        stored = ground.tokens().get(token.token_id)
        assert stored is not None
        assert not stored.used
        # the token itself enrolls
        assert enroll(node_session, identity, token, timeout=5.0).certificate.name == "uav7"


def test_a_record_of_the_first_format_is_refused_with_the_fix(tmp_path: Path, net: Net) -> None:
    ground = Keystore(tmp_path / "ground")
    authority = Authority.create(name="fleet-ca")
    ground.create_authority(authority, unprotected=True)
    token, _ = ground.new_token(name="uav7", role="uav")
    path = ground.authority_dir / "tokens" / f"{token.id_hex}.json"
    doc = json.loads(path.read_bytes())
    del doc["proof_public"]
    doc["verifier"] = "00" * 32
    path.write_text(json.dumps(doc))
    service_session, endpoint = net.listener()
    node_session = net.connector(endpoint, mode="client")
    events: list[KeyServiceEvent] = []
    with KeyService.from_keystore(service_session, ground, on_event=events.append) as service:
        with pytest.raises(EnrollmentRefusedError) as info:
            enroll(node_session, NodeIdentity.generate("uav7", role="uav"), token, timeout=5.0)
        assert info.value.status is EnrollStatus.REFUSED
        assert service.counters()["bad_record"] >= 1
    assert [e.detail for e in events if e.kind == "error"] == [
        f"enrollment token record {token.id_hex} has the old format (a verifier from which "
        "proofs could be made: the record is as good as the token); it is refused: delete "
        "it and issue a new token (skyseal keys enroll-token)"]


def test_a_token_made_while_the_service_runs_enrolls_at_once(tmp_path: Path, net: Net) -> None:
    ground = Keystore(tmp_path / "ground")
    authority = Authority.create(name="fleet-ca")
    ground.create_authority(authority, unprotected=True)
    ground.new_token(name="uav1", role="uav")
    service_session, endpoint = net.listener()
    node_session = net.connector(endpoint, mode="client")
    with KeyService.from_keystore(service_session, ground):
        probe_token = new_token(name="probe", role="uav", authority=authority.certificate)[0]
        wait_for(lambda: ask(node_session, probe_token,
                             NodeIdentity.generate("probe", role="uav")) != [])
        for name in ("uav7", "uav8"):
            token, _ = ground.new_token(name=name, role="uav")
            identity = NodeIdentity.generate(name, role="uav")
            assert enroll(node_session, identity, token, timeout=5.0).certificate.name == name


def test_junk_proofs_for_a_token_do_not_spend_its_bucket(setup: Setup, net: Net) -> None:
    """Issue 10: ~2 junk requests/s with a known token id emptied its bucket (burst 3)."""
    fleet = setup.fleet
    token = fleet.new_token("uav7", role="uav")
    identity = NodeIdentity.generate("uav7", role="uav")
    with KeyService.from_fleet(setup.service_session, fleet, token_burst=1, token_rate=0.0,
                               enroll_burst=1, enroll_rate=0.0) as service:
        wait_services(setup.node_session, fleet)
        stranger = SigningKey.generate()
        for _ in range(5):
            assert ask(setup.node_session, token, identity, proof_key=stranger) == [
                EnrollStatus.REFUSED]
        assert service.counters()["bad_proof"] == 5
        assert ask(setup.node_session, token, identity) == [EnrollStatus.OK]
        assert ask(setup.node_session, token, identity) == [EnrollStatus.BUSY]  # burst 1 spent
        assert service.counters()["enrolled"] == 1


class Flood:
    """Junk enrollment requests from a thread of their own, as fast as they are answered.

    Random token ids, and ``known``'s id with proofs by a stranger's key; bounded
    in count and time, it stops by itself.
    """

    def __init__(self, session: Session, known: EnrollmentToken, *, limit: int = 50_000,
                 seconds: float = 30.0) -> None:
        self.session, self.known = session, known
        self.limit, self.seconds = limit, seconds
        self.sent = 0
        self.statuses: Counter[EnrollStatus] = Counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="junk-flood", daemon=True)
        csr = NodeIdentity.generate("uav7", role="uav").request().to_der()
        stranger = SigningKey.generate()
        self._payloads: list[tuple[str, bytes]] = []
        for i in range(64):
            tid = known.token_id if i % 2 else os.urandom(16)
            self._payloads.append((f"{KE_ENROLL}/{tid.hex()}", encode_request(
                token_id=tid, proof_key=stranger, nonce=os.urandom(16), csr_der=csr)))

    def __enter__(self) -> Flood:
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=10.0)

    def _run(self) -> None:
        deadline = time.monotonic() + self.seconds
        while not self._stop.is_set() and self.sent < self.limit \
                and time.monotonic() < deadline:
            selector, payload = self._payloads[self.sent % len(self._payloads)]
            for data in iter_replies(self.session, selector, payload=payload, timeout=1.0):
                self.statuses[decode_reply(data).status] += 1
            self.sent += 1


def test_a_junk_flood_does_not_refuse_a_legitimate_enrollment(setup: Setup, net: Net,
                                                              service: KeyService) -> None:
    """Issue 10: junk at far more than the buckets (5/s, burst 10; per token 0.2/s, burst 3)
    spent them before the proof was checked, and the owner's enrollment timed out."""
    token = setup.fleet.new_token("uav7", role="uav")
    attacker = net.connector(setup.endpoint, mode="client")  # an uncredentialed client
    wait_services(attacker, setup.fleet)
    with Flood(attacker, token) as flood:
        # well past every burst before the owner asks, and still flooding while it does
        wait_for(lambda: flood.sent >= 600, timeout=15.0)
        identity = NodeIdentity.generate("uav7", role="uav")
        result = enroll(setup.node_session, identity, token, timeout=5.0)
        junk_during = flood.sent
    assert result.certificate.name == "uav7"
    counts = service.counters()
    assert counts["enrolled"] == 1
    assert counts["bad_proof"] >= 300
    assert counts["unknown_token"] >= 300
    assert junk_during >= 600
    assert set(flood.statuses) == {EnrollStatus.REFUSED}  # junk is refused, never "busy"
