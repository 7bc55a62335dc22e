"""``skyseal bench``: argument handling and printing; the benches are :mod:`skyseal.lab.bench`."""

from __future__ import annotations

import argparse
import json
import platform
import sys
from collections.abc import Callable
from typing import Any

from skyseal.cli import CliError

_EPILOG = """\
examples:
  skyseal bench crypto                      full table (a few minutes on 2 cores)
  skyseal bench crypto --quick --json       fewer rounds, machine-readable
  skyseal bench crypto --suites ed25519 --payloads setpoint --check
"""

_EPILOG_TRANSPORT = """\
examples:
  skyseal bench transport                   full run (a few minutes on 2 cores)
  skyseal bench transport --quick --json    fewer pings and shorter rounds (about 90 s)
  skyseal bench transport --candidates zenoh,ed25519 --payloads setpoint --check
"""

_EPILOG_GATEWAY = """\
examples:
  skyseal bench gateway                     full run
  skyseal bench gateway --quick --json      shorter rounds (46 s here on 2 cores)
  skyseal bench gateway --rates 50,500 --check
  skyseal bench gateway --quick --suites ed25519,ed25519-stream  both suites (59 s)
"""

_EPILOG_FLOOD = """\
examples:
  skyseal bench flood                       every kind, 10 s each (about 2.5 minutes)
  skyseal bench flood --quick               every kind, 4 s each
  skyseal bench flood --kinds garbage,bad_signature --seconds 20 --check
  skyseal bench flood --attack-rate 500     paced attackers instead of as fast as they can
kinds: garbage, uncertified, random_ids, bad_signature, oversized, replay, seq_jump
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
    c.add_argument("--suites", default="ed25519,p256,pq,ed25519-signed,ed25519-stream",
                   help="comma-separated suite names (default: %(default)s)")
    c.add_argument("--payloads", default="text-27B,setpoint,text-3888B,64KiB,1MiB",
                   help="comma-separated payload names (default: %(default)s)")
    c.add_argument("--rounds", type=int, default=7, help="interleaved rounds (default: 7)")
    c.add_argument("--quick", action="store_true", help="3 rounds, smaller batches")
    c.add_argument("--json", action="store_true", help="print JSON instead of the table")
    c.add_argument("--check", action="store_true",
                   help="exit 1 when a target is missed (setpoint, ed25519: >= 5x faster than "
                        "the earlier scheme, <= 1.3x the raw primitives; ed25519-stream "
                        "receiver <= 1.3x its AES-GCM open)")
    c.set_defaults(func=_crypto)
    t = bsub.add_parser(
        "transport", help="latency and throughput of SecureNode vs plain Zenoh, two processes",
        description="Latency at 50 Hz (round trip to an echo in a second process), sustained "
                    "throughput without loss, and receiver cost vs recipients, for plain "
                    "Zenoh, Zenoh with mutual TLS and SecureNode per suite, side by side over "
                    "loopback TCP (shared memory off).", epilog=_EPILOG_TRANSPORT,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    t.add_argument("--candidates",
                   default="zenoh,zenoh-mtls,ed25519,ed25519+inline,ed25519-stream,"
                           "ed25519-stream+inline,p256,pq,ed25519-signed",
                   help="comma-separated: zenoh (always run: the baseline), zenoh-mtls, "
                        "suite names (SecureNode subscriptions on the node's worker), a suite "
                        "name + '+inline' (subscriptions opened on Zenoh's thread) "
                        "(default: %(default)s)")
    t.add_argument("--payloads", default="setpoint,text-3888B,64KiB,1MiB",
                   help="comma-separated payload names (default: %(default)s)")
    t.add_argument("--pings", type=int, default=None,
                   help="pings at 50 Hz per candidate and payload (default: 300 for the "
                        "setpoint, 100 otherwise; --quick: 50 and 20)")
    t.add_argument("--seconds", type=float, default=None,
                   help="length of one throughput round (default 0.5; --quick 0.2)")
    t.add_argument("--rounds", type=int, default=None,
                   help="throughput rounds (default 4; --quick 2); the recipients series "
                        "runs three times as many, half as long")
    t.add_argument("--quick", action="store_true", help="fewer pings, shorter and fewer rounds")
    t.add_argument("--json", action="store_true", help="print JSON instead of the tables")
    t.add_argument("--check", action="store_true",
                   help="exit 1 when a target is missed (ed25519, worker and inline: setpoint "
                        "p99 <= +250 us over zenoh at 50 Hz; >= 10,000 setpoints/s and 1 MiB "
                        "frames >= 0.5x zenoh's rate, no loss)")
    t.set_defaults(func=_transport)
    g = bsub.add_parser(
        "gateway", help="Zenoh → gateway → ROS 2 latency and zero-loss rate vs a plain "
                        "Zenoh → ROS 2 relay",
        description="One-way latency at 50 Hz and the highest rate with zero loss of a "
                    "TrajectorySetpoint sealed on Zenoh, verified and filtered by "
                    "'skyseal gateway' and published on /fmu/in, side by side with the same "
                    "bytes unsealed through a plain Zenoh → rclpy relay process (the same "
                    "Zenoh topology, no checks: the headline difference) and a plain rclpy "
                    "publisher (no Zenoh hop, for information); same message and QoS; four "
                    "processes, loopback.",
        epilog=_EPILOG_GATEWAY, formatter_class=argparse.RawDescriptionHelpFormatter)
    g.add_argument("--rounds", type=int, default=None,
                   help="interleaved latency rounds (default 10; --quick 5)")
    g.add_argument("--seconds", type=float, default=None,
                   help="length of one latency round per candidate (default 2; --quick 1)")
    g.add_argument("--rates", default=None,
                   help="comma-separated rate steps in Hz (default: 50,100,200,500,1000,"
                        "2000,5000,10000)")
    g.add_argument("--quick", action="store_true",
                   help="shorter latency rounds, one 0.5 s round per rate step")
    g.add_argument("--suites", "--suite", dest="suite", default=None, metavar="NAME[,NAME]",
                   help="the secured path's suite (default ed25519), e.g. ed25519-stream; "
                        "several, comma-separated, are measured side by side in one run "
                        "(one gateway route each)")
    g.add_argument("--json", action="store_true", help="print JSON instead of the tables")
    g.add_argument("--check", action="store_true",
                   help="exit 1 when a target is missed (at 50 Hz, added over the plain "
                        "relay: p50 <= +250 us, p99 <= +500 us; zero loss up to the relay's "
                        "highest zero-loss rate; p99 added over plain rclpy <= 1 ms)")
    g.set_defaults(func=_gateway)
    f = bsub.add_parser(
        "flood", help="a 50 Hz setpoint stream through router -> gateway -> ROS 2 under flood",
        description="A legitimate 50 Hz TrajectorySetpoint stream through an mTLS router, the "
                    "key service, 'skyseal gateway' and the simulated vehicle, while one "
                    "attacker process per kind floods the setpoint key from a compromised "
                    "router's link. Per kind: attack rate, legitimate delivery and latency, "
                    "whether the vehicle left offboard, gateway CPU and RSS, rejections.",
        epilog=_EPILOG_FLOOD, formatter_class=argparse.RawDescriptionHelpFormatter)
    f.add_argument("--kinds", default=None,
                   help="comma-separated attack kinds, in order (default: all)")
    f.add_argument("--seconds", type=float, default=None,
                   help="seconds each kind floods (default 10; --quick 4)")
    f.add_argument("--attack-rate", type=float, default=0.0, metavar="HZ",
                   help="samples/s per attacker (default 0: as fast as it can)")
    f.add_argument("--out", default=None, metavar="DIR",
                   help="directory for logs, configs and report.json (default: a new temp dir)")
    f.add_argument("--quick", action="store_true", help="4 s per kind, shorter gaps")
    f.add_argument("--json", action="store_true", help="print JSON instead of the table")
    f.add_argument("--check", action="store_true",
                   help="exit 1 when a goal is missed (>= 99 %% delivery, p99 <= 20 ms, "
                        "offboard kept, RSS back within 10 MB, nothing foreign at /fmu/in)")
    f.set_defaults(func=_flood)
    i = bsub.add_parser(
        "ingress", help="per-sample CPU floor of each receive stage vs an attacker's put",
        description="What one sample costs an attacker (a zenoh-python put) and each stage "
                    "of the receiver (zenoh-python's callback, indirect and direct; skyseal's "
                    "receive path per junk kind), CPU µs per sample, same run. The floors "
                    "behind 'skyseal bench flood' (docs/performance.md).",
        epilog="examples:\n  skyseal bench ingress           about 1 minute\n"
               "  skyseal bench ingress --quick --json",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    i.add_argument("--rounds", type=int, default=None, help="rounds (default 3; --quick 1)")
    i.add_argument("--quick", action="store_true", help="one round, fewer samples")
    i.add_argument("--json", action="store_true", help="print JSON instead of the table")
    i.set_defaults(func=_ingress)
    lo = bsub.add_parser(
        "lossy", help="a secure 50 Hz stream over an impaired wireless hop (UDP, TCP, QUIC)",
        description="A ground station reaches a router through skyseal.lab's impairment "
                    "proxy (20 %% loss, 50 ± 20 ms, 5 %% reorder, 1 %% duplicates, both "
                    "directions, seeded); the drone's node is on the router's loopback side. "
                    "Per link, publisher mode and seed: delivery, rejections by reason, "
                    "latency, samples held for a key and key queries.",
        epilog="examples:\n  skyseal bench lossy                          3 links x 2 modes x "
               "3 seeds, 10 s each (about 4 minutes)\n"
               "  skyseal bench lossy --links udp --seeds 1 --seconds 4 --json",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    lo.add_argument("--links", default="udp,tcp,quic",
                    help="comma-separated (default: %(default)s)")
    lo.add_argument("--modes", default="drop,block",
                    help="publisher modes under congestion (default: %(default)s)")
    lo.add_argument("--seeds", default="1,2,3", help="impairment seeds (default: %(default)s)")
    lo.add_argument("--seconds", type=float, default=10.0, help="per run (default: 10)")
    lo.add_argument("--max-age", type=float, default=2.0,
                    help="the receiver's max_age in seconds (default: 2)")
    lo.add_argument("--json", action="store_true", help="print JSON instead of the table")
    lo.set_defaults(func=_lossy)


def _crypto(args: argparse.Namespace) -> int:
    from skyseal.lab.bench import crypto as bc  # noqa: PLC0415 - loads rclpy/px4_msgs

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
    doc = {"machine": {"python": platform.python_version(), "cpu": platform.processor(),
                       "machine": platform.machine()},
           "rows": [r.as_dict() for r in rows]}
    return _finish(args, doc, bc.targets(rows), unit="µs CPU per message (median of rounds)",
                   text=lambda: bc.format_table(rows),
                   heading="targets (TrajectorySetpoint, default suite)")


def _transport(args: argparse.Namespace) -> int:
    from skyseal.lab.bench import transport as bt  # noqa: PLC0415 - loads zenoh, rclpy

    candidates = [c for c in args.candidates.split(",") if c]
    payloads = [p for p in args.payloads.split(",") if p]
    for c in candidates:
        if not bt.known(c):
            raise CliError(f"unknown candidate {c!r}; known: {', '.join(bt.CANDIDATES)}, "
                           f"or any suite with {bt.INLINE}")
    for p in payloads:
        if p not in bt.PAYLOADS:
            raise CliError(f"unknown payload {p!r}; known: {', '.join(bt.PAYLOADS)}")
    if not payloads:
        raise CliError("--payloads names no payload")
    if "setpoint" in payloads:
        from skyseal.lab.bench.crypto import trajectory_setpoint_cdr  # noqa: PLC0415

        try:
            trajectory_setpoint_cdr()
        except ImportError as exc:
            raise CliError(
                "the setpoint payload needs rclpy and px4_msgs: run scripts/setup.sh") from exc
    pings = None
    if args.pings is not None:
        if args.pings < 1:
            raise CliError("--pings must be at least 1")
        pings = dict.fromkeys(payloads, args.pings)
    elif args.quick:
        pings = {p: 50 if p == "setpoint" else 20 for p in payloads}
    seconds = args.seconds if args.seconds is not None else (0.2 if args.quick else 0.5)
    rounds = args.rounds if args.rounds is not None else (2 if args.quick else 4)
    if not seconds > 0:
        raise CliError("--seconds must be positive")
    if rounds < 1:
        raise CliError("--rounds must be at least 1")
    try:
        rep = bt.run(candidates=candidates, payloads=payloads, pings=pings,
                     seconds=seconds, rounds=rounds,
                     recipient_rounds=3 * rounds,
                     progress=lambda m: print(m, file=sys.stderr))
    except RuntimeError as exc:
        raise CliError(f"bench transport: {exc}") from exc
    return _finish(args, rep.as_dict(), bt.targets(rep),
                   unit="µs (latency, CPU per sample), samples/s, MB/s (10^6 bytes)",
                   text=lambda: _load_line(rep.config, "two") + bt.format_report(rep),
                   heading="targets (default suite)")


def _gateway(args: argparse.Namespace) -> int:
    from skyseal.lab.bench import gateway as bg  # noqa: PLC0415 - loads zenoh, rclpy

    try:
        rates = sorted({int(r) for r in (args.rates or "").split(",") if r.strip()}) \
            if args.rates is not None else list(bg.RATES)
    except ValueError:
        raise CliError(f"--rates: not a list of integers: {args.rates!r}") from None
    if not rates or rates[0] < 1:
        raise CliError("--rates must name rates of at least 1 Hz")
    rounds = args.rounds if args.rounds is not None else (5 if args.quick else 10)
    seconds = args.seconds if args.seconds is not None else (1.0 if args.quick else 2.0)
    if rounds < 1:
        raise CliError("--rounds must be at least 1")
    if not seconds > 0:
        raise CliError("--seconds must be positive")
    try:
        suites = bg.suite_names(args.suite)
    except ValueError as exc:
        raise CliError(f"--suite: {exc}") from None
    try:
        from skyseal.bridge_ros2 import message_type  # noqa: PLC0415

        message_type(bg.SETPOINT)
    except (ImportError, ValueError) as exc:  # MessageError is a ValueError
        raise CliError("bench gateway needs rclpy and px4_msgs: run scripts/setup.sh") from exc
    try:
        rep = bg.run(latency_seconds=seconds, latency_rounds=rounds,
                     rate_seconds=0.5 if args.quick else 1.0,
                     rate_rounds=1 if args.quick else 2, rates=rates,
                     drain_s=0.2 if args.quick else 0.3,
                     pacing_samples=50 if args.quick else 150, suites=suites,
                     progress=lambda m: print(m, file=sys.stderr))
    except RuntimeError as exc:
        raise CliError(f"bench gateway: {exc}") from exc
    return _finish(args, rep.as_dict(), bg.targets(rep),
                   unit="µs (one-way latency), messages/s, % of one core",
                   text=lambda: _load_line(rep.config, "four") + bg.format_report(rep),
                   heading="targets (over the plain relay; the p99 one over plain rclpy)")


def _flood(args: argparse.Namespace) -> int:
    from pathlib import Path  # noqa: PLC0415 - only this command needs it

    from skyseal.lab.bench import flood as bf  # noqa: PLC0415 - loads zenoh, rclpy
    from skyseal.lab.bench.flood import FloodOptions  # noqa: PLC0415 - loads zenoh, rclpy

    kinds = tuple(k for k in (args.kinds or ",".join(bf.KINDS)).split(",") if k)
    unknown = [k for k in kinds if k not in bf.KINDS]
    if unknown or not kinds:
        raise CliError(f"unknown attack kind {unknown[0] if unknown else '(none)'!r}; known: "
                       f"{', '.join(bf.KINDS)}")
    seconds = args.seconds if args.seconds is not None else (4.0 if args.quick else 10.0)
    if not seconds > 0 or args.attack_rate < 0:
        raise CliError("--seconds must be positive and --attack-rate at least 0")
    opts = FloodOptions(kinds=kinds, seconds=seconds, gap=1.0 if args.quick else 2.0,
                        baseline=2.0 if args.quick else 4.0, attack_rate=args.attack_rate,
                        out=Path(args.out) if args.out else None)
    try:
        report = bf.run_flood(opts)
    except RuntimeError as exc:
        raise CliError(f"bench flood: {exc}") from exc
    missed = bf.goals_missed(report)
    if args.json:
        report["goals_missed"] = missed
        print(json.dumps(report, indent=1, default=lambda v: None))
    else:
        print(bf.format_flood(report))
    return 1 if args.check and missed else 0


Check = tuple[str, bool, str]


def _ingress(args: argparse.Namespace) -> int:
    from skyseal.lab.bench import ingress as bi  # noqa: PLC0415 - loads zenoh

    rounds = args.rounds if args.rounds is not None else (1 if args.quick else 3)
    if rounds < 1:
        raise CliError("--rounds must be at least 1")
    opts = bi.IngressOptions(rounds=rounds, samples=20_000 if args.quick else 50_000,
                             calls=2_000 if args.quick else 5_000,
                             progress=lambda m: print(m, file=sys.stderr))
    report = bi.run_ingress(opts)
    print(json.dumps(report, indent=1) if args.json else bi.format_ingress(report))
    return 0


def _lossy(args: argparse.Namespace) -> int:
    from skyseal.lab.bench import lossy as bl  # noqa: PLC0415 - loads zenoh

    try:
        seeds = tuple(int(x) for x in args.seeds.split(",") if x.strip())
    except ValueError:
        raise CliError(f"--seeds must be comma-separated integers, not {args.seeds!r}") from None
    if not seeds or not args.seconds > 0 or not args.max_age > 0:
        raise CliError("--seeds needs one seed at least; --seconds and --max-age must be > 0")
    opts = bl.LossyOptions(links=tuple(x.strip() for x in args.links.split(",") if x.strip()),
                           modes=tuple(x.strip() for x in args.modes.split(",") if x.strip()),
                           seeds=seeds, seconds=args.seconds, max_age=args.max_age,
                           progress=lambda m: print(m, file=sys.stderr))
    try:
        report = bl.run_lossy(opts)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    print(json.dumps(report, indent=1, default=lambda v: None) if args.json
          else bl.format_lossy(report))
    return 0


def _load_line(cfg: dict[str, Any], processes: str) -> str:
    return (f"load average (1 min) {cfg['load_before'][0]:.2f} before the run, "
            f"{cfg['load_after'][0]:.2f} after it (its own {processes} processes included); "
            f"{cfg['cpus']} CPUs; {cfg['elapsed_s']:.0f} s\n\n")


def _finish(args: argparse.Namespace, doc: dict[str, Any], checks: list[Check], *, unit: str,
            text: Callable[[], str], heading: str) -> int:
    """Print the report (JSON with ``--json``, else the table and the targets); with
    ``--check``, exit 1 when a target is missed."""
    if args.json:
        doc["unit"] = unit
        doc["targets"] = [{"target": t, "met": ok, "value": v} for t, ok, v in checks]
        print(json.dumps(doc, indent=1))
    else:
        print(text())
        if checks:
            print(f"\n{heading}:")
            for t, ok, v in checks:
                print(f"  {'met ' if ok else 'MISS'}  {t}: {v}")
    if args.check and not all(ok for _, ok, _ in checks):
        return 1
    return 0
