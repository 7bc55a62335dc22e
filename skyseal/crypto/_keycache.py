"""The receiver's cache of unwrapped content keys (docs/envelope-v1.md §5).

Bounded, least recently used within a sender, and fair between senders: when
the cache is full, the key evicted is the least recently used key of the
sender that holds the most keys (the inserting sender itself when it is among
them). So a sender's key is only ever evicted while that sender holds at least
as many keys as any other, and a member opening epoch after epoch, or rotating
as fast as it can, pushes out its own keys, never those of a sender holding
fewer. A sender holding at most ``size // active senders`` keys keeps them all.

Every operation is O(1): senders are kept in buckets by how many keys they hold,
so the largest holder is found without a scan.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from typing import Generic, TypeVar

__all__ = ["KeyCache"]

V = TypeVar("V")


class KeyCache(Generic[V]):
    """Content keys by (sender id, epoch, key id), at most ``size`` of them.

    Args:
        size: how many keys are kept in all (at least 1).
    """

    __slots__ = ("_buckets", "_by_sender", "_len", "_max", "_size")

    def __init__(self, size: int) -> None:
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise ValueError("key cache size must be a positive integer")
        self._size = size
        self._len = 0
        # per sender, its keys in least-recently-used-first order
        self._by_sender: dict[bytes, OrderedDict[tuple[int, int], V]] = {}
        # how many keys a sender holds -> those senders (insertion-ordered, as a set)
        self._buckets: dict[int, dict[bytes, None]] = {}
        self._max = 0  # the largest count with a non-empty bucket (0: cache empty)

    def __len__(self) -> int:
        return self._len

    @property
    def size(self) -> int:
        """The bound on the number of keys."""
        return self._size

    def held_by(self, sender: bytes) -> int:
        """How many keys ``sender`` holds now."""
        keys = self._by_sender.get(sender)
        return 0 if keys is None else len(keys)

    def get(self, sender: bytes, epoch: int, key_id: int) -> V | None:
        """The cached value, marked most recently used; ``None`` when absent."""
        keys = self._by_sender.get(sender)
        if keys is None:
            return None
        value = keys.get((epoch, key_id))
        if value is not None:
            keys.move_to_end((epoch, key_id))
        return value

    def put(self, sender: bytes, epoch: int, key_id: int, value: V) -> None:
        """Insert (or refresh) a key, evicting one first if the cache is full."""
        keys = self._by_sender.get(sender)
        if keys is not None and (epoch, key_id) in keys:
            keys[(epoch, key_id)] = value
            keys.move_to_end((epoch, key_id))
            return
        if self._len >= self._size:
            held = 0 if keys is None else len(keys)
            victim = sender if held == self._max else next(iter(self._buckets[self._max]))
            self._evict_one(victim)
            keys = self._by_sender.get(sender)
        if keys is None:
            keys = self._by_sender[sender] = OrderedDict()
        count = len(keys)
        keys[(epoch, key_id)] = value
        self._move(sender, count, count + 1)
        self._len += 1

    def discard_where(self, predicate: Callable[[V], bool]) -> int:
        """Drop every key whose value ``predicate`` holds for; returns how many.

        O(keys held): for rare events (a receiver destroying a decryption key),
        not for the per-envelope path.
        """
        dropped = 0
        for sender in list(self._by_sender):
            keys = self._by_sender[sender]
            gone = [k for k, v in keys.items() if predicate(v)]
            if not gone:
                continue
            count = len(keys)
            for k in gone:
                del keys[k]
            dropped += len(gone)
            self._len -= len(gone)
            self._move(sender, count, len(keys))
            if not keys:
                del self._by_sender[sender]
        if dropped:
            self._max = max(self._buckets, default=0)  # _move tracks single steps only
        return dropped

    def _evict_one(self, sender: bytes) -> None:
        keys = self._by_sender[sender]
        count = len(keys)
        keys.popitem(last=False)
        self._len -= 1
        self._move(sender, count, count - 1)
        if count == 1:
            del self._by_sender[sender]

    def _move(self, sender: bytes, old: int, new: int) -> None:
        if old:
            bucket = self._buckets[old]
            del bucket[sender]
            if not bucket:
                del self._buckets[old]
        if new:
            self._buckets.setdefault(new, {})[sender] = None
        if new > self._max:
            self._max = new
        elif old == self._max and old not in self._buckets:
            self._max = new  # the largest holder shrank by one (or the cache emptied)
