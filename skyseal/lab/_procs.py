"""Child processes of the demo and the benches: start, wait for a line, talk, stop by pid.

A :class:`Child` runs one command with its stdout piped to a thread that
sorts each line: a line that starts with the child's ``tag`` is a protocol
line (a bench's reply) and goes to a queue; any other line (a ready line,
whatever a library prints) goes to the queue too and is written to the
child's log file, or passed on to this process's stderr when it has none.
The child's stderr goes to the same log (or is inherited).

:meth:`Child.stop` always ends the process it started and only that one, by
pid: it closes the child's stdin, sends ``stop_signal`` (SIGTERM by default;
``None`` to rely on the closed stdin), waits, then SIGKILLs it by pid.
:class:`ProcessGroup` stops every child it started, in reverse order.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Final, Self

__all__ = ["Child", "ProcessGroup", "cpu_seconds"]

_TAIL_CHARS: Final = 1200
_CLK_TCK: Final = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


class Child:
    """One child process; its stdout lines pumped by a thread (see the module docstring).

    Args:
        name: what messages call it.
        argv: the command (built by the harness: this interpreter running skyseal).
        env: its environment (default: this process's).
        log: the file its stderr and untagged stdout lines go to; ``None``: stderr
            is inherited and untagged lines are written to this process's stderr.
        stdin: give it a pipe on stdin (:meth:`send`, :meth:`ask`); else /dev/null.
        tag: the prefix of its protocol lines, or ``None`` for none.
        stop_signal: what :meth:`stop` sends after closing stdin (``None``: nothing).
    """

    def __init__(self, name: str, argv: Sequence[str], *, env: Mapping[str, str] | None = None,
                 log: Path | None = None, stdin: bool = False, tag: str | None = None,
                 stop_signal: int | None = signal.SIGTERM) -> None:
        self.name = name
        self.log = log
        self.tag = tag
        self.stop_signal = stop_signal
        self._logf: IO[str] | None = log.open("w", encoding="utf-8") if log is not None else None
        self.lines: queue.Queue[tuple[bool, str] | None] = queue.Queue()  # (tagged, text)
        try:
            # argv is this interpreter running skyseal itself, built by the harness
            self.proc = subprocess.Popen(  # noqa: S603 - argv built by the harness, no shell
                list(argv), stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
                stdout=subprocess.PIPE, stderr=self._logf,
                env=dict(env) if env is not None else None, text=True, encoding="utf-8",
                errors="replace", bufsize=1)
        except BaseException:
            if self._logf is not None:
                self._logf.close()
            raise
        self._pump = threading.Thread(target=self._read, name=f"lab-{name}-out", daemon=True)
        self._pump.start()

    @property
    def pid(self) -> int:
        """The child's process id."""
        return self.proc.pid

    def alive(self) -> bool:
        """Whether the process still runs."""
        return self.proc.poll() is None

    def _read(self) -> None:
        assert self.proc.stdout is not None
        tag = self.tag
        for line in self.proc.stdout:
            if tag is not None and line.startswith(tag):
                self.lines.put((True, line[len(tag):].rstrip("\n")))
                continue
            self.lines.put((False, line.rstrip("\n")))
            if self._logf is not None:
                self._logf.write(line)
                self._logf.flush()
            else:  # no log of its own: passed on
                sys.stderr.write(line)
        self.lines.put(None)

    def tail(self) -> str:
        """The end of the child's log ("" without one)."""
        if self.log is None or self._logf is None:
            return ""
        with contextlib.suppress(OSError, ValueError):
            self._logf.flush()
        with contextlib.suppress(OSError):
            return self.log.read_text(encoding="utf-8", errors="replace")[-_TAIL_CHARS:]
        return ""

    def _where(self) -> str:
        return f" (log {self.log})" if self.log is not None else ""

    def wait_line(self, accept: Callable[[bool, str], bool], timeout: float, what: str) -> str:
        """The first line from now on for which ``accept(tagged, text)`` holds.

        Raises:
            RuntimeError: the child exited, or no such line came within ``timeout`` s.
        """
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            try:
                item = self.lines.get(timeout=max(0.01, left))
            except queue.Empty:
                if time.monotonic() >= deadline:
                    raise RuntimeError(f"{self.name}: no {what} within {timeout:.0f} s"
                                       f"{self._where()}:\n{self.tail()}") from None
                continue
            if item is None:
                raise RuntimeError(f"{self.name} exited (status {self.proc.wait()}) before "
                                   f"{what}{self._where()}:\n{self.tail()}")
            if accept(*item):
                return item[1]

    def wait_ready(self, pattern: str, timeout: float = 60.0) -> None:
        """Wait for an untagged line matching the regular expression ``pattern``."""
        ready = re.compile(pattern)
        self.wait_line(lambda tagged, s: not tagged and ready.search(s) is not None, timeout,
                       "ready line")

    def send(self, line: str) -> None:
        """Write one line to the child's stdin."""
        assert self.proc.stdin is not None, "started without stdin"
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def ask(self, cmd: str, timeout: float = 20.0) -> Any:
        """Send ``cmd``; the next tagged line, parsed as JSON."""
        self.send(cmd)
        return json.loads(self.wait_line(lambda tagged, _s: tagged, timeout,
                                         f"reply to {cmd!r}"))

    def stop(self, timeout: float = 10.0) -> int | None:
        """End the child (see the module docstring); returns its exit status."""
        if self.proc.stdin is not None:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()
        if self.stop_signal is not None and self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.proc.pid, self.stop_signal)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=timeout)
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=timeout)
        self._pump.join(timeout=5)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        if self._logf is not None:
            self._logf.close()
        return self.proc.returncode


class ProcessGroup:
    """Children started together; on exit (or :meth:`close`) stopped in reverse order."""

    def __init__(self) -> None:
        self.children: list[Child] = []

    def start(self, name: str, argv: Sequence[str], *, ready: str | None = None,
              timeout: float = 60.0, **kw: Any) -> Child:
        """Start a :class:`Child` (keywords as its own); with ``ready``, wait for that line.

        Raises:
            RuntimeError: the child exited, or ``ready`` did not come within ``timeout``
                s (the child is stopped first).
        """
        child = Child(name, argv, **kw)
        self.children.append(child)
        if ready is not None:
            try:
                child.wait_ready(ready, timeout)
            except RuntimeError:
                child.stop()
                raise
        return child

    def close(self) -> None:
        """Stop every child, the last started first."""
        while self.children:
            self.children.pop().stop()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` (all its threads), from /proc; NaN if gone."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return math.nan
    return (int(fields[11]) + int(fields[12])) / _CLK_TCK  # utime, stime (fields 14, 15)
