"""Authority rotation: cross-certificates, both anchors during the window, retirement."""

from __future__ import annotations

import datetime as dt

import pytest
from cryptography.hazmat.primitives.serialization import Encoding
from keyring_support import GRANTS, NOW

from skyseal.crypto import Family, Reason, Receiver, Rejected, Sender
from skyseal.keyring import (
    AnchoredPolicyStore,
    Authority,
    AuthorityTransition,
    CertificateError,
    Fleet,
    FleetTrust,
    KeyringValueError,
    NodeIdentity,
    PolicyAuthorizer,
    PolicyError,
    RevocationError,
    RevocationReason,
    RollbackError,
    TrustAnchors,
)
from skyseal.keyring._common import to_us
from skyseal.keyring._rotation import build_cross_certificate

WINDOW = dt.timedelta(days=7)
KEY = "fleet/uav1/cmd/setpoint"


class Clock:
    def __init__(self, when: dt.datetime) -> None:
        self.us = to_us(when)

    def __call__(self) -> int:
        return self.us


def _receiver(trust: FleetTrust, policies: AnchoredPolicyStore, node: NodeIdentity,
              clock: Clock) -> Receiver:
    return Receiver(trust=trust, authorize=PolicyAuthorizer(policies), clock=clock,
                    decryption_key=node.decryption_key, started_at_us=clock.us - 1)


def test_cross_certificates_verify_both_ways(any_family: Family) -> None:
    old = Authority.create(family=any_family, now=NOW)
    new, transition = old.rotate(window=WINDOW, now=NOW)
    assert new.certificate != old.certificate
    again = AuthorityTransition.from_pem(transition.to_pem())
    assert again == transition
    assert (again.old, again.new) == (old.certificate, new.certificate)
    assert again.retire_at == NOW + WINDOW
    assert again.forward.issuer == old.certificate.x509.subject


def test_forged_cross_certificate_is_refused() -> None:
    """A successor 'cross-signed' by a key that is not the pinned authority's is refused."""
    old = Authority.create(now=NOW)
    new, real = old.rotate(window=WINDOW, now=NOW)
    mallory = Authority.create(name=old.name, now=NOW)  # same name, another key
    with pytest.raises(KeyringValueError, match="not the issuing authority's key"):
        build_cross_certificate(issuer=old.certificate, issuer_key=mallory.signing_key,
                                subject=new.certificate, not_before=NOW,
                                not_after=NOW + WINDOW)
    # mallory's root carries the old authority's name: her forward certificate names the
    # old authority as issuer, but her key signed it
    evil = build_cross_certificate(issuer=mallory.certificate, issuer_key=mallory.signing_key,
                                   subject=new.certificate, not_before=NOW,
                                   not_after=NOW + WINDOW)
    assert evil.issuer == old.certificate.x509.subject
    with pytest.raises(CertificateError, match="not issued by"):
        AuthorityTransition(old=old.certificate, new=new.certificate, forward=evil,
                            backward=real.backward)
    bundle = evil.public_bytes(Encoding.PEM) + real.to_pem().split(b"-----END CERTIFICATE-----\n",
                                                                 1)[1]
    with pytest.raises(CertificateError, match="not issued by"):
        AuthorityTransition.from_pem(bundle)
    # and a whole transition from mallory to her successor: does not start at the pin
    _, theirs = mallory.rotate(window=WINDOW, now=NOW)
    anchors = TrustAnchors(old.certificate)
    with pytest.raises(CertificateError, match="neither starts nor ends"):
        anchors.learn(theirs)
    assert anchors.current == old.certificate
    # a tampered bundle (one byte of the forward signature) does not load
    pem = bytearray(real.to_pem())
    body_end = pem.index(b"-----END CERTIFICATE-----")
    pem[body_end - 5] = ord("A") if pem[body_end - 5] != ord("A") else ord("B")
    with pytest.raises(CertificateError):
        AuthorityTransition.from_pem(bytes(pem))


def test_fleet_keeps_talking_across_the_window() -> None:
    """Nodes of the old authority and of the new one open each other's envelopes."""
    fleet = Fleet.create(now=NOW)
    fleet.set_policy(GRANTS, now=NOW)
    old_root = fleet.authority.certificate
    gcs = fleet.enroll("gcs1", role="gcs", now=NOW)  # under the old authority
    transition = fleet.rotate_authority(window=WINDOW, now=NOW + dt.timedelta(hours=1))
    uav = fleet.enroll("uav1", role="uav", now=NOW + dt.timedelta(hours=1))  # under the new
    assert uav.certificate is not None
    assert gcs.certificate is not None
    assert transition.new.issued(uav.certificate)
    assert old_root.issued(gcs.certificate)

    # uav1 pins only the NEW authority; it learns the transition (backward) and the CRL/policy
    uav_trust = FleetTrust(transition.new)
    uav_pol = AnchoredPolicyStore(uav_trust.anchors)
    uav_trust.learn_transition(transition)
    assert uav_trust.update_revocations(fleet.trust.revocations.current.to_der())  # type: ignore[union-attr]  # set by create
    assert uav_pol.update(fleet.policies.current.to_bytes())  # type: ignore[union-attr]  # set above
    uav_trust.add(gcs.certificate, now=NOW + dt.timedelta(hours=2))

    # gcs1 pins only the OLD authority and has the old policy; it learns the transition
    gcs_trust = FleetTrust(old_root)
    gcs_pol = AnchoredPolicyStore(gcs_trust.anchors)
    with pytest.raises(PolicyError):  # the new authority's policy: unknown signer before
        gcs_pol.update(fleet.policies.current.to_bytes())  # type: ignore[union-attr]  # set above
    with pytest.raises(CertificateError):
        gcs_trust.add(uav.certificate)
    assert gcs_trust.learn_transition(transition)
    assert not gcs_trust.learn_transition(transition)
    assert gcs_trust.authority == transition.new
    assert gcs_pol.update(fleet.policies.current.to_bytes())  # type: ignore[union-attr]  # set above
    gcs_trust.add(uav.certificate)

    clock = Clock(NOW + dt.timedelta(hours=3))
    to_uav = Sender(gcs.signing_key, clock=clock, recipients=[uav.decryption_key.public()])
    rx_uav = _receiver(uav_trust, uav_pol, uav, clock)
    env = to_uav.seal(b"setpoint", keyexpr=KEY)
    assert rx_uav.open(env, keyexpr=KEY).payload == b"setpoint"

    telemetry = "fleet/uav1/telemetry/pos"
    to_gcs = Sender(uav.signing_key, clock=clock, recipients=[gcs.decryption_key.public()])
    rx_gcs = _receiver(gcs_trust, gcs_pol, gcs, clock)
    assert rx_gcs.open(to_gcs.seal(b"pos", keyexpr=telemetry), keyexpr=telemetry).payload \
        == b"pos"

    # after the window: the old authority's node is EXPIRED at the new-pinned receiver ...
    clock.us = to_us(transition.retire_at) + 1_000_000
    rx_uav = _receiver(uav_trust, uav_pol, uav, clock)
    with pytest.raises(Rejected) as info:
        rx_uav.open(to_uav.seal(b"setpoint", keyexpr=KEY), keyexpr=KEY)
    assert info.value.reason is Reason.EXPIRED
    # ... and no certificate of it is added any more; the new one's still are
    with pytest.raises(CertificateError, match="retired"):
        FleetTrust(transition.new, transition=transition).add(
            gcs.certificate, now=transition.retire_at + dt.timedelta(seconds=1))
    late = FleetTrust(old_root, transition=transition)
    late.add(uav.certificate, now=transition.retire_at + dt.timedelta(days=1))


def test_early_retirement_by_the_new_crl() -> None:
    """The new authority's CRL listing the backward certificate retires the old one at once."""
    fleet = Fleet.create(now=NOW)
    fleet.set_policy(GRANTS, now=NOW)
    gcs = fleet.enroll("gcs1", role="gcs", now=NOW)
    transition = fleet.rotate_authority(window=WINDOW, now=NOW)
    uav = fleet.enroll("uav1", role="uav", now=NOW)
    clock = Clock(NOW + dt.timedelta(hours=1))
    sender = Sender(gcs.signing_key, clock=clock, recipients=[uav.decryption_key.public()])
    receiver = Receiver(trust=fleet.trust, authorize=fleet.authorizer, clock=clock,
                        decryption_key=uav.decryption_key, started_at_us=clock.us - 1)
    clock.us += 1000
    assert receiver.open(sender.seal(b"a", keyexpr=KEY), keyexpr=KEY).payload == b"a"
    crl = fleet.retire_authority(now=NOW + dt.timedelta(hours=1))
    assert crl.is_revoked(transition.backward_serial)
    assert crl.authority == transition.new
    assert fleet.trust.anchors.old_retired()
    clock.us += 1000
    with pytest.raises(Rejected) as info:
        receiver.open(sender.seal(b"b", keyexpr=KEY), keyexpr=KEY)
    assert info.value.reason is Reason.REVOKED
    with pytest.raises(CertificateError, match="retired"):
        fleet.trust.add(gcs.certificate, now=NOW)
    assert fleet.trust.peer(uav.sender_id) is not None
    assert not fleet.trust.peer(uav.sender_id).revoked  # type: ignore[union-attr]  # just checked


def test_old_authority_cannot_push_documents_to_a_node_that_moved() -> None:
    """A stolen old key signs a policy and a CRL: a node that knows the rotation refuses both."""
    old = Authority.create(now=NOW)
    new, transition = old.rotate(window=WINDOW, now=NOW)
    trust = FleetTrust(old.certificate, transition=transition)
    policies = AnchoredPolicyStore(trust.anchors)
    with pytest.raises(PolicyError, match="another authority"):
        policies.update(old.sign_policy([], serial=99, now=NOW).to_bytes())
    with pytest.raises(RevocationError):
        trust.update_revocations(old.revocation_list((), number=99, now=NOW).to_der())
    assert trust.update_revocations(new.revocation_list((), number=2, now=NOW).to_der())
    assert policies.update(new.sign_policy([], serial=2, now=NOW))


def test_serials_continue_across_the_rotation() -> None:
    """The old authority's last CRL stays the floor: the new one's must be numbered above it."""
    old = Authority.create(now=NOW)
    first = old.revocation_list((), number=5, now=NOW)
    trust = FleetTrust(old.certificate, revocations=first)
    new, transition = old.rotate(window=WINDOW, now=NOW)
    trust.learn_transition(transition)
    with pytest.raises(RollbackError):
        trust.update_revocations(new.revocation_list((), number=4, now=NOW))
    assert trust.update_revocations(new.revocation_list((), number=6, now=NOW))


def test_second_rotation_and_rotation_back() -> None:
    a = Authority.create(now=NOW)
    b, ab = a.rotate(window=WINDOW, now=NOW)
    c, bc = b.rotate(window=WINDOW, now=NOW)
    anchors = TrustAnchors(a.certificate, transition=ab)
    with pytest.raises(CertificateError, match="leads back"):
        anchors.learn(AuthorityTransition.sign(b.certificate, b.signing_key, a.certificate,
                                               a.signing_key, window=WINDOW, now=NOW))
    assert anchors.learn(bc)
    assert anchors.current == c.certificate
    assert anchors.known() == (c.certificate, b.certificate)  # a is gone with the 1st rotation
    with pytest.raises(CertificateError, match="neither starts nor ends"):
        TrustAnchors(a.certificate).learn(bc)  # a node two rotations behind: re-pin it


def test_revocation_reason_is_superseded() -> None:
    fleet = Fleet.create(now=NOW)
    transition = fleet.rotate_authority(window=WINDOW, now=NOW)
    crl = fleet.retire_authority(now=NOW)
    entry = next(e for e in crl.entries if e.serial == transition.backward_serial)
    assert entry.reason is RevocationReason.SUPERSEDED
