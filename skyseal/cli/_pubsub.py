"""``skyseal pub`` and ``skyseal echo``: like ``ros2 topic pub/echo``, over sealed Zenoh.

Both run as one node of a keystore (``--keystore``, ``--node``), trust what
that keystore trusts, and keep its policy and revocations current from the key
service (``@skyseal/ks/...``); unknown senders' certificates are fetched from
it on demand. With no key service answering they refuse to start, unless
``--static-trust`` says to run on the keystore's trust as it is.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from skyseal.cli import CliError

__all__ = ["register"]

_EXAMPLES_PUB = """\
examples:
  skyseal pub fleet/uav1/cmd/land "land now" --keystore gcs --connect tcp/127.0.0.1:7447
  skyseal pub fleet/uav1/cmd/trajectory_setpoint \\
      "{position: [0, 0, -5], velocity: [.nan, .nan, .nan], yaw: 1.57}" \\
      --type px4_msgs/msg/TrajectorySetpoint --rate 50 --keystore gcs --connect tcp/127.0.0.1:7447
"""
_EXAMPLES_ECHO = """\
examples:
  skyseal echo 'fleet/uav1/cmd/**' --keystore uav1 --listen tcp/127.0.0.1:7447
  skyseal echo fleet/uav1/cmd/trajectory_setpoint --type px4_msgs/msg/TrajectorySetpoint \\
      --keystore uav1 --connect tcp/127.0.0.1:7447 --count 10
"""


class _Stop(Exception):
    """Raised in the main thread by SIGTERM, like Ctrl-C."""


@dataclass
class _Node:
    node: Any
    name: str
    sync: Any


def _common(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("identity")
    g.add_argument("--keystore", metavar="DIR", type=Path,
                   help="the node's keystore (default: $SKYSEAL_KEYSTORE, else the user default)")
    g.add_argument("--node", metavar="NAME",
                   help="which node of the keystore to act as (default: the only one)")
    g.add_argument("--passphrase-file", metavar="FILE", type=Path,
                   help="file holding the node keys' passphrase (else $SKYSEAL_PASSPHRASE)")
    z = p.add_argument_group("zenoh")
    z.add_argument("--connect", metavar="EP", action="append", default=[],
                   help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    z.add_argument("--listen", metavar="EP", action="append", default=[],
                   help="endpoint to listen on (repeatable)")
    z.add_argument("--mode", choices=("peer", "client"), default=None,
                   help="zenoh mode (default: client with --connect only, else peer)")
    z.add_argument("--session", metavar="FILE", type=Path,
                   help="session TOML (mode, endpoints, tls); overrides the flags above")
    p.add_argument("--type", metavar="TYPE", dest="msg_type",
                   help="ROS 2 message type, e.g. px4_msgs/msg/TrajectorySetpoint")
    g.add_argument("--static-trust", action="store_true",
                   help="run without a key service: trust, policy and revocations stay as the "
                        "keystore has them (revocations published later are NOT followed)")


def _session_config(args: argparse.Namespace) -> Any:
    from skyseal.transport import Mode, SessionConfig  # noqa: PLC0415

    if args.session is not None:
        return SessionConfig.from_file(args.session)
    mode: Mode = args.mode or ("client" if args.connect and not args.listen else "peer")
    if not args.connect and not args.listen:
        raise CliError("give --connect EP and/or --listen EP (or --session FILE)")
    return SessionConfig(mode=mode, connect=tuple(args.connect), listen=tuple(args.listen))


def _passphrase(args: argparse.Namespace) -> bytes | None:
    from skyseal.cli._keys import _passphrase as passphrase  # noqa: PLC0415 - one reader

    return passphrase(args)


@contextlib.contextmanager
def _open_node(args: argparse.Namespace) -> Iterator[_Node]:
    import os  # noqa: PLC0415

    from skyseal.keyring import Keystore, PolicyAuthorizer, default_root  # noqa: PLC0415
    from skyseal.transport import (  # noqa: PLC0415
        NodeOptions,
        NoTrustSourceError,
        SecureNode,
        Session,
        TrustSync,
    )

    root = args.keystore or default_root(os.environ)
    ks = Keystore(root)
    names = ks.node_names()
    if args.node:
        name = args.node
    elif len(names) == 1:
        name = names[0]
    elif not names:
        raise CliError(f"{root}: no node identity here (skyseal keys new-node, or enroll)")
    else:
        raise CliError(f"{root} holds several nodes ({', '.join(names)}): pick one with --node")
    identity = ks.load_node(name, passphrase=_passphrase(args))
    if identity.certificate is None:
        raise CliError(f"node {name!r} has no certificate yet (skyseal keys issue, or enroll)")
    trust, policies = ks.trust(), ks.policies()
    config = _session_config(args)
    options = NodeOptions(static_trust=bool(args.static_trust))
    with Session(config) as session:
        # the node follows this sync (which records updates in the keystore), and refuses
        # to start when no key service answers, unless --static-trust
        sync = None if options.static_trust else TrustSync(session, trust, policies, keystore=ks)
        with sync or contextlib.nullcontext():
            try:
                node = SecureNode(session, identity, trust, PolicyAuthorizer(policies),
                                  policies=policies, trust_sync=sync, options=options)
            except NoTrustSourceError as exc:
                raise CliError(f"{exc} (here: --static-trust)") from None
            with node:
                yield _Node(node=node, name=name, sync=sync)


def _on_sigterm(signum: int, frame: object) -> None:
    raise _Stop


def _payload(args: argparse.Namespace) -> tuple[bytes, str]:
    if not args.msg_type:
        return args.data.encode("utf-8"), "text/plain"
    from skyseal.bridge_ros2 import MessageError, from_data, message_type  # noqa: PLC0415

    try:
        mtype = message_type(args.msg_type)
        data = yaml.safe_load(args.data) if args.data.strip() else {}
        msg = from_data(mtype, data)
    except yaml.YAMLError as exc:
        raise CliError(f"DATA is not YAML: {exc}") from exc
    except MessageError as exc:
        raise CliError(str(exc)) from exc
    return mtype.serialize(msg), mtype.content_type


def _suite_arg(name: str | None) -> str | None:
    """``pub --suite``: a known encrypting suite's name, or ``None`` for the node's default."""
    if name is None:
        return None
    from skyseal.crypto import EnvelopeValueError, suite_by_name  # noqa: PLC0415 - light CLI start

    try:
        suite = suite_by_name(name)
    except EnvelopeValueError as exc:
        raise CliError(f"--suite: {exc}") from None
    if not suite.encrypted:
        raise CliError(f"--suite: {name} does not encrypt; pub seals for the policy's readers")
    return suite.name


def _pub(args: argparse.Namespace) -> int:
    if args.rate is not None and args.rate <= 0:
        raise CliError("--rate must be positive")
    if args.count is not None and args.count < 1:
        raise CliError("--count must be at least 1")
    payload, ctype = _payload(args)
    suite = _suite_arg(args.suite)
    count = args.count if args.count is not None else (None if args.rate else 1)
    signal.signal(signal.SIGTERM, _on_sigterm)
    sent = 0
    try:
        with _open_node(args) as n:
            pub = n.node.publisher(args.keyexpr, content_type=ctype, suite=suite)
            time.sleep(max(0.0, args.wait))  # let routes to subscribers form
            period = 1.0 / args.rate if args.rate else 0.0
            next_at = time.monotonic()
            while count is None or sent < count:
                seq = pub.put(payload)
                sent += 1
                print(f"publishing #{seq} on {args.keyexpr} ({len(payload)} B, {ctype})",
                      flush=True)
                if count is not None and sent >= count:
                    break
                next_at += period
                time.sleep(max(0.0, next_at - time.monotonic()))
            time.sleep(0.05)  # give the last sample to the link before closing
    except (KeyboardInterrupt, _Stop):
        print(f"skyseal pub: stopped after {sent} samples", file=sys.stderr)
    return 0


def _print_message(m: Any, mtype: Any) -> None:
    head = (f"--- {m.keyexpr}  from {m.sender} ({m.role})  seq {m.seq}  "
            f"suite {m.suite}")
    print(head)
    if mtype is not None:
        from skyseal.bridge_ros2 import MessageError, to_data  # noqa: PLC0415

        try:
            print(yaml.safe_dump(to_data(mtype.deserialize(m.payload)), sort_keys=False,
                                 default_flow_style=None).rstrip())
        except MessageError:
            print(f"<{len(m.payload)} bytes that are not a {mtype.name}>")
        return
    try:
        print(m.payload.decode("utf-8"))
    except UnicodeDecodeError:
        print(m.payload.hex())


def _echo(args: argparse.Namespace) -> int:
    if args.count is not None and args.count < 1:
        raise CliError("--count must be at least 1")
    mtype = None
    ctype = None
    if args.msg_type:
        from skyseal.bridge_ros2 import MessageError, message_type  # noqa: PLC0415

        try:
            mtype = message_type(args.msg_type)
        except MessageError as exc:
            raise CliError(str(exc)) from exc
        ctype = mtype.content_type
    received = 0
    done = threading.Event()
    listening = threading.Event()

    def stop(signum: int, frame: object) -> None:
        # Ctrl-C or SIGTERM: while listening, end the loop and close in order (raised
        # at an arbitrary point, e.g. inside the node's close, a KeyboardInterrupt could
        # leave Zenoh's threads running and the process hanging); before, stop at once
        done.set()
        if not listening.is_set():
            raise _Stop

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    suites = tuple(s for s in args.suites.split(",") if s) if args.suites else None
    rejected: dict[str, int] = {}
    try:
        with _open_node(args) as n:
            sub = n.node.subscriber(args.keyexpr, content_type=ctype, suites=suites)
            listening.set()
            print(f"skyseal echo: {n.name} listening on {args.keyexpr}", file=sys.stderr,
                  flush=True)
            try:
                while not done.is_set():
                    try:
                        m = sub.recv(timeout=0.2)
                    except TimeoutError:
                        continue
                    _print_message(m, mtype)
                    sys.stdout.flush()
                    received += 1
                    if args.count is not None and received >= args.count:
                        break
            finally:
                rejected = dict(n.node.metrics.snapshot().get("rejected", {}))
    except (KeyboardInterrupt, _Stop):
        pass
    shown = ", ".join(f"{k} {v}" for k, v in sorted(rejected.items()) if v) or "none"
    print(f"skyseal echo: {received} verified, rejected: {shown}", file=sys.stderr)
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``pub`` and ``echo``."""
    p = sub.add_parser("pub", help="seal and publish samples on a key expression",
                       description="Seal DATA as this node and publish it on KEYEXPR: text, or "
                                   "with --type a ROS 2 message given in YAML (like ros2 topic "
                                   "pub). Recipients are everyone the policy lets subscribe.",
                       epilog=_EXAMPLES_PUB, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("keyexpr", metavar="KEYEXPR", help="exact key expression to publish on")
    p.add_argument("data", metavar="DATA", help="text, or YAML fields with --type")
    p.add_argument("--rate", type=float, metavar="HZ", help="publish repeatedly at this rate")
    p.add_argument("--count", type=int, metavar="N",
                   help="publish N samples (default: 1, or forever with --rate)")
    p.add_argument("--wait", type=float, default=0.5, metavar="S",
                   help="seconds to wait for routes before the first sample (default 0.5)")
    p.add_argument("--suite", metavar="NAME",
                   help="sealing suite: default the node's per-message-signed one (ed25519, "
                        "p256 or pq); ed25519-stream (p256-stream, pq-stream) signs only the "
                        "stream's key announcement (docs/envelope-v1.md §3.3); the receiving "
                        "route must accept it")
    _common(p)
    p.set_defaults(func=_pub)

    e = sub.add_parser("echo", help="print verified samples of a key expression",
                       description="Subscribe as this node, print every sample that verifies "
                                   "(sender, sequence, and the message in YAML with --type); "
                                   "rejections are counted and summarised on exit.",
                       epilog=_EXAMPLES_ECHO, formatter_class=argparse.RawDescriptionHelpFormatter)
    e.add_argument("keyexpr", metavar="KEYEXPR", help="key expression, wildcards allowed")
    e.add_argument("--count", type=int, metavar="N", help="exit after N samples")
    e.add_argument("--suites", metavar="LIST",
                   help="accepted suites, comma-separated (default: the node's encrypting one)")
    _common(e)
    e.set_defaults(func=_echo)
