"""``skyseal bench``: benchmarks, reported as ratios measured side by side."""

from __future__ import annotations

import argparse
import json
import platform
import sys

from skyseal.cli import CliError

_EPILOG = """\
examples:
  skyseal bench crypto                      full table (a few minutes on 2 cores)
  skyseal bench crypto --quick --json       fewer rounds, machine-readable
  skyseal bench crypto --suites ed25519 --payloads setpoint --check
"""


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    bench = sub.add_parser("bench", help="run benchmarks",
                           description="Benchmarks. Figures are CPU time per message; every "
                                       "comparison is measured in the same run.")
    bsub = bench.add_subparsers(dest="bench", metavar="BENCH", required=True)
    c = bsub.add_parser(
        "crypto", help="per-message CPU of envelopes vs raw primitives vs the earlier scheme",
        description="Per-message CPU at sender and receiver for each suite and payload, side "
                    "by side with the suite's raw primitives and the earlier RSA+AES-CBC "
                    "scheme.", epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    c.add_argument("--suites", default="ed25519,p256,pq,ed25519-signed",
                   help="comma-separated suite names (default: %(default)s)")
    c.add_argument("--payloads", default="text-27B,setpoint,text-3888B,64KiB,1MiB",
                   help="comma-separated payload names (default: %(default)s)")
    c.add_argument("--rounds", type=int, default=7, help="interleaved rounds (default: 7)")
    c.add_argument("--quick", action="store_true", help="3 rounds, smaller batches")
    c.add_argument("--json", action="store_true", help="print JSON instead of the table")
    c.add_argument("--check", action="store_true",
                   help="exit 1 when a target of the foundation issue is missed")
    c.set_defaults(func=_crypto)


def _crypto(args: argparse.Namespace) -> int:
    from skyseal.cli import _bench_crypto as bc  # noqa: PLC0415 - loads rclpy/px4_msgs

    suites = [s for s in args.suites.split(",") if s]
    payloads = [p for p in args.payloads.split(",") if p]
    unknown = [p for p in payloads if p not in bc.PAYLOADS]
    if unknown:
        raise CliError(f"unknown payload {unknown[0]!r}; known: {', '.join(bc.PAYLOADS)}")
    for s in suites:
        from skyseal.crypto import suite_by_name  # noqa: PLC0415

        suite_by_name(s)
    if "setpoint" in payloads:
        try:
            bc.trajectory_setpoint_cdr()
        except ImportError as exc:
            raise CliError(
                "the setpoint payload needs rclpy and px4_msgs: run scripts/setup.sh") from exc
    rounds = 3 if args.quick else args.rounds
    if rounds < 1:
        raise CliError("--rounds must be at least 1")
    rows = bc.run(suites=suites, payloads=payloads, rounds=rounds,
                  batch_scale=0.3 if args.quick else 1.0,
                  progress=None if args.json else lambda m: print(m, file=sys.stderr))
    checks = bc.targets(rows)
    if args.json:
        print(json.dumps({
            "machine": {"python": platform.python_version(), "cpu": platform.processor(),
                        "machine": platform.machine()},
            "unit": "µs CPU per message (median of rounds)",
            "rows": [r.as_dict() for r in rows],
            "targets": [{"target": t, "met": ok, "value": v} for t, ok, v in checks],
        }, indent=1))
    else:
        print(bc.format_table(rows))
        if checks:
            print("\ntargets (TrajectorySetpoint, default suite):")
            for t, ok, v in checks:
                print(f"  {'met ' if ok else 'MISS'}  {t}: {v}")
    if args.check and not all(ok for _, ok, _ in checks):
        return 1
    return 0
