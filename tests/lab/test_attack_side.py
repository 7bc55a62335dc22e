"""The attack runner's MAVLink classes against a real ``skyseal sim --mavlink`` process.

No ROS and no Zenoh: the second vehicle of ``skyseal attack`` (signed MAVLink face),
a legitimate ground socket and the attacker's socket. The vehicle's own frames sent
back to it, and PINGs signed by a key holder a day ahead, get nothing; the ground's
PINGs are all answered. And the runner's observable can fail: once the vehicle has
accepted a frame from the attacker's address (here a validly signed frame of another
system, what a vehicle without the reflection rule would make of its own), the class
reports the attack accepted.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from skyseal.flight._mavlink_common import Channel, LinkSigning, mavlink
from skyseal.lab._attack_side import SideAttacks, _MavRig
from skyseal.lab._procs import ProcessGroup


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[_MavRig]:
    logs = tmp_path / "logs"
    logs.mkdir()
    with ProcessGroup() as procs:
        side = SideAttacks(fleet=None, ids={}, ground=None, arsenal=None,  # type: ignore[arg-type]  # the MAVLink classes use none of these
                           put=lambda _k, _d: None, relay=None, legit=None, zdir=tmp_path,
                           procs=procs, py=[sys.executable, "-m", "skyseal"],
                           env=dict(os.environ, PYTHONUNBUFFERED="1"),
                           logs=logs, out=tmp_path, say=lambda _m: None, stale={},
                           current={}, new_policy=())
        mav = _MavRig(side)
        try:
            mav.start()
            yield mav
        finally:
            mav.close()


def test_reflection_and_far_future_frames_get_nothing_and_the_ground_is_answered(
        rig: _MavRig) -> None:
    for name in ("mavlink_reflection", "mavlink_far_future"):
        res = rig.attack(name, 50, 200.0)
        assert res.sent == 50, name
        assert res.accepted == [], (name, res.extra)
        assert res.extra["attacker_received"] == 0, (name, res.extra)
        assert res.own_sent > 0, name
        assert res.own_delivered == res.own_sent, (name, res.extra)  # no lockout


def test_an_attacker_address_the_vehicle_answers_is_reported_accepted(rig: _MavRig) -> None:
    assert rig.attacker is not None
    other = Channel(system_id=254, component_id=190, signing=LinkSigning(rig.key, link_id=0))
    rig.attacker.sock.sendto(other.encode(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)),
                             rig.addr)
    res = rig.attack("mavlink_reflection", 30, 200.0)
    assert res.extra["attacker_received"] > 0, res.extra
    assert res.accepted
    assert res.accepted[0]["what"] == "the attacker's socket became a peer"
