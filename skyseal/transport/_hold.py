"""Samples held while their content key or their sender's certificate is fetched.

A :class:`HoldBook` belongs to one node's receive core (it is not thread-safe)
and does no I/O. It decides, for a sample the receiver could not open yet,
whether to hold it and whether to ask for the missing piece now:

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

Everything that changes a slot's state lives in :data:`TRANSITIONS` (as h11
keeps its connection states in one table): each slot is in one
:class:`SlotState`; each thing that can happen to it is a :class:`SlotEvent`,
decided by the guards of the method that saw it (room, budget, interval);
the table gives the next state and the :class:`Effect` the book carries out.
A pair that is not in the table is a bug, never a silent path:
:class:`HoldStateError` is raised.
"""

from __future__ import annotations

import enum
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Final

from skyseal.crypto import Reason

__all__ = ["TRANSITIONS", "Effect", "Held", "HoldBook", "HoldStateError", "SlotEvent",
           "SlotState", "transition"]

_REMEMBERED_IDS = 1024  # sender ids whose last look-up time is remembered


class SlotState(enum.Enum):
    """Where a hold slot stands. A slot that holds nothing and asks nothing is ``FREE``."""

    FREE = "free"
    KEY_WAIT = "key_wait"  # samples wait for a content key; a key query is out or due
    SENDER_WAIT = "sender_wait"  # a sender look-up is out; samples (possibly none) wait


class SlotEvent(enum.Enum):
    """What happened to a slot, as the guards of the calling method classified it."""

    HOLD_KEY = "hold_key"  # an UNKNOWN_KEY sample, room for it, a query is due
    HOLD_KEY_QUIET = "hold_key_quiet"  # ... room for it, this slot was asked < interval ago
    HOLD_SENDER = "hold_sender"  # an UNKNOWN_SENDER sample, room and budget for it
    REFUSE = "refuse"  # no room, no budget, or the id was just looked up: reject now
    QUERY_DUE = "query_due"  # the slot's re-query interval passed
    RESOLVED = "resolved"  # the key became known / the look-up found the sender
    DENIED = "denied"  # the look-up did not find the sender (or could not be asked)
    EXPIRE = "expire"  # some held samples are older than ttl, others remain
    EXPIRE_LAST = "expire_last"  # every held sample of the slot is older than ttl


class Effect(enum.Enum):
    """What the book does on a transition; the caller acts on the samples it returns."""

    STORE = "store"  # keep the sample
    STORE_ASK = "store_ask"  # keep it and ask now (key query or look-up)
    ASK = "ask"  # ask again
    REFUSE = "refuse"  # the sample is not kept: the caller rejects it
    RELEASE = "release"  # hand back every held sample, to be opened again
    REJECT_ALL = "reject_all"  # hand back every held sample, to be rejected
    REJECT_EXPIRED = "reject_expired"  # hand back the expired samples, to be rejected
    NOTHING = "nothing"


S, E, X = SlotState, SlotEvent, Effect

TRANSITIONS: Final[dict[tuple[SlotState, SlotEvent], tuple[SlotState, Effect]]] = {
    # key slots: (sender id, key expression)
    (S.FREE, E.HOLD_KEY): (S.KEY_WAIT, X.STORE_ASK),
    (S.FREE, E.HOLD_KEY_QUIET): (S.KEY_WAIT, X.STORE),  # requery() asks when it is time
    (S.KEY_WAIT, E.HOLD_KEY): (S.KEY_WAIT, X.STORE_ASK),
    (S.KEY_WAIT, E.HOLD_KEY_QUIET): (S.KEY_WAIT, X.STORE),
    (S.KEY_WAIT, E.REFUSE): (S.KEY_WAIT, X.REFUSE),
    (S.KEY_WAIT, E.QUERY_DUE): (S.KEY_WAIT, X.ASK),
    (S.KEY_WAIT, E.RESOLVED): (S.FREE, X.RELEASE),
    (S.KEY_WAIT, E.EXPIRE): (S.KEY_WAIT, X.REJECT_EXPIRED),
    (S.KEY_WAIT, E.EXPIRE_LAST): (S.FREE, X.REJECT_EXPIRED),
    # sender slots: sender id; the slot outlives its samples until the look-up answers,
    # so that it keeps counting against the bound on pending ids
    (S.FREE, E.HOLD_SENDER): (S.SENDER_WAIT, X.STORE_ASK),
    (S.SENDER_WAIT, E.HOLD_SENDER): (S.SENDER_WAIT, X.STORE),  # the look-up is out already
    (S.SENDER_WAIT, E.REFUSE): (S.SENDER_WAIT, X.REFUSE),
    (S.SENDER_WAIT, E.RESOLVED): (S.FREE, X.RELEASE),
    (S.SENDER_WAIT, E.DENIED): (S.FREE, X.REJECT_ALL),
    (S.SENDER_WAIT, E.EXPIRE): (S.SENDER_WAIT, X.REJECT_EXPIRED),
    (S.SENDER_WAIT, E.EXPIRE_LAST): (S.SENDER_WAIT, X.REJECT_EXPIRED),
    # either kind, nothing held
    (S.FREE, E.REFUSE): (S.FREE, X.REFUSE),
    (S.FREE, E.RESOLVED): (S.FREE, X.NOTHING),  # the common case: a key nobody waited for
    (S.FREE, E.DENIED): (S.FREE, X.NOTHING),  # an answer for a slot already closed
}
"""``(state, event) -> (next state, effect)``; every pair not listed is a bug."""

del S, E, X


class HoldStateError(RuntimeError):
    """A slot met an event its state has no transition for (a bug in the caller)."""


def transition(state: SlotState, event: SlotEvent) -> tuple[SlotState, Effect]:
    """Look up one transition.

    Raises:
        HoldStateError: ``(state, event)`` is not in :data:`TRANSITIONS`.
    """
    try:
        return TRANSITIONS[(state, event)]
    except KeyError:
        raise HoldStateError(f"hold slot: no transition from {state.value} on "
                             f"{event.value}") from None


@dataclass(slots=True)
class Held:
    """One sample waiting; ``since`` is when it first arrived (monotonic seconds)."""

    sub: int
    keyexpr: str
    data: bytes = field(repr=False)
    since: float
    reason: Reason
    epoch: int = 0  # the stream epoch read from its header (unauthenticated)


@dataclass(slots=True)
class _Slot:
    state: SlotState
    items: list[Held]
    last_query: float = 0.0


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
        self._keys: dict[tuple[bytes, str], _Slot] = {}
        self._senders: dict[bytes, _Slot] = {}
        self._looked_up: OrderedDict[bytes, float] = OrderedDict()
        # when each (sender, keyexpr) was last queried, beyond the life of its slot,
        # so a slot emptied and refilled at once does not bypass the query interval
        self._queried: OrderedDict[tuple[bytes, str], float] = OrderedDict()

    # --- the one place slots change state ---------------------------------------

    @staticmethod
    def _apply(slot: _Slot, event: SlotEvent) -> Effect:
        slot.state, effect = transition(slot.state, event)
        return effect

    def state_of(self, sender_id: bytes, keyexpr: str | None = None) -> SlotState:
        """The state of the key slot ``(sender_id, keyexpr)``, or of the sender slot."""
        slot = self._senders.get(sender_id) if keyexpr is None else \
            self._keys.get((sender_id, keyexpr))
        return SlotState.FREE if slot is None else slot.state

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
            fresh = _Slot(SlotState.FREE, [])
            if len(self._keys) >= self._max_key_slots:
                self._apply(fresh, SlotEvent.REFUSE)
                return False, False
            last = self._queried.get(key)
            quiet = last is not None and now - last < self._query_interval
            fresh.last_query = last if quiet and last is not None else now
            slot = fresh
        elif len(slot.items) >= self._per_slot:
            self._apply(slot, SlotEvent.REFUSE)
            return False, False
        else:
            quiet = now - slot.last_query < self._query_interval
        effect = self._apply(slot, SlotEvent.HOLD_KEY_QUIET if quiet else SlotEvent.HOLD_KEY)
        slot.items.append(item)
        self._keys[key] = slot
        if effect is Effect.STORE_ASK:
            slot.last_query = now
            self._mark_queried(key, now)
            return True, True
        return True, False

    def _mark_queried(self, key: tuple[bytes, str], now: float) -> None:
        self._queried[key] = now
        self._queried.move_to_end(key)
        while len(self._queried) > _REMEMBERED_IDS:
            self._queried.popitem(last=False)

    @property
    def empty(self) -> bool:
        """Nothing is waiting: no sample held, no key or sender being looked up (O(1))."""
        return not self._keys and not self._senders

    def waiting_for_key(self, sender_id: bytes, keyexpr: str) -> bool:
        """Whether samples of ``sender_id`` on ``keyexpr`` are held for a key."""
        return (sender_id, keyexpr) in self._keys

    def take_key(self, sender_id: bytes, keyexpr: str) -> list[Held]:
        """The key is known: remove and return the samples held for it (oldest first)."""
        slot = self._keys.pop((sender_id, keyexpr), None)
        if slot is None:
            self._apply(_Slot(SlotState.FREE, []), SlotEvent.RESOLVED)
            return []
        self._apply(slot, SlotEvent.RESOLVED)
        return slot.items

    def requery(self) -> list[tuple[bytes, str]]:
        """Key slots whose last query is ``query_interval`` old: ask again (marks them asked)."""
        now = self._clock()
        out = []
        for key, slot in self._keys.items():
            if now - slot.last_query >= self._query_interval:
                self._apply(slot, SlotEvent.QUERY_DUE)
                slot.last_query = now
                self._mark_queried(key, now)
                out.append(key)
        return out

    # --- UNKNOWN_SENDER ------------------------------------------------------

    def waiting_for_sender(self, sender_id: bytes) -> bool:
        """Whether a look-up of ``sender_id`` is out."""
        return sender_id in self._senders

    def hold_for_sender(self, sender_id: bytes, item: Held) -> tuple[bool, bool]:
        """Hold ``item`` until ``sender_id`` is looked up.

        Returns:
            ``(held, look_up_now)``; ``look_up_now`` means call the look-up hook
            for this id (the slot stays pending until :meth:`take_sender`).
        """
        slot = self._senders.get(sender_id)
        if slot is not None:
            if len(slot.items) >= self._per_slot:
                self._apply(slot, SlotEvent.REFUSE)
                return False, False
            self._apply(slot, SlotEvent.HOLD_SENDER)
            slot.items.append(item)
            return True, False
        fresh = _Slot(SlotState.FREE, [])
        if not self._sender_budget(sender_id):
            self._apply(fresh, SlotEvent.REFUSE)
            return False, False
        self._apply(fresh, SlotEvent.HOLD_SENDER)
        fresh.items.append(item)
        self._senders[sender_id] = fresh
        return True, True

    def _sender_budget(self, sender_id: bytes) -> bool:
        """The guard of a new look-up: interval per id, pending bound, global rate."""
        now = self._clock()
        last = self._looked_up.get(sender_id)
        if last is not None and now - last < self._sender_interval:
            return False  # asked about this id just now: the answer was no
        if len(self._senders) >= self._max_sender_slots:
            return False
        self._hook_tokens = min(self._hook_rate,
                                self._hook_tokens + (now - self._hook_last) * self._hook_rate)
        self._hook_last = now
        if self._hook_tokens < 1.0:
            return False
        self._hook_tokens -= 1.0
        self._looked_up[sender_id] = now
        self._looked_up.move_to_end(sender_id)
        while len(self._looked_up) > _REMEMBERED_IDS:
            self._looked_up.popitem(last=False)
        return True

    def take_sender(self, sender_id: bytes, *, known: bool = True) -> list[Held]:
        """End the look-up of ``sender_id``; remove and return its held samples.

        ``known`` says what the look-up found: the samples are then to be opened
        again (``True``) or rejected (``False``).
        """
        slot = self._senders.pop(sender_id, None)
        event = SlotEvent.RESOLVED if known else SlotEvent.DENIED
        if slot is None:
            self._apply(_Slot(SlotState.FREE, []), event)
            return []
        self._apply(slot, event)
        return slot.items

    # --- both ----------------------------------------------------------------

    def expired(self) -> list[Held]:
        """Remove and return every sample that waited longer than ``ttl``."""
        limit = self._clock() - self.ttl
        out: list[Held] = []
        for key in [k for k, s in self._keys.items() if self._expire(s, limit, out)]:
            del self._keys[key]
        for sid in [k for k, s in self._senders.items() if self._expire(s, limit, out)]:
            del self._senders[sid]
        return out

    def _expire(self, slot: _Slot, limit: float, out: list[Held]) -> bool:
        """Move the samples of ``slot`` older than ``limit`` to ``out``; ``True`` if it is free."""
        old = [h for h in slot.items if h.since <= limit]
        if old:
            keep = [h for h in slot.items if h.since > limit]
            self._apply(slot, SlotEvent.EXPIRE if keep else SlotEvent.EXPIRE_LAST)
            out.extend(old)
            slot.items = keep
        return slot.state is SlotState.FREE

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
