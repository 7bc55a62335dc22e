"""The vehicle's flight record: when each setpoint arrived, and how the vehicle flew.

A :class:`FlightRecorder` is given to :class:`~skyseal.flight.MavlinkVehicle`
(``skyseal sim --mavlink URL --record FILE``). It writes JSON lines, one object
each, times in µs of the face's clock (the system clock unless one is injected)::

    {"kind": "setpoint", "time_boot_ms": 2203371041, "at_us": 1767225600123456}
    {"kind": "state", "at_us": 1767225600130000, "position": [0.0, 0.0, -4.98],
     "nav_state": 14, "arming_state": 2, "failsafe": false}

A ``setpoint`` line is one accepted SET_POSITION_TARGET_LOCAL_NED that the face
took as offboard input: its ``time_boot_ms`` as sent (skyseal's sink sends the
setpoint's own PX4 timestamp there, ``timestamp_us // 1000`` mod 2³²) and
``at_us``, the moment its datagram was received. A refused or invalid frame
is not recorded. ``state`` lines sample the vehicle ``state_hz`` times a
second. ``skyseal demo --mavlink`` times the link and tracks the flight with
it, as its ROS 2 monitor does on ``/fmu/in``.

The face's thread only appends to a list; the file is written when
:meth:`FlightRecorder.flush` is called (by the face every second) and on
:meth:`FlightRecorder.close`. :func:`read_flight_record` skips lines it cannot
read (counted), such as one cut short when the vehicle was killed.
"""

from __future__ import annotations

import json
import math
import threading
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from skyseal.flight._model import VehicleState

__all__ = ["FlightRecord", "FlightRecorder", "RecordedState", "read_flight_record"]


class FlightRecorder:
    """Writes a flight record to ``path`` (replaced if it exists; see the module docstring).

    Args:
        path: the JSON-lines file.
        state_hz: how often the face samples the vehicle's state.
    """

    def __init__(self, path: Path, *, state_hz: float = 20.0) -> None:
        if not isinstance(state_hz, int | float) or not math.isfinite(state_hz) or state_hz <= 0:
            raise ValueError("state_hz must be a positive number")
        self.path = Path(path)
        self.state_interval = 1.0 / state_hz
        self._lock = threading.Lock()
        self._pending: list[str] = []
        self._file: IO[str] | None = self.path.open("w", encoding="utf-8")

    def setpoint(self, time_boot_ms: int, at_us: int) -> None:
        """One accepted setpoint: its ``time_boot_ms`` and when its datagram arrived."""
        line = json.dumps({"kind": "setpoint", "time_boot_ms": int(time_boot_ms),
                           "at_us": int(at_us)})
        with self._lock:
            self._pending.append(line)

    def state(self, at_us: int, state: VehicleState) -> None:
        """One sample of the vehicle's state at ``at_us``."""
        x, y, z = state.position
        line = json.dumps({"kind": "state", "at_us": int(at_us),
                           "position": [round(x, 4), round(y, 4), round(z, 4)],
                           "nav_state": int(state.nav_state),
                           "arming_state": int(state.arming_state),
                           "failsafe": bool(state.failsafe)})
        with self._lock:
            self._pending.append(line)

    def flush(self) -> None:
        """Write what was recorded so far."""
        with self._lock:
            lines, self._pending = self._pending, []
            if self._file is None or not lines:
                return
            self._file.write("\n".join(lines) + "\n")
            self._file.flush()

    def close(self) -> None:
        """Flush and close (idempotent)."""
        self.flush()
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None

    def __enter__(self) -> FlightRecorder:
        """Return self."""
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        """Close; exceptions propagate."""
        self.close()


@dataclass(frozen=True, slots=True, kw_only=True)
class RecordedState:
    """One ``state`` line."""

    at_us: int
    position: tuple[float, float, float]
    nav_state: int
    arming_state: int
    failsafe: bool


@dataclass(frozen=True, slots=True, kw_only=True)
class FlightRecord:
    """A flight record as read back."""

    setpoints: list[tuple[int, int]] = field(default_factory=list)
    """(time_boot_ms, at_us) per accepted setpoint, in the order they arrived."""
    states: list[RecordedState] = field(default_factory=list)
    unreadable: int = 0
    """Lines that were not a record of either kind (skipped)."""


def _state(doc: dict[str, Any]) -> RecordedState:
    pos = doc["position"]
    if not (isinstance(pos, list) and len(pos) == 3):
        raise ValueError("position")
    x, y, z = (float(v) for v in pos)
    return RecordedState(at_us=int(doc["at_us"]), position=(x, y, z),
                         nav_state=int(doc["nav_state"]),
                         arming_state=int(doc["arming_state"]),
                         failsafe=bool(doc["failsafe"]))


def read_flight_record(path: Path) -> FlightRecord:
    """Read a flight record; a missing file reads as an empty record.

    Lines that are not JSON objects of a known kind with the fields it needs are
    skipped and counted in :attr:`FlightRecord.unreadable`.
    """
    setpoints: list[tuple[int, int]] = []
    states: list[RecordedState] = []
    bad = 0
    try:
        text = Path(path).read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        return FlightRecord()
    for line in text.splitlines():
        if not line.strip():
            continue
        try:
            doc = json.loads(line)
            if not isinstance(doc, dict):
                raise TypeError("not an object")  # noqa: TRY301 - one handler for every bad line
            if doc.get("kind") == "setpoint":
                setpoints.append((int(doc["time_boot_ms"]), int(doc["at_us"])))
            elif doc.get("kind") == "state":
                states.append(_state(doc))
            else:
                bad += 1
        except (ValueError, TypeError, KeyError):
            bad += 1
    return FlightRecord(setpoints=setpoints, states=states, unreadable=bad)
