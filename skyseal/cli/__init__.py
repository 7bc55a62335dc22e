"""The ``skyseal`` command: thin argument handling over the packages.

Each command group lives in its own private module with a ``register``
function that adds its sub-parser. Errors a user can cause end as one line on
stderr and a non-zero exit status, never as a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from skyseal.errors import SkysealError

__all__ = ["CliError", "main"]


class CliError(SkysealError):
    """A user-facing failure: printed as ``skyseal: <message>``, exit status 2."""


def _parser() -> argparse.ArgumentParser:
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
    """Run the command line; returns the process exit status."""
    parser = _parser()
    args = parser.parse_args(argv)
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
