"""Counters and alert aggregation of a :class:`~skyseal.transport.SecureNode`.

Both classes are thread-safe and do no I/O: the node's threads count into a
:class:`Metrics`, record rejections into an :class:`AlertBuffer`, and its
ticker thread publishes what :meth:`AlertBuffer.take` releases (see
docs/transport.md, "Alerts" and "Metrics"). Nothing here ever sees a payload
or key material: only reason names, key expressions and counts.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final

from skyseal.crypto import Reason

__all__ = ["COUNTERS", "Alert", "AlertBuffer", "Metrics"]

COUNTERS: Final = (
    "accepted",        # messages delivered to a subscriber (one per subscriber)
    "overflow",        # samples dropped: a subscriber's queue or channel was full
    "filtered",        # samples the ingress filter rejected before any queue (and rejected.*)
    "unverified_dropped",  # samples of unverified streams dropped from their shared queue
    "rate_dropped",    # accepted samples of a verified stream over its route's max_rate
    "handler_error",   # a subscriber's handler raised
    "held",            # samples held while a key or a sender certificate was fetched
    "key_queries",     # key-recovery queries sent
    "key_replies",     # key-recovery queries answered by this node's publishers
    "key_refused",     # key-recovery queries refused: the asker is revoked
    "unwraps",         # HPKE unwraps (at most one per sender key rotation)
    "hook_calls",      # on_unknown_sender calls
    "hook_errors",     # on_unknown_sender raised
    "published",       # DATA envelopes put by this node's publishers (one per put)
    "key_announced",   # KEY envelopes put in band by stream-authenticated publishers
    "key_known",       # stream KEY envelopes dropped unopened: their key is cached already
    "alerts",          # alert envelopes published
    "kem_rotations",   # epoch KEM keys made by this node (docs/envelope-v1.md §5.1)
    "kem_destroyed",   # epoch KEM keys destroyed after their grace
    "kem_accepted",    # epoch documents of other nodes verified and newer than held
    "kem_refused",     # epoch documents refused (forged, unknown or revoked sender, ...)
    "internal_error",  # an unexpected error in the node's own threads (a bug)
)
"""The counter names of :meth:`Metrics.snapshot`, besides ``rejected``."""


class Metrics:
    """Counters of one node: one per name in :data:`COUNTERS` plus one per reject reason.

    No lock per count: every thread that counts has counters of its own (made
    the first time it counts, under a lock, and kept for the node's life), so
    each is written by one thread only and no increment can be lost, however
    the interpreter switches threads (the GIL's ``d[k] += n`` is not atomic as
    a whole, and free-threaded builds have no GIL at all). A read sums every
    thread's counters: a count in progress on another thread may be missed by
    that read, never lost. Reads and snapshots take the registration lock only.
    """

    __slots__ = ("_local", "_lock", "_mine")

    def __init__(self) -> None:
        """All counters at zero."""
        self._lock = threading.Lock()
        self._local = threading.local()
        # every thread's (counters, rejections), in the order the threads first counted
        self._mine: list[tuple[dict[str, int], dict[Reason, int]]] = []

    def _own(self) -> tuple[dict[str, int], dict[Reason, int]]:
        """This thread's counters, made on its first count."""
        own = (dict.fromkeys(COUNTERS, 0), dict.fromkeys(Reason, 0))
        with self._lock:
            self._mine.append(own)
        self._local.own = own
        return own

    def add(self, name: str, n: int = 1) -> None:
        """Add ``n`` to the counter ``name``.

        Raises:
            KeyError: ``name`` is not one of :data:`COUNTERS`.
        """
        try:
            counts = self._local.own[0]
        except AttributeError:
            counts = self._own()[0]
        counts[name] += n  # KeyError for an unknown name: every known one is there

    def reject(self, reason: Reason, n: int = 1) -> None:
        """Count ``n`` envelopes rejected for ``reason``."""
        try:
            rejected = self._local.own[1]
        except AttributeError:
            rejected = self._own()[1]
        rejected[reason] += n

    def _all(self) -> list[tuple[dict[str, int], dict[Reason, int]]]:
        with self._lock:
            return list(self._mine)

    def get(self, name: str) -> int:
        """The current value of the counter ``name``.

        Raises:
            KeyError: ``name`` is not one of :data:`COUNTERS`.
        """
        if name not in _KNOWN:
            raise KeyError(name)
        return sum(counts[name] for counts, _ in self._all())

    def rejected(self, reason: Reason) -> int:
        """How many envelopes were rejected for ``reason``."""
        return sum(rejected[reason] for _, rejected in self._all())

    def snapshot(self) -> dict[str, Any]:
        """A copy of every counter (each thread's summed; see the class docstring).

        Returns:
            ``{"accepted": n, ..., "rejected": {"malformed": n, ...}}``: each
            name of :data:`COUNTERS`, and under ``rejected`` every
            :class:`~skyseal.crypto.Reason` value. JSON-serialisable.
        """
        mine = self._all()
        out: dict[str, Any] = {name: sum(c[name] for c, _ in mine) for name in COUNTERS}
        out["rejected"] = {r.value: sum(rj[r] for _, rj in mine) for r in Reason}
        return out


_KNOWN: Final = frozenset(COUNTERS)


@dataclass(frozen=True, slots=True)
class Alert:
    """One alert to publish: ``count`` events of ``reason`` on ``keyexpr``."""

    reason: str
    keyexpr: str
    count: int

    def to_json_dict(self) -> dict[str, object]:
        """The alert body (docs/transport.md, "Alerts")."""
        return {"reason": self.reason, "keyexpr": self.keyexpr, "count": self.count}


class AlertBuffer:
    """Aggregates events per ``(reason, keyexpr)`` and releases them at a bounded rate.

    A token bucket (``rate`` per second, at most ``burst`` at once) limits how
    many alerts :meth:`take` releases; events that arrive meanwhile add to the
    count of their pending alert. At most ``max_keys`` distinct key
    expressions are kept apart; beyond that an event folds into its ``fold``
    expression (the subscription's), so a flood on many keys cannot grow the
    buffer.

    Args:
        rate: alerts released per second, on average.
        burst: alerts released at most at once.
        max_keys: distinct ``(reason, keyexpr)`` entries before folding.
        clock: monotonic seconds (injected for tests).
    """

    __slots__ = ("_burst", "_clock", "_last", "_lock", "_max_keys", "_pending", "_rate",
                 "_tokens")

    def __init__(self, *, rate: float = 5.0, burst: int = 5, max_keys: int = 64,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if rate <= 0 or burst < 1 or max_keys < 1:
            raise ValueError("alert rate, burst and max_keys must be positive")
        self._lock = threading.Lock()
        self._rate = rate
        self._burst = float(burst)
        self._max_keys = max_keys
        self._clock = clock
        self._tokens = float(burst)
        self._last = clock()
        self._pending: OrderedDict[tuple[str, str], int] = OrderedDict()

    def add(self, reason: str, keyexpr: str, *, fold: str, n: int = 1) -> None:
        """Record ``n`` events of ``reason`` on ``keyexpr`` (``fold`` when full)."""
        with self._lock:
            key = (reason, keyexpr)
            if key not in self._pending and len(self._pending) >= self._max_keys:
                key = (reason, fold)  # bounded: one per (reason, subscription)
            self._pending[key] = self._pending.get(key, 0) + n

    def take(self) -> list[Alert]:
        """The alerts due now (oldest first), as many as the rate allows."""
        with self._lock:
            now = self._clock()
            self._tokens = min(self._burst, self._tokens + (now - self._last) * self._rate)
            self._last = now
            out: list[Alert] = []
            while self._pending and self._tokens >= 1.0:
                (reason, keyexpr), count = self._pending.popitem(last=False)
                out.append(Alert(reason, keyexpr, count))
                self._tokens -= 1.0
            return out

    def __len__(self) -> int:
        with self._lock:
            return len(self._pending)
