"""Authority rotation over Zenoh: the key service serves the transition, a node learns it."""

from __future__ import annotations

import datetime as dt
import time
from collections.abc import Callable

from conftest import GRANTS, Net

from skyseal.keyring import AnchoredPolicyStore, Fleet, FleetTrust
from skyseal.transport import KeyService, TrustSync
from skyseal.transport._trustsync import KE_UPDATE_TRANSITION


def _wait_for(cond: Callable[[], bool], timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def test_a_node_pinning_the_old_authority_moves_over(net: Net) -> None:
    fleet = Fleet.create()
    fleet.set_policy(GRANTS)
    gcs = fleet.enroll("gcs1", role="gcs")
    old_root = fleet.authority.certificate
    # the node as it was set up: pinned on the old authority, with its CRL and policy
    trust = FleetTrust(old_root, revocations=fleet.trust.revocations.current)
    policies = AnchoredPolicyStore(trust.anchors, fleet.policies.current)
    transition = fleet.rotate_authority(window=dt.timedelta(days=1))
    uav = fleet.enroll("uav1", role="uav")  # under the new authority
    assert uav.certificate is not None
    assert gcs.certificate is not None
    service_side, node_side = net.pair()
    with KeyService.from_fleet(service_side, fleet, publish_interval=0.2) as service:
        assert service.transition == transition
        with TrustSync(node_side, trust, policies, refresh_interval=0.5) as sync:
            assert _wait_for(lambda: trust.authority == transition.new)
            assert _wait_for(lambda: policies.current is not None
                             and policies.current.authority_pin == bytes.fromhex(
                                 transition.new.pin))
            assert sync.fetch_sender(uav.sender_id)
            assert trust.peer(uav.sender_id) is not None
            assert not trust.add(gcs.certificate).revoked  # the old authority's, in the window
            assert sync.counters().get("transition_accepted") == 1
            # retirement: the service's next CRL lists the backward certificate
            service.update_crl(fleet.retire_authority())
            assert _wait_for(lambda: trust.peer(gcs.sender_id).revoked)  # type: ignore[union-attr]  # added above
            assert not trust.peer(uav.sender_id).revoked  # type: ignore[union-attr]  # fetched above


def test_a_forged_transition_on_the_update_key_is_refused(net: Net) -> None:
    fleet = Fleet.create()
    fleet.set_policy(GRANTS)
    mallory = Fleet.create()
    theirs = mallory.rotate_authority()
    trust = FleetTrust(fleet.authority.certificate,
                       revocations=fleet.trust.revocations.current)
    policies = AnchoredPolicyStore(trust.anchors, fleet.policies.current)
    service_side, node_side = net.pair()
    with KeyService.from_fleet(service_side, fleet, publish_interval=0.2), \
            TrustSync(node_side, trust, policies, refresh_interval=0.5) as sync:
        pub = service_side.publisher(KE_UPDATE_TRANSITION)
        try:
            assert _wait_for(lambda: (pub.put(theirs.to_pem()) or True)
                             and sync.counters().get("transition_refused", 0) >= 1)
        finally:
            pub.close()
        assert trust.authority == fleet.authority.certificate
        assert trust.anchors.transition is None
