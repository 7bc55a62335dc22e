"""Authority rotation in the on-disk keystore: rotate, learn on a node, retire."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import pytest
from keyring_support import NOW

from skyseal.keyring import (
    Authority,
    ForeignFileError,
    Keystore,
    KeystoreExistsError,
    NodeIdentity,
    RevocationReason,
)

WINDOW = dt.timedelta(days=7)


def _setup(tmp_path: Path) -> tuple[Keystore, Keystore, Authority, NodeIdentity]:
    ca = Keystore(tmp_path / "ca")
    old = Authority.create(now=NOW)
    ca.create_authority(old, unprotected=True, now=NOW)
    ca.publish_policy(old, (), now=NOW)
    gcs = NodeIdentity.generate("gcs1", role="gcs")
    cert, _ = ca.issue(old, gcs.request(), role="gcs", now=NOW)
    node = Keystore(tmp_path / "node")
    node.pin_authority(old.certificate)
    node.create_node(gcs.with_certificate(cert))
    node.import_revocations(ca.revocations())  # type: ignore[arg-type]  # create_authority writes one
    return ca, node, old, gcs.with_certificate(cert)


def test_rotate_learn_retire(tmp_path: Path) -> None:
    ca, node, old, gcs = _setup(tmp_path)
    new, transition = ca.rotate_authority(old, unprotected=True, window=WINDOW, now=NOW)
    assert ca.authority_certificate() == new.certificate
    assert ca.load_authority().certificate == new.certificate
    assert ca.transition() == transition
    assert (ca.authority_dir / "retiring" / "authority.key").is_file()
    crl, policy = ca.revocations(), ca.policy()
    assert crl is not None
    assert policy is not None
    assert (crl.authority, crl.number) == (new.certificate, 2)
    assert policy.serial == 2
    with pytest.raises(KeystoreExistsError, match="under way"):
        ca.rotate_authority(new, unprotected=True, now=NOW)

    uav = NodeIdentity.generate("uav1", role="uav")
    uav_cert, _ = ca.issue(new, uav.request(), role="uav", now=NOW)
    assert new.certificate.issued(uav_cert)
    served = ca.trust(now=NOW)  # the authority's view: both authorities' certificates
    assert served.peer(uav.sender_id) is not None
    assert gcs.certificate is not None
    assert served.peer(gcs.certificate.sender_id) is not None

    # the node pins only the old authority: the new CRL and certificate are refused until
    # it has learned the transition, then accepted, and kept across a reload
    with pytest.raises(ForeignFileError):
        node.add_peer(uav_cert)
    assert node.learn_transition(transition)
    assert not node.learn_transition(transition)
    assert node.import_revocations(crl)
    assert node.import_policy(policy)
    node.add_peer(uav_cert)
    trust = node.trust(now=NOW)
    assert trust.authority == new.certificate
    assert trust.peer(uav.sender_id) is not None
    assert node.load_node("gcs1").certificate == gcs.certificate

    # retire during the window: the new CRL lists the backward certificate; the key is gone
    retired = ca.retire_authority(new, now=NOW + dt.timedelta(days=1))
    assert retired is not None
    assert retired.is_revoked(transition.backward_serial)
    entry = next(e for e in retired.entries if e.serial == transition.backward_serial)
    assert entry.reason is RevocationReason.SUPERSEDED
    assert not (ca.authority_dir / "retiring" / "authority.key").exists()
    assert ca.transition() == transition  # still served, for nodes that were offline
    assert node.import_revocations(retired)
    assert node.trust(now=NOW).peer(gcs.certificate.sender_id) is None  # left out on load
    assert trust.update_revocations(retired)  # a running node: the old authority's peers
    gcs_peer = trust.peer(gcs.certificate.sender_id)  # are revoked at the next look-up
    assert gcs_peer is not None
    assert gcs_peer.revoked
    assert not node.trust(now=NOW).peer(uav.sender_id).revoked  # type: ignore[union-attr]  # known above


def test_node_refuses_a_transition_of_another_fleet(tmp_path: Path) -> None:
    _, node, _, _ = _setup(tmp_path)
    other = Authority.create(now=NOW)
    _, theirs = other.rotate(window=WINDOW, now=NOW)
    with pytest.raises(ForeignFileError, match="neither starts nor ends"):
        node.learn_transition(theirs)
    assert node.transition() is None


def test_the_authority_keystore_does_not_learn(tmp_path: Path) -> None:
    ca, _, old, _ = _setup(tmp_path)
    _, transition = old.rotate(window=WINDOW, now=NOW)
    with pytest.raises(Exception, match="rotate_authority"):
        ca.learn_transition(transition)
