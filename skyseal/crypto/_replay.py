"""Replay protection: sliding windows per (sender, epoch) (docs/envelope-v1.md §6).

``check`` only reads; ``commit`` only runs after an envelope verified, so a
forgery can neither advance a window nor evict one.

Both are O(1) in time and memory whatever the sequence numbers (the cost rule
for sequence jumps, §6): a jump of ``window`` or more starts a fresh bitmap
instead of shifting the old one, so the bitmap never holds more than
``window`` bits.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Final

__all__ = ["ReplayGuard"]

DEFAULT_WINDOW: Final = 1024
DEFAULT_EPOCHS_PER_SENDER: Final = 64


class _Window:
    __slots__ = ("bitmap", "highest", "last_ts", "min_ts")

    def __init__(self, min_ts: int) -> None:
        self.highest = 0
        # bit i set: seq == highest - i was accepted, for 0 <= i < window; a seq at or
        # below highest - window is outside the window (REPLAYED, never stored)
        self.bitmap = 0
        self.last_ts = 0
        self.min_ts = min_ts  # timestamps at or below this are replays (evicted history)


class _SenderState:
    __slots__ = ("epochs", "floor")

    def __init__(self) -> None:
        self.epochs: OrderedDict[int, _Window] = OrderedDict()
        self.floor = 0


class ReplayGuard:
    """Tracks accepted sequence numbers per sender and stream epoch.

    Args:
        window: how many sequence numbers below the highest are remembered.
        epochs_per_sender: epochs tracked per sender before the least recently
            active one is evicted (its highest timestamp becomes the sender's floor).
    """

    __slots__ = ("_epochs_per_sender", "_mask", "_senders", "_window")

    def __init__(
        self, *, window: int = DEFAULT_WINDOW, epochs_per_sender: int = DEFAULT_EPOCHS_PER_SENDER
    ) -> None:
        if window < 1 or epochs_per_sender < 1:
            raise ValueError("window and epochs_per_sender must be positive")
        self._window = window
        self._mask = (1 << window) - 1
        self._epochs_per_sender = epochs_per_sender
        self._senders: dict[bytes, _SenderState] = {}

    def is_replay(self, sender: bytes, epoch: int, seq: int, timestamp: int) -> bool:
        """Would accepting this (sender, epoch, seq, timestamp) be a replay?"""
        state = self._senders.get(sender)
        if state is None:
            return False
        w = state.epochs.get(epoch)
        if w is None:
            return timestamp <= state.floor
        if timestamp <= w.min_ts:
            return True
        if seq > w.highest:
            return False
        d = w.highest - seq
        return d >= self._window or bool((w.bitmap >> d) & 1)

    def commit(self, sender: bytes, epoch: int, seq: int, timestamp: int) -> None:
        """Record an accepted envelope. Call only after it verified."""
        state = self._senders.get(sender)
        if state is None:
            state = self._senders[sender] = _SenderState()
        w = state.epochs.get(epoch)
        if w is None:
            w = state.epochs[epoch] = _Window(state.floor)
            if len(state.epochs) > self._epochs_per_sender:
                _, old = state.epochs.popitem(last=False)
                state.floor = max(state.floor, old.last_ts)
        else:
            state.epochs.move_to_end(epoch)
        if seq > w.highest:
            jump = seq - w.highest
            # a jump of a window or more leaves nothing of the old bitmap in range:
            # start afresh rather than shift (a shift by 2**64 would allocate 2 EiB)
            w.bitmap = 1 if jump >= self._window else ((w.bitmap << jump) | 1) & self._mask
            w.highest = seq
        elif w.highest - seq < self._window:
            w.bitmap |= 1 << (w.highest - seq)
        w.last_ts = max(w.last_ts, timestamp)
