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
    from typing import Any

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

    class _Version(argparse.Action):
        """``--version``: the installed version, looked up only when asked for (reading
        the distribution's metadata costs every other command 10-15 ms)."""

        def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                     values: object, option_string: str | None = None) -> None:
            print(f"skyseal {_version()}")  # on stdout, as argparse's version action
            parser.exit()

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
    parser.add_argument("--version", action=_Version, nargs=0,
                        help="show the installed version and exit")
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


class _Interrupts:
    """Ctrl-C while :func:`main` runs, noted rather than raised where a raise could be
    lost: while the command modules import (a KeyboardInterrupt raised inside one of
    importlib's callbacks is printed as "Exception ignored" and dropped, and the
    command then runs on), and wherever Python reports one as unraisable.

    In the main thread only (elsewhere nothing changes); :meth:`close` restores the
    signal handler and the unraisable hook it replaced."""

    def __init__(self) -> None:
        import signal  # noqa: PLC0415 - lazy: keep start-up light
        import threading  # noqa: PLC0415 - lazy: keep start-up light

        self.noted = False
        self._signal = signal
        self._old_hook = sys.unraisablehook
        # only where Ctrl-C raises KeyboardInterrupt (Python's default), which close()
        # puts back
        self._active = threading.current_thread() is threading.main_thread() \
            and signal.getsignal(signal.SIGINT) is signal.default_int_handler
        if self._active:
            sys.unraisablehook = self._unraisable
            signal.signal(signal.SIGINT, self._note)

    def _note(self, _signum: int, _frame: object) -> None:
        self.noted = True

    def _unraisable(self, info: Any) -> None:
        if isinstance(info.exc_value, KeyboardInterrupt):
            self.noted = True  # reported once main ends, as an interruption
            return
        self._old_hook(info)

    def raise_from_now_on(self) -> None:
        """The imports are done: Ctrl-C raises KeyboardInterrupt again (at once, if one
        was noted meanwhile)."""
        if self._active:
            self._signal.signal(self._signal.SIGINT, self._signal.default_int_handler)
        if self.noted:
            raise KeyboardInterrupt

    def close(self) -> None:
        if self._active:
            self._signal.signal(self._signal.SIGINT, self._signal.default_int_handler)
            sys.unraisablehook = self._old_hook


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the process exit status.

    Building the parser imports every command module (a few hundred ms): a Ctrl-C
    meanwhile is noted and ends the command once they are imported; from then on
    it raises, and the parsing and the command run inside the handlers below, so
    an early Ctrl-C is one line too.
    """
    interrupts: _Interrupts | None = None
    try:
        try:
            interrupts = _Interrupts()
            parser = _parser()
            interrupts.raise_from_now_on()
            args = parser.parse_args(argv)
            status: int = args.func(args)
            if interrupts.noted:  # one Python could only report as unraisable
                raise KeyboardInterrupt
        finally:  # what is still buffered goes out here, where a closed pipe is handled
            sys.stdout.flush()
            if interrupts is not None:
                interrupts.close()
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
