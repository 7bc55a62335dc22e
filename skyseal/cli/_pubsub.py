"""``skyseal pub`` and ``skyseal echo``: like ``ros2 topic pub/echo``, over sealed Zenoh.

Both run as one node of a keystore (``--keystore``, ``--node``), trust what
that keystore trusts, and keep its policy and revocations current from the key
service (``@skyseal/ks/...``); unknown senders' certificates are fetched from
it on demand. With no key service answering they refuse to start, unless
``--static-trust`` says to run on the keystore's trust as it is.

Nothing is dropped without a word: ``pub`` refuses a key its node may not
publish on (``--force`` sends anyway) and warns when the router config generated
next to ``--config`` drops it; ``echo`` warns when its node may not read the key
expression, and says each rejection as it happens.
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

from skyseal.cli import CliError

__all__ = ["register"]

_EXAMPLES_PUB = """\
examples:
  skyseal pub fleet/uav1/cmd/land "land now" --once --keystore gcs --connect tcp/127.0.0.1:7447
  skyseal pub fleet/uav1/cmd/trajectory_setpoint px4_msgs/TrajectorySetpoint \\
      "{position: [0, 0, -5], velocity: [.nan, .nan, .nan], yaw: 1.57}" \\
      -r 50 --keystore gcs --connect tcp/127.0.0.1:7447
  skyseal pub fleet/uav1/cmd/vehicle_command --type px4_msgs/VehicleCommand \\
      --file command.yaml --times 3 --keystore gcs --config zenoh/gcs1.toml
  head -c 64 /dev/urandom | skyseal pub fleet/uav1/cmd/blob - -1 --keystore gcs \\
      --connect tcp/127.0.0.1:7447
"""
_EXAMPLES_ECHO = """\
examples:
  skyseal echo 'fleet/uav1/cmd/**' --keystore uav1 --listen tcp/127.0.0.1:7447
  skyseal echo fleet/uav1/cmd/trajectory_setpoint --field position \\
      --keystore uav1 --connect tcp/127.0.0.1:7447 --count 10
"""


class _Stop(Exception):
    """Raised in the main thread by SIGTERM, like Ctrl-C."""


@dataclass
class _Node:
    node: Any
    name: str
    trust: Any
    policies: Any
    identity: Any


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
    z.add_argument("--config", metavar="FILE", type=Path,
                   help="session TOML (mode, endpoints, tls), e.g. one skyseal keys "
                        "zenoh-config wrote; overrides the flags above")
    z.add_argument("--session", dest="config", metavar="FILE", type=Path,
                   help=argparse.SUPPRESS)  # the earlier name of --config
    p.add_argument("--type", metavar="TYPE", dest="msg_type",
                   help="ROS 2 message type, pkg/msg/Type or pkg/Type, e.g. "
                        "px4_msgs/TrajectorySetpoint")
    g.add_argument("--static-trust", action="store_true",
                   help="run without a key service: trust, policy and revocations stay as the "
                        "keystore has them (revocations published later are NOT followed)")


def _session_config(args: argparse.Namespace) -> Any:
    from skyseal.transport import Mode, SessionConfig  # noqa: PLC0415 - lazy: keep start-up light

    if args.config is not None:
        return SessionConfig.from_file(args.config)
    mode: Mode = args.mode or ("client" if args.connect and not args.listen else "peer")
    if not args.connect and not args.listen:
        raise CliError("give --connect EP and/or --listen EP (or --config FILE)")
    return SessionConfig(mode=mode, connect=tuple(args.connect), listen=tuple(args.listen))


def _passphrase(args: argparse.Namespace) -> bytes | None:
    from skyseal.cli._keys import _passphrase as passphrase  # noqa: PLC0415 - one reader

    return passphrase(args)


def _pick_node(args: argparse.Namespace) -> tuple[Any, str]:
    """The keystore and the name of the node to act as."""
    import os  # noqa: PLC0415 - lazy: keep start-up light

    from skyseal.keyring import Keystore, default_root  # noqa: PLC0415 - lazy: keep start-up light

    root = args.keystore or default_root(os.environ)
    ks = Keystore(root)
    names = ks.node_names()
    if args.node:
        return ks, args.node
    if len(names) == 1:
        return ks, names[0]
    if not names:
        raise CliError(f"{root}: no node identity here (skyseal keys new-node, or enroll)")
    raise CliError(f"{root} holds several nodes ({', '.join(names)}): pick one with --node")


@contextlib.contextmanager
def _open_node(args: argparse.Namespace, ks: Any, name: str, config: Any) -> Iterator[_Node]:
    from skyseal.keyring import PolicyAuthorizer  # noqa: PLC0415 - lazy: keep start-up light
    from skyseal.transport import (  # noqa: PLC0415 - lazy: keep start-up light
        NodeOptions,
        NoTrustSourceError,
        SecureNode,
        Session,
        TrustSync,
    )

    identity = ks.load_node(name, passphrase=_passphrase(args))
    if identity.certificate is None:
        raise CliError(f"node {name!r} has no certificate yet (skyseal keys issue, or enroll)")
    trust, policies = ks.trust(), ks.policies()
    authorizer = PolicyAuthorizer(policies)
    options = NodeOptions(static_trust=bool(args.static_trust))
    with Session(config) as session:
        # the node follows this sync (which records updates in the keystore), and refuses
        # to start when no key service answers, unless --static-trust
        sync = None if options.static_trust else TrustSync(session, trust, policies, keystore=ks)
        with sync or contextlib.nullcontext():
            try:
                node = SecureNode(session, identity, trust, authorizer,
                                  policies=policies, trust_sync=sync, options=options)
            except NoTrustSourceError as exc:
                raise CliError(f"{exc} (here: --static-trust)") from None
            with node:
                yield _Node(node=node, name=name, trust=trust, policies=policies,
                            identity=identity)


def _on_sigterm(signum: int, frame: object) -> None:
    raise _Stop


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
    from skyseal.cli import _pubsub_checks as checks  # noqa: PLC0415 - lazy: keep start-up light
    from skyseal.cli import _pubsub_data as pd  # noqa: PLC0415 - lazy: keep start-up light

    if not args.rate > 0:
        raise CliError("--rate must be positive")
    if args.times is not None and args.times < 1:
        raise CliError("--times must be at least 1")
    positionals = [a for a in (args.data, args.data2) if a is not None]
    type_arg, data = pd.split_data(positionals, args.msg_type)
    mtype = pd.message_type(type_arg) if type_arg else None
    payload, ctype = pd.pub_payload(pd.read_data(data, args.file), mtype)
    suite = _suite_arg(args.suite)
    count = 1 if args.once else args.times  # None: until stopped, like ros2 topic pub
    ks, name = _pick_node(args)
    config = _session_config(args)
    if args.config is not None:
        drop = checks.router_acl_drop(args.config, config, name, args.keyexpr)
        if drop:
            print(f"skyseal pub: warning: {drop}", file=sys.stderr, flush=True)
    signal.signal(signal.SIGTERM, _on_sigterm)
    sent = 0
    try:
        with _open_node(args, ks, name, config) as n:
            refusal = checks.publish_refusal(n.trust, n.policies, n.identity, args.keyexpr)
            if refusal and not args.force:
                raise CliError(f"{refusal}; --force sends it anyway")
            if refusal:
                print(f"skyseal pub: --force: {refusal}", file=sys.stderr, flush=True)
            pub = n.node.publisher(args.keyexpr, content_type=ctype, suite=suite)
            time.sleep(max(0.0, args.wait))  # let routes to subscribers form
            period = 1.0 / args.rate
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


def _echo(args: argparse.Namespace) -> int:
    from skyseal.cli import _pubsub_checks as checks  # noqa: PLC0415 - lazy: keep start-up light
    from skyseal.cli import _pubsub_data as pd  # noqa: PLC0415 - lazy: keep start-up light

    if args.count is not None and args.count < 1:
        raise CliError("--count must be at least 1")
    count = 1 if args.once else args.count
    mtype = pd.message_type(args.msg_type) if args.msg_type else None
    fmt = pd.EchoFormat(mtype, field=args.field, verbose=args.verbose)
    fmt.check_field()
    ks, name = _pick_node(args)
    config = _session_config(args)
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
    summary = "none"
    said: set[tuple[str, str, str]] = set()

    def say(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    try:
        with _open_node(args, ks, name, config) as n:
            warning = checks.read_warning(n.trust, n.policies, n.identity, args.keyexpr)
            if warning:
                say(f"skyseal echo: warning: {warning}")
            # every content type is taken and checked here, after verification, so a
            # wrong --type is said with the type that came (the route would only count it)
            sub = n.node.subscriber(args.keyexpr, suites=suites)
            watch = checks.RejectWatch(n.node, n.trust)
            listening.set()
            say(f"skyseal echo: {n.name} listening on {args.keyexpr}")
            polled = time.monotonic()
            try:
                while not done.is_set():
                    if time.monotonic() - polled >= 0.2:
                        polled = time.monotonic()
                        for line in watch.poll():
                            say(line)
                    try:
                        m = sub.recv(timeout=0.2)
                    except TimeoutError:
                        continue
                    if mtype is not None and m.content_type != mtype.content_type:
                        watch.extra["wrong_content_type"] += 1
                        seen = (m.keyexpr, m.sender, m.content_type)
                        if seen not in said and len(said) < 64:
                            said.add(seen)
                            say(f"skyseal echo: {m.keyexpr} from {m.sender}: content type "
                                f"{m.content_type or '(none)'}, not --type's "
                                f"{mtype.content_type}; not shown (wrong_content_type)")
                        continue
                    sys.stdout.write(fmt.render(m))
                    sys.stdout.flush()
                    received += 1
                    if count is not None and received >= count:
                        break
            finally:
                for line in watch.poll():
                    say(line)
                summary = watch.summary()
    except (KeyboardInterrupt, _Stop):
        pass
    say(f"skyseal echo: {received} verified, rejected: {summary}")
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``pub`` and ``echo``."""
    p = sub.add_parser("pub", help="seal and publish samples on a key expression",
                       description="Seal DATA as this node and publish it on KEYEXPR, like ros2 "
                                   "topic pub: every 1/RATE s until stopped, or --once, or "
                                   "--times N. DATA is text (sent as the bytes given), or with "
                                   "a type the message's fields in YAML (default {}); - reads "
                                   "it from stdin. Recipients are everyone the policy lets "
                                   "subscribe. A key this node's grants do not let it publish "
                                   "on (or a revoked node) is refused, as receivers would.",
                       epilog=_EXAMPLES_PUB, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("keyexpr", metavar="KEYEXPR", help="exact key expression to publish on")
    p.add_argument("data", metavar="TYPE", nargs="?",
                   help="ROS 2 message type, as ros2 topic pub's TOPIC TYPE VALUES (or --type); "
                        "given alone, it is DATA unless it reads as a type name")
    p.add_argument("data2", metavar="DATA", nargs="?",
                   help="text, or the message's fields in YAML; - reads stdin")
    p.add_argument("--file", metavar="PATH", type=Path,
                   help="read DATA from this file (any bytes; YAML with a type)")
    p.add_argument("-r", "--rate", type=float, metavar="HZ", default=1.0,
                   help="publishing rate (default 1, as ros2 topic pub)")
    once = p.add_mutually_exclusive_group()
    once.add_argument("-1", "--once", action="store_true", help="publish one sample and exit")
    once.add_argument("-t", "--times", type=int, metavar="N",
                      help="publish N samples and exit (default: until Ctrl-C)")
    once.add_argument("--count", dest="times", type=int, help=argparse.SUPPRESS)  # old name
    p.add_argument("--wait", type=float, default=0.5, metavar="S",
                   help="seconds to wait for routes before the first sample (default 0.5)")
    p.add_argument("--force", action="store_true",
                   help="send even what receivers reject under the policy or a revocation "
                        "(e.g. to test a receiver's rejection)")
    p.add_argument("--suite", metavar="NAME",
                   help="sealing suite: default the node's per-message-signed one (ed25519, "
                        "p256 or pq); ed25519-stream (p256-stream, pq-stream) signs only the "
                        "stream's key announcement (docs/envelope-v1.md §3.3); the receiving "
                        "route must accept it")
    _common(p)
    p.set_defaults(func=_pub)

    e = sub.add_parser("echo", help="print verified samples of a key expression",
                       description="Subscribe as this node and print every sample that "
                                   "verifies, like ros2 topic echo: one block-style YAML "
                                   "document per message, each ended by a --- line, the "
                                   "message decoded as the ROS type its content type names "
                                   "(or --type's), the key, sender, sequence and suite in a # "
                                   "comment before it (fields with --verbose). Each rejection "
                                   "is said on stderr as it happens and summarised on exit.",
                       epilog=_EXAMPLES_ECHO, formatter_class=argparse.RawDescriptionHelpFormatter)
    e.add_argument("keyexpr", metavar="KEYEXPR", help="key expression, wildcards allowed")
    e.add_argument("--count", type=int, metavar="N", help="exit after N samples")
    e.add_argument("--once", action="store_true", help="exit after one sample")
    e.add_argument("--field", metavar="NAME",
                   help="print only this field of each message (dots for sub-fields and "
                        "list items, e.g. position.2)")
    e.add_argument("--verbose", action="store_true",
                   help="metadata as fields (keyexpr, sender, role, seq, suite, content_type, "
                        "timestamp_us) with the message under message:")
    e.add_argument("--suites", metavar="LIST",
                   help="accepted suites, comma-separated (default: the node's encrypting one)")
    _common(e)
    e.set_defaults(func=_echo)
