"""Late budgets: how many over-age envelopes a receiver verifies (docs/envelope-v1.md §6.1).

An envelope older than ``max_age`` is never accepted; a signature check tells
an authentic late one (``LATE``) from an unverified old one (``STALE``). The
check costs an asymmetric operation, so it is paid from token buckets: one
per sender and one for the whole receiver. With no token left the envelope
is ``STALE`` without a check.

O(1) per call; memory bounded by ``max_senders`` buckets (least recently
used forgotten first; a forgotten sender starts again with a full bucket,
which the receiver-wide bucket still bounds).
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Final

__all__ = ["LateBudget"]

_US: Final = 1_000_000
DEFAULT_MAX_SENDERS: Final = 1024


class _Bucket:
    __slots__ = ("last_us", "tokens")

    def __init__(self, tokens: float, now_us: int) -> None:
        self.tokens = tokens
        self.last_us = now_us

    def take(self, rate: float, burst: float, now_us: int) -> bool:
        if now_us > self.last_us:
            self.tokens = min(burst, self.tokens + (now_us - self.last_us) * rate / _US)
            self.last_us = now_us
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class LateBudget:
    """Per-sender and receiver-wide token buckets for late checks.

    Args:
        rate: tokens per second per sender (the receiver-wide bucket gets four times).
        burst: bucket size per sender (receiver-wide: four times); 0 turns checks off.
        max_senders: per-sender buckets kept.
    """

    __slots__ = ("_burst", "_max_senders", "_rate", "_receiver", "_senders")

    def __init__(self, *, rate: float, burst: int,
                 max_senders: int = DEFAULT_MAX_SENDERS) -> None:
        if isinstance(burst, bool) or not isinstance(burst, int) or burst < 0:
            raise ValueError("late_checks_burst must be an integer >= 0")
        if isinstance(rate, bool) or not isinstance(rate, int | float) \
                or not 0 <= rate < float("inf"):
            raise ValueError("late_checks_per_second must be a finite number >= 0")
        if max_senders < 1:
            raise ValueError("max_senders must be positive")
        self._rate = float(rate)
        self._burst = float(burst)
        self._max_senders = max_senders
        self._senders: OrderedDict[bytes, _Bucket] = OrderedDict()
        self._receiver: _Bucket | None = None

    @property
    def enabled(self) -> bool:
        """Whether any over-age envelope is ever verified."""
        return self._burst >= 1.0

    def take(self, sender: bytes, now_us: int) -> bool:
        """Spend one check for ``sender`` now; ``False`` if either bucket is empty."""
        if not self.enabled:
            return False
        if self._receiver is None:
            self._receiver = _Bucket(4 * self._burst, now_us)
        bucket = self._senders.get(sender)
        if bucket is None:
            bucket = self._senders[sender] = _Bucket(self._burst, now_us)
            if len(self._senders) > self._max_senders:
                self._senders.popitem(last=False)
        else:
            self._senders.move_to_end(sender)
        # a check is paid from both buckets or from neither
        mine = bucket.take(self._rate, self._burst, now_us)
        if not mine:
            return False
        if not self._receiver.take(4 * self._rate, 4 * self._burst, now_us):
            bucket.tokens += 1.0  # give it back: nothing was spent
            return False
        return True
