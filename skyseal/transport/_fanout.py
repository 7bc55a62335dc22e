"""One envelope, several overlapping subscriptions of one node, one replay window.

Zenoh hands a sample to every matching subscriber of a session, so two
overlapping subscriptions (``fleet/**`` and ``fleet/uav1/telemetry``) each get
a copy. The node has one :class:`~skyseal.crypto.Receiver`; opening the second
copy would be ``REPLAYED``. :class:`FanOut` remembers an envelope that was
opened while several subscriptions matched its key, together with the
subscriptions that were live then and have not had their copy yet. A copy for
one of those is delivered from memory; a copy for any other subscription (one
that already had it, or one declared later) is a replay. Entries live no
longer than the receiver's freshness bound, after which the receiver's own
replay window answers. Not thread-safe: the node's worker thread owns it.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

from skyseal.crypto import Opened

__all__ = ["FanOut"]


@dataclass(slots=True)
class _Entry:
    opened: Opened
    pending: set[int]
    expires: float


class FanOut:
    """Copies of an opened envelope still owed to other subscriptions.

    Args:
        ttl: seconds an entry is kept (the receiver's ``max_age``).
        max_entries: entries kept; the oldest is dropped first.
        clock: monotonic seconds.
    """

    __slots__ = ("_clock", "_entries", "_max", "_ttl")

    def __init__(self, *, ttl: float, max_entries: int = 1024,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._ttl = ttl
        self._max = max_entries
        self._clock = clock
        self._entries: OrderedDict[bytes, _Entry] = OrderedDict()

    def _expire(self, now: float) -> None:
        while self._entries:
            first = next(iter(self._entries.values()))
            if first.expires > now:
                break
            self._entries.popitem(last=False)

    def claim(self, digest: bytes, sub: int) -> tuple[bool, Opened | None]:
        """Look up a copy of an envelope (by ``digest`` of its bytes) for subscription ``sub``.

        Returns:
            ``(False, None)``: not remembered, open it; ``(True, opened)``: owed
            to ``sub``, deliver ``opened``; ``(True, None)``: a replay.
        """
        self._expire(self._clock())
        entry = self._entries.get(digest)
        if entry is None:
            return False, None
        if sub not in entry.pending:
            return True, None
        entry.pending.discard(sub)
        if not entry.pending:
            del self._entries[digest]  # every copy delivered: the receiver takes over
        return True, entry.opened

    def add(self, digest: bytes, opened: Opened, pending: set[int]) -> None:
        """Remember ``opened`` for the subscriptions in ``pending`` (nothing if empty)."""
        if not pending:
            return
        now = self._clock()
        self._expire(now)
        self._entries[digest] = _Entry(opened, set(pending), now + self._ttl)
        while len(self._entries) > self._max:
            self._entries.popitem(last=False)

    def __len__(self) -> int:
        return len(self._entries)
