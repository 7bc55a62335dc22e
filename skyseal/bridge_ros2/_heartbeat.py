"""The offboard heartbeat: ``OffboardControlMode`` only while verified setpoints arrive.

PX4 stays in offboard mode only while it receives ``OffboardControlMode``
(and setpoints); when the heartbeat stops for ``COM_OF_LOSS_T`` its
offboard-loss failsafe takes over. The gateway therefore never heartbeats on
its own: :meth:`OffboardHeartbeat.feed` is called for each setpoint that was
verified, passed the safety filter and was forwarded, and the heartbeat runs
until ``timeout`` after the last one — never longer. While running it
publishes at ``rate_hz``, and at once when it starts or the controlled fields
change.

No ROS here: the gateway passes a ``publish(flags)`` callable. One thread
(``skyseal-gw-heartbeat-<name>``) that sleeps on a condition while idle.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Final

__all__ = ["ControlFlags", "OffboardHeartbeat"]

_log = logging.getLogger("skyseal.bridge_ros2")
_JOIN_S: Final = 2.0


@dataclass(frozen=True, slots=True)
class ControlFlags:
    """Which ``OffboardControlMode`` fields are true: the last setpoint's controlled fields."""

    position: bool = False
    velocity: bool = False
    acceleration: bool = False


class OffboardHeartbeat:
    """Publishes ``flags`` at ``rate_hz`` until ``timeout_s`` after the last :meth:`feed`.

    Args:
        publish: called with the current flags on the heartbeat thread; an
            exception is counted (:attr:`errors`) and logged by type.
        rate_hz: heartbeats per second while active.
        timeout_s: the heartbeat stops this long after the last feed. No
            heartbeat is published later than that after the last feed (the
            check is made immediately before each publish).
        name: for the thread name.
        clock: monotonic seconds (the condition waits in real time regardless).
    """

    __slots__ = ("_clock", "_cond", "_errors", "_flags", "_immediate", "_last_feed",
                 "_period", "_publish", "_sent", "_stopped", "_thread", "_timeout")

    def __init__(self, publish: Callable[[ControlFlags], None], *, rate_hz: float,
                 timeout_s: float, name: str,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not rate_hz > 0 or not timeout_s > 0:
            raise ValueError("rate_hz and timeout_s must be positive")
        self._publish = publish
        self._period = 1.0 / rate_hz
        self._timeout = timeout_s
        self._clock = clock
        self._cond = threading.Condition()
        self._flags = ControlFlags()
        self._last_feed: float | None = None
        self._immediate = False
        self._stopped = False
        self._sent = 0
        self._errors = 0
        self._thread = threading.Thread(target=self._run, name=f"skyseal-gw-heartbeat-{name}",
                                        daemon=True)
        self._thread.start()

    @property
    def active(self) -> bool:
        """Whether the last feed is younger than the timeout."""
        with self._cond:
            return self._fresh(self._clock())

    @property
    def sent(self) -> int:
        """Heartbeats published."""
        with self._cond:
            return self._sent

    @property
    def errors(self) -> int:
        """``publish`` calls that raised."""
        with self._cond:
            return self._errors

    def _fresh(self, now: float) -> bool:
        return self._last_feed is not None and now - self._last_feed <= self._timeout

    def feed(self, flags: ControlFlags) -> None:
        """A verified setpoint controlling ``flags`` was forwarded just now."""
        with self._cond:
            now = self._clock()
            wake = not self._fresh(now) or flags != self._flags
            self._flags = flags
            self._last_feed = now
            if wake:  # otherwise the thread is already beating on its schedule
                self._immediate = True
                self._cond.notify()

    def _run(self) -> None:
        next_at = 0.0
        with self._cond:
            while not self._stopped:
                now = self._clock()
                if not self._fresh(now):
                    self._immediate = False
                    self._cond.wait()  # idle until a setpoint (or close)
                    continue
                if self._immediate or now >= next_at:
                    self._immediate = False
                    flags = self._flags
                    next_at = now + self._period
                    self._cond.release()
                    try:
                        self._publish(flags)
                        ok = True
                    except Exception as exc:  # noqa: BLE001 - outermost boundary of the thread
                        ok = False
                        _log.error("heartbeat publish failed: %s", type(exc).__name__)
                    finally:
                        self._cond.acquire()
                    if ok:
                        self._sent += 1
                    else:
                        self._errors += 1
                    continue
                assert self._last_feed is not None
                # wake for the next beat, or just after the timeout to go idle
                until = min(next_at, self._last_feed + self._timeout + 1e-4)
                self._cond.wait(max(0.0, until - now))

    def close(self) -> None:
        """Stop the thread (idempotent); no heartbeat is published after this returns."""
        with self._cond:
            self._stopped = True
            self._cond.notify_all()
        if self._thread is not threading.current_thread():
            self._thread.join(_JOIN_S)
            if self._thread.is_alive():
                _log.warning("heartbeat thread did not stop in %.0f s", _JOIN_S)

    def __enter__(self) -> OffboardHeartbeat:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
