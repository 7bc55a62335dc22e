"""Where each message the gateway published to ROS was, and when: one CSV line each.

``skyseal gateway --trace FILE`` (or ``Gateway.open(trace=)``) writes, for
every message it publishes on an inbound route, the route, the ROS message's
own timestamp field (the key a ROS subscriber can join on), the sender, the
envelope's sequence number and timestamp (the sender's clock when it sealed
it), and the node's :class:`~skyseal.transport.Stamps` (the router's
timestamp, the Zenoh callback, the start of opening, the hand-over to the
route) with the time of the ROS publish. Times are wall seconds with
microseconds; on one host, every process's clock is the same clock, so the
differences are the one-way time each stage took (``skyseal bench flood``
reads them). No payload is written.
"""

from __future__ import annotations

import math
import threading
from pathlib import Path
from typing import Final, TextIO

from skyseal.transport import Message

__all__ = ["TRACE_COLUMNS", "StageTrace", "read_trace"]

TRACE_COLUMNS: Final = ("route", "stamp_us", "sender", "seq", "sealed", "source", "received",
                        "taken", "handed", "published")
"""The trace's columns: ``sealed`` is the envelope's timestamp; the last five are the
router's timestamp, the Zenoh callback, the start of opening, the hand-over to the
route and the ROS publish (wall seconds; ``nan`` where unknown)."""

_FLUSH_EVERY: Final = 256


def _t(value: float) -> str:
    return "nan" if math.isnan(value) else f"{value:.6f}"


class StageTrace:
    """Appends one line per published message to ``path`` (created or truncated).

    Thread-safe (the Zenoh thread and the node's worker both publish); flushed
    every few hundred lines and on :meth:`close`.
    """

    def __init__(self, path: Path) -> None:
        self._lock = threading.Lock()
        self._file: TextIO | None = path.open("w", encoding="ascii")
        self._file.write(",".join(TRACE_COLUMNS) + "\n")
        self._rows = 0

    def row(self, route: str, stamp_us: int, m: Message, published: float) -> None:
        """Record ``m``, published to ROS at ``published`` (wall seconds)."""
        st = m.stamps
        times = (math.nan,) * 4 if st is None else (st.source, st.received, st.taken,
                                                     st.handed)
        line = ",".join((route, str(stamp_us), m.sender, str(m.seq),
                         _t(m.timestamp_us / 1e6), *map(_t, times), _t(published)))
        with self._lock:
            if self._file is None:
                return
            self._file.write(line + "\n")
            self._rows += 1
            if self._rows % _FLUSH_EVERY == 0:
                self._file.flush()

    def close(self) -> None:
        """Flush and close (idempotent)."""
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None


def read_trace(path: Path) -> list[dict[str, str | int | float]]:
    """The rows of a trace file: ``stamp_us`` and ``seq`` as int, times as float.

    Raises:
        ValueError: not a trace file (its header differs), or a malformed line.
    """
    with path.open(encoding="ascii") as f:
        header = f.readline().rstrip("\n").split(",")
        if tuple(header) != TRACE_COLUMNS:
            raise ValueError(f"{path}: not a skyseal gateway trace (header {header[:3]}...)")
        rows: list[dict[str, str | int | float]] = []
        for n, line in enumerate(f, start=2):
            parts = line.rstrip("\n").split(",")
            if len(parts) != len(TRACE_COLUMNS):
                if n > 2 and not line.endswith("\n"):
                    break  # the last line of a trace cut off mid-write
                raise ValueError(f"{path}:{n}: {len(parts)} fields, not {len(TRACE_COLUMNS)}")
            try:
                row: dict[str, str | int | float] = {
                    "route": parts[0], "stamp_us": int(parts[1]), "sender": parts[2],
                    "seq": int(parts[3])}
                for name, value in zip(TRACE_COLUMNS[4:], parts[4:], strict=True):
                    row[name] = float(value)
            except ValueError:
                raise ValueError(f"{path}:{n}: not a trace line") from None
            rows.append(row)
    return rows
