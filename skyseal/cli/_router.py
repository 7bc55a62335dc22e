"""``skyseal router``: run a Zenoh router in this process until SIGINT or SIGTERM.

There is no ``zenohd`` on PyPI; :class:`skyseal.transport.Router` is a full
Zenoh router (TLS, access control) opened with ``zenoh.open``. The command is
also runnable on its own as ``python -m skyseal.cli._router --config FILE``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from skyseal.cli import CliError
from skyseal.errors import SkysealError

__all__ = ["register"]

_EPILOG = """\
Prints one line when ready:
  skyseal router: listening on tls/127.0.0.1:7447 (zid ...)
and exits 0 on SIGINT/SIGTERM; a bad configuration or a busy port is one line
on stderr and exit status 2. A configuration that leaves something open
(an endpoint without TLS, no access control, the admin space or multicast
scouting on) is named in one warning line on stderr first. A plain --listen
endpoint on an address other than loopback is refused unless --insecure.

examples:
  skyseal keys zenoh-config --out zenoh --router-listen tls/127.0.0.1:7447
  skyseal router --config zenoh/router.json5
  skyseal router --listen tcp/127.0.0.1:7447      # no TLS, no access control: local tests only
"""


def _cmd_router(args: argparse.Namespace) -> int:
    from skyseal.transport import SessionConfig, TransportError  # noqa: PLC0415
    from skyseal.transport._router import Router, run_router  # noqa: PLC0415

    tls = [ep for ep in args.listen or () if ep.partition("/")[0] in ("tls", "quic")]
    if tls:
        raise CliError(f"--listen {tls[0]}: a tls/ or quic/ listener needs certificates, which "
                       "--listen cannot give: use --config FILE (router.json5 from `skyseal keys "
                       "zenoh-config --help`)")

    def factory() -> Router:
        if args.config:
            return Router.from_file(args.config)
        return Router.from_config(SessionConfig(mode="router", listen=tuple(args.listen),
                                                allow_insecure=args.insecure))

    try:
        return run_router(factory)
    except TransportError as exc:
        raise CliError(" ".join(str(exc).split())) from None


_HELP = "run a Zenoh router (mTLS and access control from its config) until a signal"


def _arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--config", metavar="FILE",
                     help="Zenoh JSON5 router config (e.g. router.json5 from `skyseal keys "
                          "zenoh-config`)")
    src.add_argument("--listen", action="append", metavar="EP",
                     help="listen endpoint without a config file, e.g. tcp/127.0.0.1:7447 "
                          "(repeatable; no access control: for local tests)")
    p.add_argument("--insecure", action="store_true",
                   help="with --listen: accept a plain (non-TLS) endpoint on an address other "
                        "than loopback (warned about)")
    p.set_defaults(func=_cmd_router)


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the ``router`` command to the ``skyseal`` parser."""
    p = sub.add_parser("router", help=_HELP, description=_HELP[:1].upper() + _HELP[1:] + ".",
                       epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    _arguments(p)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m skyseal.cli._router``: the ``router`` command alone, same exit statuses."""
    p = argparse.ArgumentParser(prog="skyseal router",
                                description=_HELP[:1].upper() + _HELP[1:] + ".",
                                epilog=_EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    _arguments(p)
    args = p.parse_args(argv)
    try:
        return int(args.func(args))
    except (SkysealError, OSError) as exc:
        print(f"skyseal: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover - run as a process in tests
    raise SystemExit(main())
