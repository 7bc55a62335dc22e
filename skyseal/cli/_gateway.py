"""``skyseal gateway --config FILE``: run the drone gateway until SIGINT or SIGTERM.

Prints one line on stdout once every route is up
(``skyseal gateway: <node> ready, <N> routes``) and a summary of the
decisions on stderr when it stops. The node keys' passphrase comes from the
file's ``passphrase_file`` or ``$SKYSEAL_PASSPHRASE``. Also runnable as
``python -m skyseal.cli._gateway --config FILE``.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from types import FrameType

from skyseal.cli import CliError
from skyseal.errors import SkysealError

__all__ = ["main", "register"]

_EXAMPLES = """\
examples:
  skyseal gateway --config /etc/skyseal/gateway.toml
  SKYSEAL_PASSPHRASE=... skyseal gateway --config examples/gateway.toml
  skyseal gateway --config gateway.toml --trace /tmp/stages.csv   # per-stage times
"""


def _run(args: argparse.Namespace) -> int:
    from skyseal.bridge_ros2 import Gateway, GatewayConfig  # noqa: PLC0415 - loads rclpy

    config = GatewayConfig.from_file(args.config)
    for line in config.warnings():
        print(f"skyseal gateway: warning: {line}", file=sys.stderr, flush=True)
    env = os.environ.get("SKYSEAL_PASSPHRASE")
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()
        # a second signal ends the process the hard way
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with Gateway.open(config, passphrase=env.encode() if env else None,
                          trace=args.trace) as gateway:
            print(f"skyseal gateway: {gateway.name} ready, {len(gateway.routes)} routes",
                  flush=True)
            stop.wait()
            totals = gateway.snapshot()["totals"]
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    shown = ", ".join(f"{k} {v}" for k, v in totals.items() if v) or "nothing"
    print(f"skyseal gateway: stopped ({shown})", file=sys.stderr, flush=True)
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``gateway``."""
    p = sub.add_parser(
        "gateway", help="run the drone gateway (Zenoh envelopes <-> ROS 2 / PX4)",
        description="Verify sealed commands and setpoints from Zenoh and publish them into "
                    "ROS 2 (PX4's /fmu/in topics) or MAVLink, through a safety filter; "
                    "heartbeat OffboardControlMode while setpoints arrive; seal telemetry "
                    "back to the ground. Runs until SIGINT or SIGTERM.",
        epilog=_EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", metavar="FILE", type=Path, required=True,
                   help="the gateway TOML (docs/gateway.md)")
    p.add_argument("--trace", metavar="FILE", type=Path,
                   help="write one CSV line per message published to ROS: where it was when "
                        "(router, Zenoh callback, queue, opened, published; wall seconds). "
                        "For latency accounting; no payload is written")
    p.set_defaults(func=_run)


def main(argv: Sequence[str] | None = None) -> int:
    """``skyseal gateway`` on its own: ``python -m skyseal.cli._gateway --config FILE``."""
    parser = argparse.ArgumentParser(prog="skyseal")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    register(sub)
    args = parser.parse_args(["gateway", *(sys.argv[1:] if argv is None else argv)])
    try:
        status: int = args.func(args)
    except KeyboardInterrupt:
        print("skyseal: interrupted", file=sys.stderr)
        return 130
    except (CliError, SkysealError, OSError) as exc:
        print(f"skyseal: {exc}", file=sys.stderr)
        return 2
    return status


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
