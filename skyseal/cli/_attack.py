"""``skyseal attack``: argument handling and printing; the runner is
:mod:`skyseal.lab._attack_runner`'s (docs/attack-runner.md)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from skyseal.cli import CliError

__all__ = ["register"]


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1: {text!r}")
    return value


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive number: {text!r}")
    return value


def _main(args: argparse.Namespace) -> int:
    from skyseal.lab._attack_runner import (  # noqa: PLC0415 - loads rclpy
        CLASSES,
        AttackOptions,
        classes_for,
        format_attack_report,
        run_attacks,
    )

    classes = tuple(c.strip() for c in args.classes.split(",") if c.strip()) \
        if args.classes else classes_for(args.suite)
    unknown = [c for c in classes if c not in CLASSES]
    if unknown:
        raise CliError(f"unknown attack class {unknown[0]!r}; see skyseal attack --help")
    plain = [c for c in classes if CLASSES[c].stream_only and c not in classes_for(args.suite)]
    if plain:
        raise CliError(f"attack class {plain[0]!r} needs --suite ed25519-stream")
    if args.rate is not None:
        rate = args.rate
    elif args.seconds_per_class is not None:
        rate = args.attempts / args.seconds_per_class
    else:
        rate = 200.0
    opts = AttackOptions(classes=classes, attempts=args.attempts, rate=rate,
                         allow_forced=tuple(args.allow_forced or ()),
                         open_updates=args.open_updates, suite=args.suite,
                         out=Path(args.out) if args.out else None,
                         progress=lambda m: print(m, file=sys.stderr, flush=True))
    try:
        report = run_attacks(opts)
    except RuntimeError as exc:
        raise CliError(str(exc)) from None
    print(format_attack_report(report))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1), encoding="utf-8")
    if report["failures"]:
        print("skyseal attack: FAILED", file=sys.stderr)
        return 1
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from skyseal.lab._attack_runner import CLASSES, SUITES  # noqa: PLC0415 - no rclpy at import

    listing = "\n".join(f"  {c.name:<22} {'(stream suites only) ' if c.stream_only else ''}"
                        f"{c.sends}" for c in CLASSES.values())
    p = sub.add_parser(
        "attack", help="run every attack class against a live router, gateway and vehicle",
        description="Provision a temporary fleet; start a Zenoh router, the key service, the "
                    "simulated PX4 vehicle and the drone's gateway as separate processes; fly "
                    "a 50 Hz hover from the ground station while each attack class in turn "
                    "puts --attempts samples from a compromised router's link. Prints a line "
                    "per class, then a table of attempts, accepted (must be 0), the rejections "
                    "the gateway counted and the legitimate delivery (must be 100 %). Exits 1 "
                    "if any attack reached /fmu/in or any legitimate message did not.",
        epilog=f"classes (default: all, in this order):\n{listing}\n\nexamples:\n"
               "  skyseal attack\n"
               "  skyseal attack --classes replay_immediate,forced_disarm --attempts 50\n"
               "  skyseal attack --json attack.json --out /tmp/attack\n"
               "  skyseal attack --suite ed25519-stream\n",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--classes", metavar="A,B,...", help="the classes to run, comma-separated")
    p.add_argument("--attempts", type=_positive_int, default=1000, metavar="N",
                   help="attempts per class (default 1000)")
    p.add_argument("--rate", type=_positive, metavar="R",
                   help="attempts per second (default 200; the command classes at most 60)")
    p.add_argument("--seconds-per-class", type=_positive, metavar="S",
                   help="spread each class's attempts over S seconds (rate = N / S; "
                        "--rate wins)")
    p.add_argument("--report", metavar="FILE", dest="json",
                   help="also write the report as JSON to FILE (--json FILE: the same)")
    # the old name: every other command's --json prints JSON instead of the table
    p.add_argument("--json", metavar="FILE", dest="json", help=argparse.SUPPRESS)
    p.add_argument("--out", metavar="DIR", help="logs, configs, the temporary keystore and "
                                                "report.json (default: a new temp directory)")
    p.add_argument("--allow-forced", action="append", metavar="ROLE",
                   help="give the command route allow_forced = [ROLE]: removes the forced-"
                        "disarm defence, to see the runner catch it (exits 1)")
    p.add_argument("--open-updates", action="store_true",
                   help="let the compromised-router link put on @skyseal/ks/updates/** too "
                        "(the router's ACL without its key-service restriction): the "
                        "rollback classes then meet every node's trust sync, not the router")
    p.add_argument("--suite", choices=SUITES, default="ed25519",
                   help="the setpoint route's suite and gcs1's ground publisher's (default "
                        "ed25519; ed25519-stream adds the stream classes); the command route "
                        "stays on ed25519")
    p.set_defaults(func=_main)
