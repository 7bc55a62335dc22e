"""Hold an inbound ROS route's messages until its writer reaches a reader (docs/gateway.md §3).

A DDS writer that has not matched any reader publishes into nothing: after
the gateway (re)starts, PX4's readers take a moment to discover its new
participant (0.1 to 1.2 s measured with Fast DDS on loopback), and every
best-effort setpoint published meanwhile is lost, although the gateway
verified and accepted it. Worse, a writer that has just matched can still
lose what it publishes for a few hundred milliseconds (measured: samples
published 80 to 320 ms after ``get_subscription_count()`` first turned
positive were lost in 6 of 9 slow discoveries, none after 500 ms).

So a :class:`MatchGate` lets a route publish only once its writer has had a
matched reader for ``settle_s``; until then it holds what the route would
have published, in order and bounded (``capacity``; the oldest goes first),
and when the reader has settled it publishes what is younger than
``hold_s`` and drops the rest. With ``latest_only`` (setpoints: each one
supersedes the one before, and PX4 reads ``/fmu/in`` with KEEP_LAST 1, so
of several published at once it would keep only the last) the gate holds
only the newest message, and a message arriving once the gate is open
supersedes the held one instead of following it. A reader that goes away closes the gate
again. Each message ends in exactly one decision besides ``held``: its own
(``accepted``, ``clamped``) when it is published, ``not_matched`` when it is
dropped. No ROS here: the gateway passes ``matched() -> bool`` (the
writer's ``get_subscription_count() >= match_readers``, about 2 µs: asked at
most every ``recheck_s`` while the gate is open) and ``send()``
callables (``send`` publishes and returns the decision to count). Thread-safe;
``send`` runs under the gate's lock, so releases and new messages reach ROS in
arrival order.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable

from skyseal.bridge_ros2._safety import Decision

__all__ = ["MatchGate"]

Send = Callable[[], "Decision | None"]
"""Publish one message; returns the decision to count (``None``: the gateway is closing)."""


class MatchGate:
    """Holds sends until ``matched()`` has been true for ``settle_s`` (module docstring).

    Args:
        matched: whether the route's writer has a matched reader now.
        hold_s: a held message older than this is dropped (``not_matched``), not sent.
        settle_s: how long the writer must have had a reader before anything is sent.
        capacity: messages held at most; the oldest is dropped beyond it.
        latest_only: hold only the newest message; one sent through an open gate
            supersedes what is held (both dropped ones count ``not_matched``).
        recheck_s: while the gate is open, ``matched()`` is asked at most this often
            (0: on every message); a reader that goes away closes the gate within it,
            unless a new reader has matched by then (the gate then stays open: that
            reader's settle time is skipped). While the gate is closed it is asked on
            every message.
        clock: monotonic seconds.

    Raises:
        ValueError: a negative time or a capacity below 1.
    """

    __slots__ = ("_asked", "_capacity", "_clock", "_held", "_hold", "_latest", "_lock",
                 "_matched", "_recheck", "_settle", "_since", "held_total")

    def __init__(self, matched: Callable[[], bool], *, hold_s: float, settle_s: float,
                 capacity: int = 256, latest_only: bool = False, recheck_s: float = 0.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if hold_s < 0 or settle_s < 0 or capacity < 1 or not recheck_s >= 0:
            raise ValueError("hold_s, settle_s and recheck_s must be >= 0 and capacity >= 1")
        self._recheck = recheck_s
        self._asked = -math.inf  # when matched() last said true with the gate open
        self._matched = matched
        self._hold = hold_s
        self._settle = settle_s
        self._capacity = 1 if latest_only else capacity
        self._latest = latest_only
        self._clock = clock
        self._lock = threading.Lock()
        self._held: deque[tuple[float, Send]] = deque()
        self._since: float | None = None  # when matched() was first seen true, in this run
        self.held_total = 0
        """Messages held so far (each later sent or dropped)."""

    @property
    def holding(self) -> int:
        """Messages held now."""
        with self._lock:
            return len(self._held)

    @property
    def open(self) -> bool:
        """Whether a send now would go out at once."""
        with self._lock:
            return self._is_open(self._clock())

    def _is_open(self, now: float) -> bool:
        if now - self._asked < self._recheck:
            return True  # open when matched() was last asked, less than recheck_s ago
        if not self._matched():
            self._since = None
            self._asked = -math.inf
            return False
        if self._since is None:
            self._since = now
        if now - self._since >= self._settle:
            self._asked = now
            return True
        return False

    def submit(self, send: Send) -> list[Decision | None]:
        """Send now (after whatever is held) if the gate is open, else hold.

        Returns:
            The decisions to count, in order: one per held message that ended now
            (what its ``send`` returned, or ``not_matched`` when dropped), then this
            message's (what ``send`` returned, or ``held``).
        """
        with self._lock:
            now = self._clock()
            if self._is_open(now):
                out = self._drop_all() if self._latest else self._release(now)
                out.append(send())
                return out
            out = self._expire(now)
            self._held.append((now, send))
            self.held_total += 1
            if len(self._held) > self._capacity:
                self._held.popleft()
                out.append(Decision.NOT_MATCHED)
            out.append(Decision.HELD)
            return out

    def poll(self) -> list[Decision | None]:
        """Release what is held if the gate is open, else drop what is too old
        (the gateway's ticker calls this, so a stream that stopped is not held forever).

        Returns:
            The decisions of the held messages that ended, as for :meth:`submit`.
        """
        with self._lock:
            now = self._clock()
            if not self._held:
                self._is_open(now)  # keep the settle clock running
                return []
            return self._release(now) if self._is_open(now) else self._expire(now)

    def _release(self, now: float) -> list[Decision | None]:
        out: list[Decision | None] = []
        while self._held:
            since, send = self._held.popleft()
            out.append(Decision.NOT_MATCHED if now - since > self._hold else send())
        return out

    def _expire(self, now: float) -> list[Decision | None]:
        out: list[Decision | None] = []
        while self._held and now - self._held[0][0] > self._hold:
            self._held.popleft()
            out.append(Decision.NOT_MATCHED)
        return out

    def _drop_all(self) -> list[Decision | None]:
        out: list[Decision | None] = [Decision.NOT_MATCHED] * len(self._held)
        self._held.clear()
        return out

    def drop_all(self) -> int:
        """Forget everything held (the gateway is closing); returns how many."""
        with self._lock:
            return len(self._drop_all())
