"""The in-process round trip, attacked: what ``skyseal demo --local`` plays.

A temporary fleet is provisioned in memory — an authority, a ground station
(``gcs1``), two drones (``uav1``, and ``uav2`` to address envelopes to the
wrong one) and an outsider (``mallory``) whose keys no authority certified.
The ground station seals one real PX4 ``TrajectorySetpoint`` (ROS 2 CDR from
rclpy) for ``uav1``; the drone opens it. Then captured and crafted envelopes
are thrown at the drone, each of which must be rejected with its reason.

The full flight demo (router, gateway and simulated vehicle as separate
processes) is :mod:`skyseal.lab._flight`; it is what ``skyseal demo`` runs.
"""

from __future__ import annotations

import hashlib
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass

from skyseal.crypto import EncryptionKey, Opened, Reason, Receiver, Rejected, Sender
from skyseal.crypto._codec import SIG_LABEL
from skyseal.lab.errors import LabError

__all__ = ["Case", "format_cases", "run_local_demo"]

CMD_KE = "fleet/uav1/cmd/trajectory_setpoint"
CT = "ros2:px4_msgs/msg/TrajectorySetpoint"
GRANTS = """
[[grant]]
role = "gcs"
publish = ["fleet/*/cmd/**"]
subscribe = ["fleet/*/telemetry/**"]

[[grant]]
role = "uav"
subscribe = ["fleet/${name}/cmd/**"]
publish = ["fleet/${name}/telemetry/**"]
"""


@dataclass(frozen=True, slots=True)
class Case:
    """One row of the demo table."""

    name: str
    attacker: str
    expected: str  # "delivered" or a Reason value
    outcome: str  # "delivered" or the Reason value it got
    detail: str = ""

    @property
    def ok(self) -> bool:
        """Whether the outcome is the expected one."""
        return self.expected == self.outcome


def _setpoint() -> tuple[bytes, Callable[[bytes], str]]:
    try:
        from px4_msgs.msg import TrajectorySetpoint  # noqa: PLC0415 - optional heavy import
        from rclpy.serialization import deserialize_message, serialize_message  # noqa: PLC0415
    except ImportError as exc:
        raise LabError("the demo needs rclpy and px4_msgs: run scripts/setup.sh first") from exc
    msg = TrajectorySetpoint()
    msg.timestamp = time.time_ns() // 1000
    msg.position = [0.0, 0.0, -5.0]  # NED: 5 m above the home point
    nan = [math.nan] * 3
    msg.velocity, msg.acceleration, msg.jerk = nan, nan, nan
    msg.yaw = math.pi / 2
    msg.yawspeed = math.nan

    def describe(cdr: bytes) -> str:
        m = deserialize_message(cdr, TrajectorySetpoint)
        pos = ", ".join(f"{v:.1f}" for v in m.position)
        return f"TrajectorySetpoint position NED [{pos}] m, yaw {m.yaw:.2f} rad"

    return bytes(serialize_message(msg)), describe


def run_local_demo() -> list[Case]:
    """Provision the fleet, play every case, return the table rows.

    Raises:
        LabError: rclpy or px4_msgs is missing.
    """
    from skyseal.keyring import Fleet, NodeIdentity  # noqa: PLC0415

    offset = [0]

    def clock() -> int:
        return time.time_ns() // 1000 + offset[0]

    fleet = Fleet.create()
    gcs = fleet.enroll("gcs1", role="gcs")
    uav1 = fleet.enroll("uav1", role="uav")
    uav2 = fleet.enroll("uav2", role="uav")
    mallory = NodeIdentity.generate("mallory", role="gcs")  # never certified
    fleet.set_policy(GRANTS)

    def encryption_key(node: NodeIdentity) -> EncryptionKey:
        peer = fleet.trust.peer(node.sender_id)
        assert peer is not None
        assert peer.encryption_key is not None
        return peer.encryption_key

    uav1_key, uav2_key = encryption_key(uav1), encryption_key(uav2)
    drone = Receiver(trust=fleet.trust, authorize=fleet.authorizer, clock=clock,
                     decryption_key=uav1.decryption_key,
                     started_at_us=clock())  # one process, one clock: no start guard
    ground = Sender(gcs.signing_key, clock=clock, recipients=[uav1_key])
    cdr, describe = _setpoint()
    cases: list[Case] = []

    def attempt(name: str, attacker: str, expected: str, data: bytes, *,
                keyexpr: str = CMD_KE) -> Opened | None:
        try:
            opened = drone.open(data, keyexpr=keyexpr, content_type=CT)
        except Rejected as exc:
            cases.append(Case(name, attacker, expected, exc.reason.value))
            return None
        cases.append(Case(name, attacker, expected, "delivered", describe(opened.payload)))
        return opened

    # 1. the legitimate command
    legit = ground.seal(cdr, keyexpr=CMD_KE, content_type=CT)
    attempt("legitimate setpoint", "-", "delivered", legit)
    # 2. replay it at once, and again 3 s later
    attempt("replay (immediate)", "radio", Reason.REPLAYED.value, legit)
    offset[0] = 3_000_000
    attempt("replay (3 s later)", "radio", Reason.REPLAYED.value, legit)
    offset[0] = 0
    # 3. tamper with one ciphertext byte of a fresh capture
    fresh = ground.seal(cdr, keyexpr=CMD_KE, content_type=CT)
    sig_len = ground.suite.sig_len
    i = len(fresh) - sig_len - 20
    attempt("tampered ciphertext", "radio", Reason.BAD_SIGNATURE.value,
            fresh[:i] + bytes([fresh[i] ^ 0x40]) + fresh[i + 1:])
    # 4. forge: the ground station's envelope re-signed by the outsider
    body = fresh[:-sig_len]
    forged_sig = mallory.signing_key.sign(SIG_LABEL + hashlib.sha256(body).digest())
    attempt("forged signature", "mallory", Reason.BAD_SIGNATURE.value, body + forged_sig)
    # 5. the outsider's own envelope, properly sealed with uncertified keys
    rogue = Sender(mallory.signing_key, clock=clock, recipients=[uav1_key])
    attempt("outsider's envelope", "mallory", Reason.UNKNOWN_SENDER.value,
            rogue.seal(cdr, keyexpr=CMD_KE, content_type=CT))
    # 6. move a capture to another key expression
    land_ke = "fleet/uav1/cmd/land"
    attempt("key-expression swap", "router", Reason.WRONG_KEYEXPR.value, fresh, keyexpr=land_ke)
    # 7. an envelope sealed for uav2 delivered to uav1
    other = Sender(gcs.signing_key, clock=clock, recipients=[uav2_key])
    attempt("wrong recipient", "router", Reason.WRONG_RECIPIENT.value,
            other.seal(cdr, keyexpr=CMD_KE, content_type=CT))
    # 8. junk and truncation
    attempt("random junk", "radio", Reason.MALFORMED.value, os.urandom(300))
    attempt("truncated capture", "radio", Reason.MALFORMED.value, fresh[:100])
    # 9. the drone publishing commands to itself: a valid identity without the grant
    insider = Sender(uav1.signing_key, clock=clock, recipients=[uav1_key])
    attempt("drone key used for commands", "insider", Reason.NOT_AUTHORIZED.value,
            insider.seal(cdr, keyexpr=CMD_KE, content_type=CT))
    # 10. after revocation the ground station's next envelope is refused
    fleet.revoke("gcs1")
    attempt("revoked ground station", "-", Reason.REVOKED.value,
            ground.seal(cdr, keyexpr=CMD_KE, content_type=CT))
    return cases


def format_cases(cases: list[Case]) -> str:
    """The table ``skyseal demo --local`` prints: one row per case, ``ok`` or ``FAIL``."""
    w = max(len(c.name) for c in cases)
    lines = [f"{'case':<{w}}  {'attacker':<8}  {'expected':<17}  {'outcome':<17}  ",
             "-" * (w + 52)]
    for c in cases:
        mark = "ok" if c.ok else "FAIL"
        lines.append(f"{c.name:<{w}}  {c.attacker:<8}  {c.expected:<17}  {c.outcome:<17}  {mark}")
    return "\n".join(lines)
