"""``skyseal demo``: argument handling and printing; the demos are :mod:`skyseal.lab`'s.

``skyseal demo`` runs the flight demo (:func:`skyseal.lab.run_flight_demo`:
router, key service, gateway and simulated vehicle as separate processes,
a sealed mission under attack); ``--local`` the in-process round trip
(:func:`skyseal.lab.run_local_demo`).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

from skyseal.cli import CliError

if TYPE_CHECKING:
    from skyseal.lab import FlightDemo

__all__ = ["register"]


def _main(args: argparse.Namespace) -> int:
    if not args.local:
        return _flight(args)
    from skyseal.lab import format_cases, run_local_demo  # noqa: PLC0415 - loads rclpy

    cases = run_local_demo()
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
        print(format_cases(cases))
        print(f"\nattacks accepted: {attacks_accepted}   legitimate rejected: {legit_rejected}"
              f"   unexpected outcomes: {wrong_reason}")
    if attacks_accepted or legit_rejected or wrong_reason:
        print("skyseal demo: FAILED", file=sys.stderr)
        return 1
    return 0


def _options(args: argparse.Namespace) -> FlightDemo:
    """The flight demo's options from the command line.

    Raises:
        CliError: a duration under 10 s; ``--suite`` not an encrypting ed25519 suite.
    """
    from skyseal.crypto import EnvelopeValueError, Family, suite_by_name  # noqa: PLC0415 - the CLI starts without loading the crypto and ROS stacks
    from skyseal.lab import FlightDemo  # noqa: PLC0415 - the CLI starts without loading the crypto and ROS stacks

    if args.duration < 10:
        raise CliError("--duration must be at least 10 s (climb, then the square)")
    try:
        suite = suite_by_name(args.suite)
    except EnvelopeValueError:
        raise CliError(f"--suite: unknown suite {args.suite!r}") from None
    if not suite.encrypted or suite.family is not Family.ED25519:
        # the demo's fleet has ed25519 identities; its setpoints are sealed
        raise CliError(f"--suite must be ed25519 or ed25519-stream, not {suite.name}")
    out = Path(args.out) if args.out else None
    if out is not None:
        _check_out(out)
    # --json: stdout is the report alone; progress goes to stderr
    stream = sys.stderr if args.json else sys.stdout
    return FlightDemo(duration=args.duration, out=out, mavlink=args.mavlink, suite=suite.name,
                      progress=lambda m: print(m, file=stream, flush=True))


def _check_out(out: Path) -> None:
    """Refuse an ``--out`` that is a file or holds an earlier run, with what to do instead.

    Raises:
        CliError: see above.
    """
    import shlex  # noqa: PLC0415 - lazy: keep start-up light

    from skyseal.lab._flight import earlier_run  # noqa: PLC0415 - the CLI starts light

    if out.exists() and not out.is_dir():
        raise CliError(f"--out {out}: not a directory; pass a directory (new or empty)")
    if found := earlier_run(out):
        raise CliError(f"--out {out} holds an earlier demo run ({', '.join(found)}): pass "
                       f"another --out DIR, or remove it first: rm -r {shlex.quote(str(out))}")


def _flight(args: argparse.Namespace) -> int:
    from skyseal.lab import format_flight_report, run_flight_demo  # noqa: PLC0415 - the CLI starts without loading the crypto and ROS stacks

    opts = _options(args)
    report = run_flight_demo(opts)
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        print(format_flight_report(report))
    if report.get("interrupted"):
        print(f"skyseal: demo interrupted while {report['stage']}; partial report in "
              f"{report['out']}/report.json", file=sys.stderr)
        return 130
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
                    "samples. Prints progress (on stderr with --json), then a table; writes "
                    "report.json and flight.png to --out. Exits 1 if any attack reached "
                    "/fmu/in or a legitimate command did not; on Ctrl-C it stops every "
                    "process, writes the partial report (\"interrupted\": true) and exits "
                    "130. --local runs the quick in-process round trip instead.",
        epilog="examples:\n  skyseal demo\n  skyseal demo --duration 15 --out /tmp/demo\n"
               "  skyseal demo --suite ed25519-stream\n"
               "  skyseal demo --local --json\n",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration", type=float, default=30.0, metavar="S",
                   help="seconds of flight (default 30)")
    p.add_argument("--out", metavar="DIR", help="where to write report.json, flight.png, logs "
                                                "and the temporary keystore: a new or empty "
                                                "directory, not one an earlier run wrote "
                                                "(default: a new temporary directory)")
    p.add_argument("--mavlink", action="store_true",
                   help="fly the vehicle's MAVLink face through the gateway's signed MAVLink "
                        "route instead of ROS 2")
    p.add_argument("--suite", default="ed25519", metavar="NAME",
                   help="the setpoint route's and the ground publisher's suite: ed25519 "
                        "(default) or ed25519-stream (stream-authenticated)")
    p.add_argument("--local", action="store_true",
                   help="only the in-process envelope round trip with eleven attacks (seconds)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=_main)
