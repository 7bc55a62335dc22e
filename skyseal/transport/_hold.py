"""Samples held while their content key or their sender's certificate is fetched.

A :class:`HoldBook` belongs to one node's worker thread (it is not
thread-safe) and does no I/O. It decides, for a sample the receiver could not
open yet, whether to hold it and whether to ask for the missing piece now:

* ``UNKNOWN_KEY``: held per ``(sender id, key expression)``; a key query at
  most every ``query_interval`` seconds per slot, repeated while samples wait.
  These samples passed the signature check, so only fleet members can fill
  the slots.
* ``UNKNOWN_SENDER``: held per sender id. The sender id is unauthenticated
  (anyone can write any 16 bytes), so the book bounds the number of distinct
  pending ids, asks about one id at most once per ``sender_interval`` and
  spends a global budget of ``hook_rate`` look-ups per second: junk with
  random sender ids cannot make the node look up forever.

Every held sample expires ``ttl`` seconds after it arrived.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

from skyseal.crypto import Reason

__all__ = ["Held", "HoldBook"]

_REMEMBERED_IDS = 1024  # sender ids whose last look-up time is remembered


@dataclass(slots=True)
class Held:
    """One sample waiting; ``since`` is when it first arrived (monotonic seconds)."""

    sub: int
    keyexpr: str
    data: bytes = field(repr=False)
    since: float
    reason: Reason


@dataclass(slots=True)
class _KeySlot:
    items: list[Held]
    last_query: float


@dataclass(slots=True)
class _SenderSlot:
    items: list[Held]


class HoldBook:
    """Bounded holding area with expiry and look-up rate limits (see the module docstring).

    Args:
        ttl: seconds a sample may wait.
        per_slot: samples held per slot; more are refused.
        max_key_slots: distinct ``(sender, keyexpr)`` slots.
        max_sender_slots: distinct unknown sender ids pending at once.
        query_interval: least seconds between key queries for one slot.
        sender_interval: least seconds between look-ups of one sender id.
        hook_rate: sender look-ups per second, overall (also the burst).
        clock: monotonic seconds.
    """

    __slots__ = ("_clock", "_hook_last", "_hook_rate", "_hook_tokens", "_keys",
                 "_looked_up", "_max_key_slots", "_max_sender_slots", "_per_slot",
                 "_queried", "_query_interval", "_sender_interval", "_senders", "ttl")

    def __init__(self, *, ttl: float = 1.0, per_slot: int = 32, max_key_slots: int = 64,
                 max_sender_slots: int = 8, query_interval: float = 0.25,
                 sender_interval: float = 1.0, hook_rate: float = 10.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.ttl = ttl
        self._per_slot = per_slot
        self._max_key_slots = max_key_slots
        self._max_sender_slots = max_sender_slots
        self._query_interval = query_interval
        self._sender_interval = sender_interval
        self._hook_rate = hook_rate
        self._hook_tokens = hook_rate
        self._clock = clock
        self._hook_last = clock()
        self._keys: dict[tuple[bytes, str], _KeySlot] = {}
        self._senders: dict[bytes, _SenderSlot] = {}
        self._looked_up: OrderedDict[bytes, float] = OrderedDict()
        # when each (sender, keyexpr) was last queried, beyond the life of its slot,
        # so a slot emptied and refilled at once does not bypass the query interval
        self._queried: OrderedDict[tuple[bytes, str], float] = OrderedDict()

    # --- UNKNOWN_KEY ---------------------------------------------------------

    def hold_for_key(self, sender_id: bytes, item: Held) -> tuple[bool, bool]:
        """Hold ``item`` until the key of ``sender_id`` on ``item.keyexpr`` is known.

        Returns:
            ``(held, query_now)``: ``held`` false means refuse the sample now;
            ``query_now`` means send a key query for this slot.
        """
        now = self._clock()
        key = (sender_id, item.keyexpr)
        slot = self._keys.get(key)
        if slot is None:
            if len(self._keys) >= self._max_key_slots:
                return False, False
            last = self._queried.get(key)
            if last is not None and now - last < self._query_interval:
                self._keys[key] = _KeySlot([item], last)  # requery() asks when it is time
                return True, False
            self._keys[key] = _KeySlot([item], now)
            self._mark_queried(key, now)
            return True, True
        if len(slot.items) >= self._per_slot:
            return False, False
        slot.items.append(item)
        if now - slot.last_query >= self._query_interval:
            slot.last_query = now
            self._mark_queried(key, now)
            return True, True
        return True, False

    def _mark_queried(self, key: tuple[bytes, str], now: float) -> None:
        self._queried[key] = now
        self._queried.move_to_end(key)
        while len(self._queried) > _REMEMBERED_IDS:
            self._queried.popitem(last=False)

    def waiting_for_key(self, sender_id: bytes, keyexpr: str) -> bool:
        """Whether samples of ``sender_id`` on ``keyexpr`` are held for a key."""
        return (sender_id, keyexpr) in self._keys

    def take_key(self, sender_id: bytes, keyexpr: str) -> list[Held]:
        """Remove and return the samples held for this key (oldest first)."""
        slot = self._keys.pop((sender_id, keyexpr), None)
        return [] if slot is None else slot.items

    def requery(self) -> list[tuple[bytes, str]]:
        """Key slots whose last query is ``query_interval`` old: ask again (marks them asked)."""
        now = self._clock()
        out = []
        for key, slot in self._keys.items():
            if now - slot.last_query >= self._query_interval:
                slot.last_query = now
                self._mark_queried(key, now)
                out.append(key)
        return out

    # --- UNKNOWN_SENDER ------------------------------------------------------

    def hold_for_sender(self, sender_id: bytes, item: Held) -> tuple[bool, bool]:
        """Hold ``item`` until ``sender_id`` is looked up.

        Returns:
            ``(held, look_up_now)``; ``look_up_now`` means call the look-up hook
            for this id (the slot stays pending until :meth:`take_sender`).
        """
        slot = self._senders.get(sender_id)
        if slot is not None:
            if len(slot.items) >= self._per_slot:
                return False, False
            slot.items.append(item)
            return True, False
        now = self._clock()
        last = self._looked_up.get(sender_id)
        if last is not None and now - last < self._sender_interval:
            return False, False  # asked about this id just now: the answer was no
        if len(self._senders) >= self._max_sender_slots:
            return False, False
        self._hook_tokens = min(self._hook_rate,
                                self._hook_tokens + (now - self._hook_last) * self._hook_rate)
        self._hook_last = now
        if self._hook_tokens < 1.0:
            return False, False
        self._hook_tokens -= 1.0
        self._looked_up[sender_id] = now
        self._looked_up.move_to_end(sender_id)
        while len(self._looked_up) > _REMEMBERED_IDS:
            self._looked_up.popitem(last=False)
        self._senders[sender_id] = _SenderSlot([item])
        return True, True

    def take_sender(self, sender_id: bytes) -> list[Held]:
        """End the look-up of ``sender_id``; remove and return its held samples."""
        slot = self._senders.pop(sender_id, None)
        return [] if slot is None else slot.items

    # --- both ----------------------------------------------------------------

    def expired(self) -> list[Held]:
        """Remove and return every sample that waited longer than ``ttl``."""
        limit = self._clock() - self.ttl
        out: list[Held] = []
        for key in list(self._keys):
            slot = self._keys[key]
            keep = [h for h in slot.items if h.since > limit]
            out.extend(h for h in slot.items if h.since <= limit)
            if keep:
                slot.items = keep
            else:
                del self._keys[key]
        for sender_slot in self._senders.values():
            # the slot itself stays until the look-up answers (it bounds pending ids)
            out.extend(h for h in sender_slot.items if h.since <= limit)
            sender_slot.items = [h for h in sender_slot.items if h.since > limit]
        return out

    def next_deadline(self) -> float | None:
        """When :meth:`expired` or :meth:`requery` next has work (monotonic), or ``None``."""
        times = [h.since + self.ttl for s in self._keys.values() for h in s.items[:1]]
        times += [s.last_query + self._query_interval for s in self._keys.values()]
        times += [h.since + self.ttl for s in self._senders.values() for h in s.items[:1]]
        return min(times) if times else None

    def streams(self) -> list[tuple[int, bytes, str]]:
        """``(subscription, sender id, keyexpr)`` of every sample held."""
        out = [(h.sub, sid, h.keyexpr) for (sid, _k), slot in self._keys.items()
               for h in slot.items]
        out += [(h.sub, sid, h.keyexpr) for sid, slot in self._senders.items()
                for h in slot.items]
        return out

    def __len__(self) -> int:
        return sum(len(s.items) for s in self._keys.values()) + sum(
            len(s.items) for s in self._senders.values()
        )
