"""CRLs, the never-older revocation store, FleetTrust and PolicyAuthorizer end to end."""

from __future__ import annotations

import datetime as dt

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from keyring_support import GRANTS, NOW

from skyseal.crypto import Family, Reason, Receiver, Rejected, Sender
from skyseal.keyring import (
    Authority,
    CertificateError,
    Fleet,
    FleetTrust,
    KeyringError,
    KeyringValueError,
    NodeIdentity,
    PolicyAuthorizer,
    PolicyStore,
    Revocation,
    RevocationError,
    RevocationList,
    RevocationReason,
    RevocationStore,
    RollbackError,
    parse_grants,
)
from skyseal.keyring._common import to_us


def test_crl_round_trip(authority: Authority, uav: NodeIdentity) -> None:
    cert = authority.issue(uav.request(), now=NOW)
    crl = authority.revocation_list(
        [Revocation(serial=cert.serial, revoked_at=NOW, reason=RevocationReason.KEY_COMPROMISE),
         Revocation(serial=99, revoked_at=NOW)],
        number=5, now=NOW,
    )
    for data in (crl.to_pem(), crl.to_der()):
        loaded = RevocationList.load(data, authority=authority.certificate)
        assert loaded.number == 5
        assert loaded.is_revoked(cert.serial)
        assert loaded.is_revoked(99)
        assert not loaded.is_revoked(cert.serial + 1)
        reasons = {e.serial: e.reason for e in loaded.entries}
        assert reasons == {cert.serial: RevocationReason.KEY_COMPROMISE,
                           99: RevocationReason.UNSPECIFIED}
        assert loaded.last_update == NOW
        assert loaded.is_current(NOW)
        assert not loaded.is_current(NOW + dt.timedelta(days=31))


def test_crl_of_pq_authority() -> None:
    authority = Authority.create(family=Family.PQ, now=NOW)
    crl = authority.revocation_list([Revocation(serial=7, revoked_at=NOW)], number=1, now=NOW)
    assert RevocationList.load(crl.to_pem(), authority=authority.certificate).is_revoked(7)


def test_crl_wrong_authority_and_tamper(authority: Authority,
                                        other_authority: Authority) -> None:
    crl = other_authority.revocation_list([], number=1, now=NOW)
    with pytest.raises(RevocationError, match="not issued by authority"):
        RevocationList.load(crl.to_der(), authority=authority.certificate)
    good = bytearray(authority.revocation_list([Revocation(serial=7, revoked_at=NOW)],
                                               number=1, now=NOW).to_der())
    i = bytes(good).index(b"\x02\x01\x07")  # the revoked serial INTEGER 7
    good[i + 2] = 8
    with pytest.raises(RevocationError, match="signature"):
        RevocationList.load(bytes(good), authority=authority.certificate)


def test_duplicate_serial_is_misuse(authority: Authority) -> None:
    entry = Revocation(serial=7, revoked_at=NOW)
    with pytest.raises(KeyringValueError):
        authority.revocation_list([entry, entry], number=1, now=NOW)
    with pytest.raises(KeyringValueError):
        authority.revocation_list([], number=0, now=NOW)


def test_store_never_goes_back(authority: Authority, other_authority: Authority) -> None:
    store = RevocationStore(authority.certificate)
    two = authority.revocation_list([Revocation(serial=7, revoked_at=NOW)], number=2, now=NOW)
    assert store.update(two.to_pem()) is True
    assert store.is_revoked(7)
    assert store.update(two) is False
    with pytest.raises(RollbackError, match="older"):
        store.update(authority.revocation_list([], number=1, now=NOW))
    with pytest.raises(RollbackError, match="conflicts"):
        store.update(authority.revocation_list([], number=2, now=NOW))
    assert store.is_revoked(7)  # the older, empty list did not un-revoke anything
    with pytest.raises(RevocationError, match="another authority"):
        store.update(other_authority.revocation_list([], number=9, now=NOW))


def test_trust_store_reads_current_crl(authority: Authority, uav: NodeIdentity) -> None:
    cert = authority.issue(uav.request(), now=NOW)
    trust = FleetTrust(authority.certificate, certificates=[cert])
    peer = trust.peer(uav.sender_id)
    assert peer is not None
    assert not peer.revoked
    assert peer.name == "uav1"
    assert trust.peer(b"\0" * 16) is None
    trust.update_revocations(
        authority.revocation_list([Revocation(serial=cert.serial, revoked_at=NOW)], number=1,
                                  now=NOW))
    revoked = trust.peer(uav.sender_id)
    assert revoked is not None
    assert revoked.revoked
    assert [p.revoked for p in trust.peers()] == [True]
    assert trust.certificate(uav.sender_id) == cert


def test_trust_store_refuses_foreign_certificates(authority: Authority,
                                                  other_authority: Authority,
                                                  uav: NodeIdentity) -> None:
    trust = FleetTrust(authority.certificate)
    with pytest.raises(CertificateError):
        trust.add(other_authority.issue(uav.request(), now=NOW))
    assert len(trust) == 0


def test_trust_keeps_expired_peers_for_the_receiver(authority: Authority,
                                                    uav: NodeIdentity) -> None:
    cert = authority.issue(uav.request(), validity=dt.timedelta(days=1), now=NOW)
    trust = FleetTrust(authority.certificate, certificates=[cert])
    peer = trust.peer(uav.sender_id)
    assert peer is not None
    assert peer.not_after_us == to_us(NOW + dt.timedelta(days=1))


def test_authorizer_reads_current_policy(authority: Authority) -> None:
    store = PolicyStore(authority.certificate)
    authorize = PolicyAuthorizer(store)
    fleet = Fleet(authority)
    gcs = fleet.enroll("gcs1", role="gcs").peer()
    assert authorize(gcs, "fleet/uav1/cmd/x") is False  # no policy: nothing allowed
    store.update(authority.sign_policy(parse_grants(GRANTS), serial=1, now=NOW))
    assert authorize(gcs, "fleet/uav1/cmd/x") is True
    assert authorize(gcs, "fleet//bad") is False  # never raises
    assert authorize.may_subscribe(gcs, "fleet/*/telemetry/**") is True
    store.update(authority.sign_policy((), serial=2, now=NOW))
    assert authorize(gcs, "fleet/uav1/cmd/x") is False


# --- with the real envelope receiver ---------------------------------------------------


class Clock:
    def __init__(self, when: dt.datetime) -> None:
        self.us = to_us(when)

    def __call__(self) -> int:
        return self.us


def test_envelopes_through_fleet_trust_and_policy(any_family: Family) -> None:
    """Accept, then NOT_AUTHORIZED after a policy change, then REVOKED after a revocation."""
    fleet = Fleet.create(family=any_family, now=NOW)
    fleet.set_policy(GRANTS, now=NOW)
    gcs = fleet.enroll("gcs1", role="gcs", now=NOW)
    uav = fleet.enroll("uav1", role="uav", now=NOW)
    clock = Clock(NOW + dt.timedelta(hours=1))
    suite = any_family.value
    recipients = fleet.policies.current.recipients(  # type: ignore[union-attr]  # a None here fails the test anyway
        "fleet/uav1/cmd/setpoint", fleet.trust.peers())
    assert [p.name for p in recipients] == ["uav1"]
    sender = Sender(gcs.signing_key, clock=clock, suite=suite,
                    recipients=[p.encryption_key for p in recipients if p.encryption_key])
    receiver = Receiver(trust=fleet.trust, authorize=fleet.authorizer, clock=clock,
                        decryption_key=uav.decryption_key, suites=[suite],
                        started_at_us=clock.us)

    def send() -> bytes:
        clock.us += 1000
        env = sender.seal(b"setpoint", keyexpr="fleet/uav1/cmd/setpoint")
        return receiver.open(env, keyexpr="fleet/uav1/cmd/setpoint").payload

    assert send() == b"setpoint"
    fleet.set_policy("[[grant]]\nrole = 'uav'\nsubscribe = ['fleet/${name}/cmd/**']\n")
    with pytest.raises(Rejected) as info:
        send()
    assert info.value.reason is Reason.NOT_AUTHORIZED
    fleet.set_policy(GRANTS)
    assert send() == b"setpoint"
    fleet.revoke("gcs1", reason=RevocationReason.KEY_COMPROMISE, now=NOW)
    with pytest.raises(Rejected) as info:
        send()
    assert info.value.reason is Reason.REVOKED


def test_expired_sender_is_expired_not_unknown() -> None:
    fleet = Fleet.create(now=NOW)
    fleet.set_policy(GRANTS, now=NOW)
    gcs = fleet.enroll("gcs1", role="gcs", validity=dt.timedelta(days=1), now=NOW)
    uav = fleet.enroll("uav1", role="uav", now=NOW)
    clock = Clock(NOW + dt.timedelta(days=2))
    sender = Sender(gcs.signing_key, clock=clock, recipients=[uav.decryption_key.public()])
    receiver = Receiver(trust=fleet.trust, authorize=fleet.authorizer, clock=clock,
                        decryption_key=uav.decryption_key, started_at_us=clock.us - 1)
    env = sender.seal(b"x", keyexpr="fleet/uav1/cmd/setpoint")
    with pytest.raises(Rejected) as info:
        receiver.open(env, keyexpr="fleet/uav1/cmd/setpoint")
    assert info.value.reason is Reason.EXPIRED


def test_fleet_revoke_unknown_is_misuse() -> None:
    with pytest.raises(KeyringValueError):
        Fleet.create(now=NOW).revoke("nobody")


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=400))
def test_garbage_crl_raises_keyring_error(data: bytes) -> None:
    with pytest.raises(KeyringError):
        RevocationList.load(data, authority=_AUTH)
    with pytest.raises(KeyringError):
        RevocationList.load(b"-----BEGIN X509 CRL-----\n" + data, authority=_AUTH)


_AUTH = Authority.create(now=NOW).certificate


def test_verify_with_foreign_crl_is_misuse(authority: Authority, other_authority: Authority,
                                           uav: NodeIdentity) -> None:
    cert = authority.issue(uav.request(), now=NOW)
    foreign = other_authority.revocation_list([Revocation(serial=cert.serial, revoked_at=NOW)],
                                              number=1, now=NOW)
    with pytest.raises(KeyringValueError):
        authority.certificate.verify(cert, now=NOW, revocations=foreign)
    own = authority.revocation_list([Revocation(serial=cert.serial, revoked_at=NOW)],
                                    number=1, now=NOW)
    assert authority.certificate.verify(cert, now=NOW, revocations=own).revoked
    with pytest.raises(KeyringValueError):
        FleetTrust(authority.certificate, revocations=RevocationStore(other_authority.certificate))
