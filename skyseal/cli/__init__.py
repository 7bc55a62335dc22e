"""The ``skyseal`` command: thin argument handling over the packages.

Each command group lives in its own private module with a ``register``
function that adds its sub-parser. Errors a user can cause end as one line on
stderr and a non-zero exit status, never as a traceback; Ctrl-C ends with
``skyseal: interrupted`` and status 130 from the moment :func:`main` runs,
while the sub-commands are still being imported too.
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING

from skyseal.errors import SkysealError

if TYPE_CHECKING:
    import argparse
    from collections.abc import Sequence

__all__ = ["CliError", "main"]

# Nothing heavier than ``sys`` and ``skyseal.errors`` is imported above: the console
# script imports this module before it calls main(), and a Ctrl-C that lands during that
# import cannot be caught here (it would print Python's traceback).


class CliError(SkysealError):
    """A user-facing failure: printed as ``skyseal: <message>``, exit status 2."""


def _version() -> str:
    """The installed distribution's version (what pip sees), else the package's own."""
    from importlib import metadata  # noqa: PLC0415 - only for --version's help line

    try:
        return metadata.version("skyseal")
    except metadata.PackageNotFoundError:  # run from a source tree that is not installed
        from skyseal import __version__  # noqa: PLC0415 - lazy: keep start-up light

        return __version__


def _parser() -> argparse.ArgumentParser:
    import argparse  # noqa: PLC0415 - lazy: inside main's Ctrl-C handling

    from . import (  # noqa: PLC0415 - lazy: keep start-up light
        _attack,
        _bench,
        _dds,
        _demo,
        _fuzz,
        _gateway,
        _keys,
        _keyservice,
        _pubsub,
        _router,
        _sim,
    )

    parser = argparse.ArgumentParser(
        prog="skyseal",
        description="Signed and encrypted UAV command, control and telemetry over Zenoh.",
    )
    parser.add_argument("--version", action="version", version=f"skyseal {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _keys.register(sub)
    _router.register(sub)
    _keyservice.register(sub)
    _pubsub.register(sub)
    _sim.register(sub)
    _gateway.register(sub)
    _dds.register(sub)
    _demo.register(sub)
    _bench.register(sub)
    _fuzz.register(sub)
    _attack.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the process exit status.

    Building the parser imports every command module (a few hundred ms): that, the
    parsing and the command all run inside the handlers below, so an early Ctrl-C is
    one line too.
    """
    try:
        try:
            args = _parser().parse_args(argv)
            status: int = args.func(args)
        finally:  # what is still buffered goes out here, where a closed pipe is handled
            sys.stdout.flush()
    except KeyboardInterrupt:
        print("skyseal: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader went away (`skyseal keys list | head -1`): stop quietly, as a
        # pipeline expects; stdout goes to /dev/null so the flush at exit is silent too
        import os  # noqa: PLC0415 - only on this path

        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141  # 128 + SIGPIPE, as a shell reports a command a pipe closed on
    except (CliError, SkysealError, OSError) as exc:
        print(f"skyseal: {exc}", file=sys.stderr)
        return 2
    return status


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
