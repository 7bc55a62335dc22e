"""``skyseal demo --local``: the in-process round trip, attacked (and the command).

A temporary fleet is provisioned in memory — an authority, a ground station
(``gcs1``), two drones (``uav1``, and ``uav2`` to address envelopes to the
wrong one) and an outsider (``mallory``) whose keys no authority certified.
The ground station seals one real PX4 ``TrajectorySetpoint`` (ROS 2 CDR from
rclpy) for ``uav1``; the drone opens it. Then captured and crafted envelopes
are thrown at the drone, each of which must be rejected with its reason.

The full flight demo (router, gateway and simulated vehicle as separate
processes) is :mod:`skyseal.cli._demo_flight`; it is what ``skyseal demo`` runs.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

from skyseal.cli import CliError
from skyseal.crypto import EncryptionKey, Opened, Reason, Receiver, Rejected, Sender
from skyseal.crypto._codec import SIG_LABEL

__all__ = ["Case", "register", "run"]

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
        return self.expected == self.outcome


def _setpoint() -> tuple[bytes, Callable[[bytes], str]]:
    try:
        from px4_msgs.msg import TrajectorySetpoint  # noqa: PLC0415 - optional heavy import
        from rclpy.serialization import deserialize_message, serialize_message  # noqa: PLC0415
    except ImportError as exc:
        raise CliError("the demo needs rclpy and px4_msgs: run scripts/setup.sh first") from exc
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


def run() -> list[Case]:
    """Provision the fleet, play every case, return the table rows."""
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
                     decryption_key=uav1.decryption_key)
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
    attempt("replay (3 s later)", "radio", Reason.STALE.value, legit)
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


def _table(cases: list[Case]) -> str:
    w = max(len(c.name) for c in cases)
    lines = [f"{'case':<{w}}  {'attacker':<8}  {'expected':<17}  {'outcome':<17}  ",
             "-" * (w + 52)]
    for c in cases:
        mark = "ok" if c.ok else "FAIL"
        lines.append(f"{c.name:<{w}}  {c.attacker:<8}  {c.expected:<17}  {c.outcome:<17}  {mark}")
    return "\n".join(lines)


def _main(args: argparse.Namespace) -> int:
    if not args.local:
        return _flight(args)
    cases = run()
    attacks_accepted = sum(1 for c in cases if c.outcome == "delivered" and
                           c.expected != "delivered")
    legit_rejected = sum(1 for c in cases if c.expected == "delivered" and
                         c.outcome != "delivered")
    wrong_reason = sum(1 for c in cases if not c.ok)
    if args.json:
        print(json.dumps({"cases": [asdict(c) | {"ok": c.ok} for c in cases],
                          "attacks_accepted": attacks_accepted,
                          "legit_rejected": legit_rejected,
                          "unexpected_outcomes": wrong_reason}, indent=1))
    else:
        print("skyseal demo --local: one fleet, one setpoint, a radio link full of attackers\n")
        delivered = [c for c in cases if c.outcome == "delivered"]
        for c in delivered:
            print(f"uav1 received from gcs1: {c.detail}")
        print()
        print(_table(cases))
        print(f"\nattacks accepted: {attacks_accepted}   legitimate rejected: {legit_rejected}"
              f"   unexpected outcomes: {wrong_reason}")
    if attacks_accepted or legit_rejected or wrong_reason:
        print("skyseal demo: FAILED", file=sys.stderr)
        return 1
    return 0


def _flight(args: argparse.Namespace) -> int:
    from pathlib import Path  # noqa: PLC0415

    from skyseal.cli._demo_flight import FlightDemo, format_report, run_flight_demo  # noqa: PLC0415

    if args.duration < 10:
        raise CliError("--duration must be at least 10 s (climb, then the square)")
    quiet = args.json
    opts = FlightDemo(duration=args.duration, out=Path(args.out) if args.out else None,
                      mavlink=args.mavlink,
                      progress=(lambda m: None) if quiet else (lambda m: print(m, flush=True)))
    report = run_flight_demo(opts)
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        print(format_report(report))
    failed = report["attacks_accepted"] or report["legit_rejected"]
    if failed:
        print("skyseal demo: FAILED", file=sys.stderr)
        return 1
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "demo", help="fly a sealed PX4 mission through a gateway while attackers inject",
        description="Provision a temporary fleet; start a Zenoh router, the drone's gateway "
                    "and the simulated PX4 vehicle as separate processes; fly a square with "
                    "50 Hz TrajectorySetpoints from the ground station while attackers inject "
                    "forged, replayed, tampered, re-addressed, unauthorized and malformed "
                    "samples. Prints progress, then a table; writes report.json and flight.png "
                    "to --out. Exits 1 if any attack reached /fmu/in or a legitimate command "
                    "did not. --local runs the quick in-process round trip instead.",
        epilog="examples:\n  skyseal demo\n  skyseal demo --duration 15 --out /tmp/demo\n"
               "  skyseal demo --local --json\n",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration", type=float, default=30.0, metavar="S",
                   help="seconds of flight (default 30)")
    p.add_argument("--out", metavar="DIR", help="where to write report.json, flight.png, logs "
                                                "and the temporary keystore (default: a new "
                                                "temporary directory)")
    p.add_argument("--mavlink", action="store_true",
                   help="fly the vehicle's MAVLink face through the gateway's signed MAVLink "
                        "route instead of ROS 2")
    p.add_argument("--local", action="store_true",
                   help="only the in-process envelope round trip with eleven attacks (seconds)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=_main)
