"""``skyseal keyservice`` and ``skyseal enroll``: key distribution and onboarding over Zenoh.

``keyservice`` runs on the authority's machine: it serves the fleet's
certificates, policy and CRL from an authority keystore, publishes every change
(including ``skyseal keys revoke`` run from another terminal), and enrolls new
nodes that hold a token from ``skyseal keys enroll-token``. ``enroll`` runs on
the new node: it generates the node's keys locally (unless the keystore has
them already), enrolls, and installs certificate, authority, policy and CRL in
the node's keystore. Protocol and key expressions: docs/keyservice.md.

Also runnable on its own: ``python -m skyseal.cli._keyservice keyservice ...``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import shlex
import signal
import sys
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

from skyseal.cli import CliError
from skyseal.errors import SkysealError

if TYPE_CHECKING:
    from skyseal.keyring import Keystore
    from skyseal.transport import KeyServiceEvent, Mode, SessionConfig

__all__ = ["main", "register"]

_KS_HELP = "serve the fleet's certificates, policy and CRL over Zenoh and enroll new nodes"
_KS_EPILOG = """\
Runs until Ctrl-C or SIGTERM. Prints one line when ready:
  ready: authority 'NAME' (pin ...), N certificates, enrollment on, listening on EP
then one line per enrollment, refused enrollment, revocation and policy change,
e.g. `enrolled uav7 role=uav serial=... token=...`. Revocations made meanwhile
with `skyseal keys revoke` (same keystore) are picked up and published within
about a second.

examples:
  skyseal keyservice --keystore ~/fleet --listen tcp/0.0.0.0:7447
  skyseal keyservice --keystore ~/fleet --connect tls/router:7447 --config zenoh.toml
"""

_ENROLL_HELP = "enroll this node with the fleet's key service using a one-time token"
_ENROLL_EPILOG = """\
The node's keys are generated here (or reused from <keystore>/nodes/NAME) and
never leave it. On success the keystore holds nodes/NAME/node.crt, the pinned
peers/authority.crt, and the fleet's policy and CRL. A refused enrollment (or
one that cannot connect) removes the keys it generated; after a lost reply they
are kept, and the same command run again gets the certificate. A token on the
command line is visible to other local users (ps); prefer --token-file (0600).

exit status: 0 enrolled; 2 with one line on stderr otherwise, e.g.
  skyseal: no reply: no key service answered ... within 10 s
  skyseal: token refused: the enrollment token was already used
  skyseal: pin mismatch: the answering key service's authority ... is not the one the token pins

examples:
  skyseal enroll uav7 --role uav --token-file uav7.token --connect tcp/10.0.0.1:7447
  skyseal enroll gcs2 --role gcs --token sks1-... --connect tcp/127.0.0.1:7447 \\
      --keystore ./gcs2 --timeout 30
"""


# --- shared plumbing ---------------------------------------------------------------------


def _session_args(p: argparse.ArgumentParser, *, default_mode: str) -> None:
    p.add_argument("--listen", action="append", default=[], metavar="EP",
                   help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--connect", action="append", default=[], metavar="EP",
                   help="Zenoh endpoint to connect to (repeatable)")
    p.add_argument("--mode", choices=("peer", "client", "router"), default=None,
                   help=f"Zenoh session mode (default: from --config, else {default_mode})")
    p.add_argument("--config", metavar="FILE",
                   help="session TOML file (mode, endpoints, TLS; see skyseal.transport); "
                        "--listen/--connect/--mode override it")


def _session_config(args: argparse.Namespace, *, default_mode: Mode) -> SessionConfig:
    from skyseal.transport import SessionConfig  # noqa: PLC0415 - keep start-up light

    base = SessionConfig.from_file(args.config) if args.config else None
    listen = tuple(args.listen) or (base.listen if base else ())
    connect = tuple(args.connect) or (base.connect if base else ())
    if not listen and not connect:
        raise CliError("give --listen EP or --connect EP (or a --config file with endpoints)")
    mode: Mode = args.mode or (base.mode if base else default_mode)
    if base is None:
        return SessionConfig(mode=mode, listen=listen, connect=connect)
    return dataclasses.replace(base, mode=mode, listen=listen, connect=connect)


@contextlib.contextmanager
def _stop_on_signals() -> Iterator[threading.Event]:
    stop = threading.Event()

    def handler(signum: int, frame: FrameType | None) -> None:
        del signum, frame
        stop.set()

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _say(line: str) -> None:
    print(line, flush=True)


# --- keyservice --------------------------------------------------------------------------


def _cmd_keyservice(args: argparse.Namespace) -> int:
    from skyseal.cli._keys import (  # noqa: PLC0415 - lazy: keep start-up light
        _authority_passphrase,
        _existing_keystore,
        _hint,
        _hint_passphrase,
    )
    from skyseal.keyring import DEFAULT_NODE_VALIDITY  # noqa: PLC0415 - lazy: keep start-up light
    from skyseal.transport import KeyService, Session, TransportError  # noqa: PLC0415 - lazy: keep start-up light

    ks = _existing_keystore(args)
    if not ks.has_authority():
        raise CliError(f"{ks.root} holds no fleet authority (create one with "
                       f"`{_hint(args, 'keys', 'init-authority', secret=True)}`)")
    config = _session_config(args, default_mode="peer")

    def report(event: KeyServiceEvent) -> None:
        _say(str(event))

    with _hint_passphrase():
        passphrase = _authority_passphrase(ks, args)
        ks.load_authority(passphrase=passphrase)  # fail before opening anything
    with _stop_on_signals() as stop:
        try:
            session = Session(config)
        except TransportError as exc:
            raise CliError(' '.join(str(exc).split())) from None  # one line, endpoint named
        with session:
            service = KeyService.from_keystore(
                session, ks, passphrase=passphrase, publish_interval=args.interval,
                node_validity=args.validity_days or DEFAULT_NODE_VALIDITY, on_event=report,
            )
            with service:
                auth = service.authority
                # a client fails to open unless it connected; a peer retries in the
                # background, so it cannot say it is connected
                where = (f"listening on {', '.join(config.listen)}" if config.listen
                         else f"connected to {', '.join(config.connect)}"
                         if config.mode == "client"
                         else f"connecting to {', '.join(config.connect)} (retried until "
                              "it answers)")
                _say(f"ready: authority {auth.name!r} (pin {auth.pin}), "
                     f"{len(service.certificates())} certificates, enrollment on, {where}")
                while not stop.wait(0.5):
                    pass
                counts = service.counters()
    refused = sum(v for k, v in counts.items() if k.startswith("refused_"))
    _say(f"stopped: {counts.get('enrolled', 0)} enrolled, {refused} refused, "
         f"{counts.get('served', 0)} look-ups served")
    return 0


# --- enroll --------------------------------------------------------------------------------


def _read_token(args: argparse.Namespace) -> str:
    if args.token is not None:
        return str(args.token)
    from skyseal.keyring._files import read_private  # noqa: PLC0415 - the file rule

    path = str(args.token_file)
    if path == "-":
        return sys.stdin.readline().strip()
    try:  # a one-time secret: a private file (docs/keystore.md §3)
        return read_private(Path(path), what="token file").decode("ascii").strip()
    except UnicodeDecodeError:
        raise CliError(f"cannot read token file {path}: not a token file") from None


def _cmd_enroll(args: argparse.Namespace) -> int:
    from skyseal.cli._keys import _hint_passphrase, _keystore, _passphrase  # noqa: PLC0415 - lazy: keep start-up light
    from skyseal.keyring import (  # noqa: PLC0415 - lazy: keep start-up light
        EnrollmentError,
        EnrollmentToken,
        KeystoreNotFoundError,
        NodeIdentity,
    )
    from skyseal.transport import (  # noqa: PLC0415 - lazy: keep start-up light
        BadReplyError,
        EnrollmentRefusedError,
        NoReplyError,
        PinMismatchError,
        Session,
        TransportError,
        enroll,
    )
    from skyseal.transport._ksproto import EnrollStatus  # noqa: PLC0415 - lazy: keep start-up light

    try:
        token = EnrollmentToken.parse(_read_token(args))
    except EnrollmentError as exc:
        raise CliError(str(exc)) from None
    ks = _keystore(args)
    try:
        trusted = ks.trusted_authority()
    except KeystoreNotFoundError:
        trusted = None
    if trusted is not None and not token.pins(trusted):
        raise CliError(f"pin mismatch: {ks.root} already trusts authority {trusted.name!r} "
                       f"(pin {trusted.pin}); the token pins {token.authority_pin}")
    config = _session_config(args, default_mode="client" if not args.listen else "peer")
    passphrase = _passphrase(args)
    d = ks.node_dir(args.name)
    made: list[Path] | None = None  # set when this run makes the keys: what to remove on failure
    if (d / "signing.key").exists():
        with _hint_passphrase():
            identity = ks.load_node(args.name, passphrase=passphrase)
        if identity.certificate is not None:
            raise CliError(f"node {args.name!r} in {ks.root} is enrolled already "
                           f"({d / 'node.crt'})")
        if identity.role != args.role:
            raise CliError(f"node {args.name!r} in {ks.root} has keys for role "
                           f"{identity.role!r} and no certificate (left by an enrollment that "
                           f"did not finish); if the token is for role {args.role!r}, remove "
                           f"them and run this again: rm -r {shlex.quote(str(d))}")
        _say(f"using the keys of node {args.name!r} in {d}")
    else:
        made = [p for p in (ks.root, ks.nodes_dir) if not p.exists()]
        family = args.family or (trusted.family.value if trusted is not None else "ed25519")
        identity = NodeIdentity.generate(args.name, role=args.role, family=family)
        ks.create_node(identity, passphrase=passphrase)
        _say(f"generated {identity.family.value} keys for node {args.name!r} in {d}")

    def failed(why: str, *, issued_maybe: bool) -> CliError:
        """The error; a run's own keys are removed unless a certificate may exist for them."""
        if made is None:
            return CliError(why)
        if issued_maybe:
            return CliError(f"{why}; the keys in {d} are kept: run the same command again "
                            "(a key service that issued a certificate for them sends it again)")
        _discard(ks, args.name, made)
        return CliError(f"{why}; the keys generated for {args.name!r} were removed")

    try:
        session = Session(config)
    except TransportError as exc:  # nothing was sent
        raise failed(f"cannot connect: {' '.join(str(exc).split())}", issued_maybe=False
                     ) from None
    try:
        with session:
            result = enroll(session, identity, token, timeout=args.timeout)
    except NoReplyError as exc:
        raise failed(f"no reply: {exc}", issued_maybe=True) from None
    except EnrollmentRefusedError as exc:
        maybe = exc.status in (EnrollStatus.BUSY, EnrollStatus.UNAVAILABLE)
        raise failed(f"token refused: {exc}", issued_maybe=maybe) from None
    except PinMismatchError as exc:
        raise failed(f"pin mismatch: {exc}", issued_maybe=True) from None
    except BadReplyError as exc:
        raise failed(f"bad reply: {exc}", issued_maybe=True) from None
    except TransportError as exc:
        raise failed(f"zenoh: {' '.join(str(exc).split())}", issued_maybe=True) from None
    path = result.save(ks)
    cert = result.certificate
    policy = f"policy serial {result.policy.serial}" if result.policy else "no policy yet"
    crl = f"CRL number {result.revocations.number}" if result.revocations else "no CRL yet"
    _say(f"enrolled {cert.name!r} (role {cert.role}): certificate {path} (serial "
         f"{cert.serial_hex}, sender id {cert.sender_id.hex()})")
    _say(f"trusting authority {result.authority.name!r} (pin {result.authority.pin}); "
         f"{policy}; {crl}")
    return 0


def _discard(ks: Keystore, name: str, made: list[Path]) -> None:
    """Remove node ``name``'s uncertified keys and the directories ``made`` for them."""
    ks.discard_node(name)
    for p in reversed(made):  # nodes/ then the keystore root, if this run made them
        with contextlib.suppress(OSError):
            p.rmdir()  # only when empty


# --- registration --------------------------------------------------------------------------


def _keyservice_args(p: argparse.ArgumentParser) -> None:
    from skyseal.cli._keys import _days  # noqa: PLC0415 - lazy: keep start-up light

    p.add_argument("--keystore", metavar="DIR",
                   help="the authority's keystore (default: $SKYSEAL_KEYSTORE, else "
                        "~/.local/share/skyseal)")
    p.add_argument("--passphrase-file", metavar="FILE",
                   help="file holding the authority key's passphrase (default: "
                        "$SKYSEAL_PASSPHRASE, else none)")
    _session_args(p, default_mode="peer")
    p.add_argument("--interval", type=_seconds, default=1.0, metavar="S",
                   help="seconds between periodic publications of CRL and policy (default: 1)")
    p.add_argument("--validity-days", type=_days, metavar="N", default=None,
                   help="lifetime of certificates issued by enrollment (default: 365)")
    p.set_defaults(func=_cmd_keyservice)


def _enroll_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("name", metavar="NAME", help="this node's name (the token's)")
    p.add_argument("--role", required=True, help="this node's role (the token's)")
    tok = p.add_mutually_exclusive_group(required=True)
    tok.add_argument("--token", metavar="TOKEN", help="the sks1-... token")
    tok.add_argument("--token-file", metavar="FILE", help="file holding the token ('-': stdin)")
    p.add_argument("--keystore", metavar="DIR",
                   help="this node's keystore (default: $SKYSEAL_KEYSTORE, else "
                        "~/.local/share/skyseal)")
    p.add_argument("--passphrase-file", metavar="FILE",
                   help="passphrase for the node's private keys (default: $SKYSEAL_PASSPHRASE, "
                        "else none)")
    p.add_argument("--family", choices=("ed25519", "p256", "pq"), default=None,
                   help="key family for new keys (default: the trusted authority's, else "
                        "ed25519)")
    _session_args(p, default_mode="client, or peer with --listen")
    p.add_argument("--timeout", type=_seconds, default=10.0, metavar="S",
                   help="give up after this many seconds (default: 10)")
    p.set_defaults(func=_cmd_enroll)


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not 0 < value <= 86400:
        raise argparse.ArgumentTypeError("seconds must be above 0 and at most 86400")
    return value


def _add(sub: argparse._SubParsersAction[argparse.ArgumentParser], name: str, help_text: str,
         epilog: str) -> argparse.ArgumentParser:
    return sub.add_parser(name, help=help_text, description=help_text[:1].upper()
                          + help_text[1:] + ".", epilog=epilog,
                          formatter_class=argparse.RawDescriptionHelpFormatter)


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the ``keyservice`` and ``enroll`` commands to the ``skyseal`` parser."""
    _keyservice_args(_add(sub, "keyservice", _KS_HELP, _KS_EPILOG))
    _enroll_args(_add(sub, "enroll", _ENROLL_HELP, _ENROLL_EPILOG))


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m skyseal.cli._keyservice keyservice|enroll ...``, same exit statuses."""
    p = argparse.ArgumentParser(prog="skyseal")
    register(p.add_subparsers(dest="command", metavar="COMMAND", required=True))
    args = p.parse_args(argv)
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        print("skyseal: interrupted", file=sys.stderr)
        return 130
    except (SkysealError, OSError) as exc:
        print(f"skyseal: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover - run as a process in tests
    raise SystemExit(main())
