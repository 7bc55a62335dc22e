"""The receive core of a :class:`~skyseal.transport.SecureNode`: bytes in, actions out.

Shaped as h11 shapes a protocol: no threads, no locks, no Zenoh, no clock
reads. The node hands it each sample Zenoh delivered,
``feed(sub, keyexpr, data, now)``, asks it for the worker's next piece of work,
``step(now)``, and carries out the actions both return, in order:

* :class:`Deliver` — a verified message for a subscription;
* :class:`Reject` — a final rejection, to be counted, logged and alerted;
* :class:`AskKey` — send a key-recovery query for a stream (docs/transport.md §6.1);
* :class:`AskSender` — look an unknown sender up (``on_unknown_sender``).

The core owns the node's one :class:`~skyseal.crypto.Receiver`, the
:class:`~skyseal.transport._hold.HoldBook` (whose states are one transition
table), the :class:`~skyseal.transport._fanout.FanOut` and the sample queues.
It is not thread-safe: the node calls it under one lock and runs the actions
outside it.

Inline subscriptions: :meth:`ReceiveCore.feed` opens a sample at once (on
the caller's thread) when its subscription is ``inline``, its key matches
that subscription only and the worker has nothing of its stream (queued, in
hand or held); otherwise it queues it. The worker's :meth:`ReceiveCore.step`
takes one item and returns what it led to; :meth:`ReceiveCore.done` tells the
core that those actions ran, so the stream may go back to the inline path.
"""

from __future__ import annotations

import hashlib
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Final

from skyseal.crypto import Opened, Reason, Receiver, Rejected, Suite, TrustStore
from skyseal.keyring import KeyringValueError, matches
from skyseal.transport._fanout import FanOut
from skyseal.transport._hold import Held, HoldBook
from skyseal.transport._metrics import Metrics

__all__ = [
    "Action",
    "AskKey",
    "AskSender",
    "Deliver",
    "ReceiveCore",
    "Reject",
    "Route",
    "sender_id_of",
]

_MAGIC: Final = b"SKSL"
_MATCH_CACHE: Final = 1024


def sender_id_of(data: bytes) -> bytes | None:
    """The (unauthenticated) sender id of an envelope's fixed header (envelope-v1 §2.1)."""
    if len(data) < 24 or data[:4] != _MAGIC or data[4] != 1:
        return None
    return bytes(data[8:24])


# --- actions --------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Deliver:
    """Hand ``opened`` to subscription ``sub``."""

    sub: int
    opened: Opened


@dataclass(frozen=True, slots=True)
class Reject:
    """A final rejection on ``keyexpr`` (``sub`` is ``None`` for a key reply)."""

    sub: int | None
    keyexpr: str
    reason: Reason


@dataclass(frozen=True, slots=True)
class AskKey:
    """Query the content key of ``sender_id``'s stream on ``keyexpr``."""

    sender_id: bytes
    keyexpr: str


@dataclass(frozen=True, slots=True)
class AskSender:
    """Look ``sender_id`` up; answer with :meth:`ReceiveCore.post_sender_result`."""

    sender_id: bytes


Action = Deliver | Reject | AskKey | AskSender


@dataclass(slots=True)
class Route:
    """What the core knows of one subscription."""

    id: int
    keyexpr: str
    content_type: str | None
    suites: tuple[Suite, ...]
    queue_size: int
    inline: bool = False
    max_payload: int | None = None  # the route's payload cap (None: the receiver's)
    overflow: int = 0  # samples of this subscription dropped from a full queue
    inbox: deque[tuple[str, bytes, float]] = field(default_factory=deque)


@dataclass(frozen=True, slots=True)
class _KeyReply:
    sender_id: bytes
    keyexpr: str
    envelope: bytes


@dataclass(frozen=True, slots=True)
class _SenderResult:
    sender_id: bytes
    known: bool


_Stream = tuple[int, bytes | None, str]  # (subscription, sender id, keyexpr) on the worker


class ReceiveCore:
    """The receive side of one node (see the module docstring).

    Args:
        receiver: the node's receiver (the core is its only user).
        trust: the receiver's trust store (fan-out copies re-check revocation).
        metrics: counts ``held``, ``overflow`` and ``unwraps`` here.
        hold_seconds: how long a sample may wait for its key or sender.
        key_query_interval: least seconds between key queries per stream.
        fanout_seconds: how long a fan-out copy is remembered.
        look_up_senders: whether ``UNKNOWN_SENDER`` samples are held for a look-up.
        now: the monotonic time at creation (seconds).
    """

    __slots__ = ("_control", "_fanout", "_holds", "_in_hand", "_look_up", "_match_cache",
                 "_metrics", "_now", "_order", "_receiver", "_routes", "_rr", "_trust",
                 "_unwraps_seen", "_worker")

    def __init__(self, receiver: Receiver, trust: TrustStore, *, metrics: Metrics,
                 hold_seconds: float, key_query_interval: float, fanout_seconds: float,
                 look_up_senders: bool, now: float) -> None:
        self._receiver = receiver
        self._trust = trust
        self._metrics = metrics
        self._look_up = look_up_senders
        self._now = now
        clock: Callable[[], float] = self._clock
        self._holds = HoldBook(ttl=hold_seconds, query_interval=key_query_interval, clock=clock)
        self._fanout = FanOut(ttl=fanout_seconds, clock=clock)
        self._routes: dict[int, Route] = {}
        self._order: list[int] = []
        self._rr = 0
        self._match_cache: dict[str, tuple[int, ...]] = {}
        self._control: deque[_KeyReply | _SenderResult] = deque()
        self._worker: Counter[_Stream] = Counter()  # samples queued for the worker, per stream
        self._in_hand: _Stream | None = None  # the stream of the worker's current step
        self._unwraps_seen = receiver.unwraps

    def _clock(self) -> float:
        return self._now

    @property
    def receiver(self) -> Receiver:
        """The node's receiver."""
        return self._receiver

    @property
    def holds(self) -> HoldBook:
        """The hold book (read it under the node's lock)."""
        return self._holds

    # --- subscriptions ------------------------------------------------------------

    def add(self, route: Route) -> None:
        """Start routing samples to ``route``."""
        self._routes[route.id] = route
        self._order.append(route.id)
        self._match_cache.clear()

    def remove(self, sub: int) -> None:
        """Stop routing to subscription ``sub``; its queued samples are dropped."""
        route = self._routes.pop(sub, None)
        if route is None:
            return
        route.inbox.clear()
        self._order.remove(sub)
        self._match_cache.clear()
        for stream in [s for s in self._worker if s[0] == sub]:
            del self._worker[stream]

    def route(self, sub: int) -> Route | None:
        """The live subscription ``sub``, or ``None``."""
        return self._routes.get(sub)

    def matching(self, keyexpr: str) -> tuple[int, ...]:
        """Ids of the live subscriptions whose expression matches the key ``keyexpr``."""
        hit = self._match_cache.get(keyexpr)
        if hit is not None:
            return hit
        out = []
        for route in self._routes.values():
            try:
                if matches(route.keyexpr, keyexpr):
                    out.append(route.id)
            except KeyringValueError:
                continue
        if len(self._match_cache) >= _MATCH_CACHE:
            self._match_cache.clear()
        ids = self._match_cache[keyexpr] = tuple(out)
        return ids

    # --- the Zenoh side -------------------------------------------------------------

    def feed(self, sub: int, keyexpr: str, data: bytes, now: float) -> list[Action]:
        """A sample Zenoh delivered to subscription ``sub`` at ``now`` (monotonic seconds).

        First the ingress filter (:meth:`~skyseal.crypto.Receiver.precheck`: the
        route's size cap, structure, key expression, content type, sender known,
        unrevoked and granted for this exact key, recipient, timestamp within
        skew and after the receiver's start, sequence number not a replay by the
        window): what fails is rejected here, counted as ``filtered``, and never
        queued; no hash, signature or unwrap is spent on it. An unknown sender
        is held for a look-up instead when the hold book's budget allows.

        Returns:
            What to do now: the filter's rejection; for an inline subscription
            whose sample could be opened at once, its delivery or rejection;
            otherwise nothing (the sample is queued for :meth:`step`, or dropped
            and counted as ``overflow`` when the subscription's queue is full).
        """
        self._now = now
        route = self._routes.get(sub)
        if route is None:
            return []
        single = len(self.matching(keyexpr)) == 1
        # a key several subscriptions match arrives once per subscription: the copies
        # after the first are judged by the fan-out, not by the window (replay=False)
        reason = self._receiver.precheck(data, keyexpr=keyexpr, content_type=route.content_type,
                                         suites=route.suites, max_payload=route.max_payload,
                                         replay=single)
        if reason is not None:
            return self._filtered(route, keyexpr, data, now, reason)
        if route.inline and single and self._inline_ok(route, keyexpr, data):
            return self._inline(route, keyexpr, data, now)
        self._queue(route, keyexpr, data, now)
        return []

    def too_large(self, sub: int, keyexpr: str) -> list[Action]:
        """Zenoh's payload for ``sub`` was longer than the route allows: never copied."""
        self._metrics.add("filtered")
        return [Reject(sub if sub in self._routes else None, keyexpr, Reason.TOO_LARGE)]

    def _filtered(self, route: Route, keyexpr: str, data: bytes, now: float,
                  reason: Reason) -> list[Action]:
        if reason is Reason.UNKNOWN_SENDER and self._look_up:
            out = self._rejected(route, keyexpr, data, now, reason)  # held, if budget allows
            if out and isinstance(out[-1], Reject):
                self._metrics.add("filtered")
            return out
        self._metrics.add("filtered")
        return [Reject(route.id, keyexpr, reason)]

    def _stream_busy(self, stream: _Stream) -> bool:
        """Whether the worker has samples of ``stream``: queued, in hand or held."""
        _sub, sid, keyexpr = stream
        if self._worker[stream] or self._in_hand == stream:
            return True
        return sid is not None and (self._holds.waiting_for_key(sid, keyexpr)
                                    or self._holds.waiting_for_sender(sid))

    def _inline_ok(self, route: Route, keyexpr: str, data: bytes) -> bool:
        # not behind older samples of its stream, nor released after them
        return not self._stream_busy((route.id, sender_id_of(data), keyexpr))

    def _inline(self, route: Route, keyexpr: str, data: bytes, now: float) -> list[Action]:
        result = self._open(route, keyexpr, data)
        if isinstance(result, Reason):
            return self._rejected(route, keyexpr, data, now, result)
        return [] if result.is_key else [Deliver(route.id, result)]

    def _queue(self, route: Route, keyexpr: str, data: bytes, now: float) -> None:
        if len(route.inbox) >= route.queue_size:
            route.overflow += 1
            self._metrics.add("overflow")
            return
        route.inbox.append((keyexpr, data, now))
        self._worker[(route.id, sender_id_of(data), keyexpr)] += 1

    # --- the worker side ------------------------------------------------------------

    def post_key_reply(self, sender_id: bytes, keyexpr: str, envelope: bytes) -> None:
        """A candidate reply to a key query, for the worker to open."""
        self._control.append(_KeyReply(sender_id, keyexpr, envelope))

    def post_sender_result(self, sender_id: bytes, known: bool) -> None:
        """The answer of a look-up asked with :class:`AskSender`."""
        self._control.append(_SenderResult(sender_id, known))

    def pending(self) -> bool:
        """Whether :meth:`step` has a control result or a sample to take."""
        return bool(self._control) or any(r.inbox for r in self._routes.values())

    def idle(self) -> bool:
        """Whether the worker has no sample at all: none queued, in hand or held."""
        return not self._worker and self._in_hand is None and not len(self._holds) \
            and not self.pending()

    def next_deadline(self) -> float | None:
        """When :meth:`step` next has timed work (holds expiring or re-queried)."""
        return self._holds.next_deadline()

    def step(self, now: float) -> list[Action] | None:
        """The worker's next piece of work: control results first, then samples.

        Returns:
            The actions it led to (possibly none), or ``None`` when there was
            nothing to do. Call :meth:`done` once the actions ran.
        """
        self._now = now
        out: list[Action] | None = None
        if self._control:
            item = self._control.popleft()
            out = (self._on_key_reply(item) if isinstance(item, _KeyReply)
                   else self._on_sender_result(item))
        else:
            taken = self._take()
            if taken is not None:
                route, keyexpr, data, since = taken
                self._in_hand = (route.id, sender_id_of(data), keyexpr)
                self._worker[self._in_hand] -= 1
                if self._worker[self._in_hand] <= 0:
                    del self._worker[self._in_hand]
                out = self._process(route, keyexpr, data, since)
        due = self._housekeeping()
        if due:
            out = [*(out or []), *due]
        return out

    def done(self) -> None:
        """The actions of the last :meth:`step` ran: its stream may go inline again."""
        self._in_hand = None

    def _take(self) -> tuple[Route, str, bytes, float] | None:
        """The next queued sample, round-robin over subscriptions."""
        n = len(self._order)
        for i in range(n):
            route = self._routes[self._order[(self._rr + i) % n]]
            if route.inbox:
                self._rr = (self._rr + i + 1) % n
                keyexpr, data, since = route.inbox.popleft()
                return route, keyexpr, data, since
        return None

    def _housekeeping(self) -> list[Action]:
        deadline = self._holds.next_deadline()
        if deadline is None or self._now < deadline:
            return []
        out: list[Action] = [Reject(h.sub if h.sub in self._routes else None, h.keyexpr,
                                    h.reason) for h in self._holds.expired()]
        out += [AskKey(sid, keyexpr) for sid, keyexpr in self._holds.requery()]
        return out

    # --- opening --------------------------------------------------------------------

    def _count_unwraps(self) -> None:
        now = self._receiver.unwraps
        if now != self._unwraps_seen:
            self._metrics.add("unwraps", now - self._unwraps_seen)
            self._unwraps_seen = now

    def _open(self, route: Route, keyexpr: str, data: bytes) -> Opened | Reason:
        try:
            return self._receiver.open(data, keyexpr=keyexpr, content_type=route.content_type,
                                       suites=route.suites, max_payload=route.max_payload)
        except Rejected as exc:
            return exc.reason
        finally:
            self._count_unwraps()

    def _process(self, route: Route, keyexpr: str, data: bytes, since: float, *,
                 releasing: bool = False) -> list[Action]:
        """Open one sample for ``route`` (fan-out first) and say what follows."""
        matching = self.matching(keyexpr)
        digest = None
        if len(matching) > 1:
            digest = hashlib.sha256(data).digest()
            known, copy = self._fanout.claim(digest, route.id)
            if known:
                if copy is None:
                    return [Reject(route.id, keyexpr, Reason.REPLAYED)]
                return self._copy(route, copy)
        result = self._open(route, keyexpr, data)
        if isinstance(result, Reason):
            return self._rejected(route, keyexpr, data, since, result)
        if digest is not None:
            self._fanout.add(digest, result, set(self.matching(keyexpr)) - {route.id})
        out: list[Action] = []
        sender_id = result.sender.sender_id
        if not releasing and self._holds.waiting_for_key(sender_id, keyexpr):
            out += self._release_key(sender_id, keyexpr)  # older samples first
        if not result.is_key:
            out.append(Deliver(route.id, result))
        return out

    def _copy(self, route: Route, opened: Opened) -> list[Action]:
        """An envelope opened for another subscription, under this one's rules."""
        if route.content_type is not None and opened.content_type != route.content_type:
            return [Reject(route.id, opened.keyexpr, Reason.WRONG_CONTENT_TYPE)]
        if opened.suite not in route.suites:
            return [Reject(route.id, opened.keyexpr, Reason.UNSUPPORTED_SUITE)]
        current = self._trust.peer(opened.sender.sender_id)
        if current is None or current.revoked:
            return [Reject(route.id, opened.keyexpr,
                           Reason.UNKNOWN_SENDER if current is None else Reason.REVOKED)]
        return [] if opened.is_key else [Deliver(route.id, opened)]

    def _rejected(self, route: Route, keyexpr: str, data: bytes, since: float,
                  reason: Reason) -> list[Action]:
        """Hold what may be opened later, reject the rest."""
        sender_id = sender_id_of(data)
        if sender_id is not None and reason is Reason.UNKNOWN_KEY:
            held, ask = self._holds.hold_for_key(sender_id, Held(route.id, keyexpr, data,
                                                                 since, reason))
            if held:
                self._metrics.add("held")
                return [AskKey(sender_id, keyexpr)] if ask else []
        elif sender_id is not None and reason is Reason.UNKNOWN_SENDER and self._look_up:
            held, ask = self._holds.hold_for_sender(sender_id, Held(route.id, keyexpr, data,
                                                                    since, reason))
            if held:
                self._metrics.add("held")
                return [AskSender(sender_id)] if ask else []
        return [Reject(route.id, keyexpr, reason)]

    def _reopen(self, held: Iterable[Held]) -> list[Action]:
        out: list[Action] = []
        for h in held:
            route = self._routes.get(h.sub)
            if route is not None:
                out += self._process(route, h.keyexpr, h.data, h.since, releasing=True)
        return out

    def _release_key(self, sender_id: bytes, keyexpr: str) -> list[Action]:
        return self._reopen(self._holds.take_key(sender_id, keyexpr))

    def _on_key_reply(self, reply: _KeyReply) -> list[Action]:
        try:
            opened = self._receiver.open(reply.envelope, keyexpr=reply.keyexpr)
        except Rejected as exc:
            return [Reject(None, reply.keyexpr, exc.reason)]  # e.g. a rogue responder's junk
        finally:
            self._count_unwraps()
        del opened  # a KEY envelope: the key is in the cache now (data would be odd, harmless)
        return self._release_key(reply.sender_id, reply.keyexpr)

    def _on_sender_result(self, result: _SenderResult) -> list[Action]:
        held = self._holds.take_sender(result.sender_id, known=result.known)
        if result.known:
            return self._reopen(held)
        return [Reject(h.sub if h.sub in self._routes else None, h.keyexpr, h.reason)
                for h in held]
