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
outside it; only :meth:`ReceiveCore.check_ahead`, which changes nothing, runs
outside that lock.

The receive pipeline (docs/transport.md §4):

1. **Ingress filter** (:meth:`ReceiveCore.feed`, on Zenoh's thread):
   :meth:`~skyseal.crypto.Receiver.precheck`, constant work per sample. What
   fails is rejected at once and never queued.
2. **Per-stream queues.** A *stream* is ``(sender id, epoch)`` as the header
   says. A stream some sample of which verified (opened, or held for its key
   after its signature checked) has a bounded queue of its own; samples of
   every other stream, the unknown and the failing, share one small queue.
   Both drop their oldest sample when full.
3. **Verified first** (:meth:`ReceiveCore.step`): the worker serves the
   verified streams round-robin; the shared queue only when none of them has
   work, and at most ``unverified_rate`` samples a second. So a verified
   stream's wait does not depend on how much junk arrives.
4. Only then the expensive steps (``Receiver.open``: hash, signature, unwrap,
   decrypt), bounded by the route's cap.

Inline subscriptions: :meth:`ReceiveCore.feed` opens a sample at once (on
the caller's thread) when its subscription is ``inline``, its key matches
that subscription only, its stream has verified and the worker has nothing of
that stream (queued, in hand or held); otherwise it queues it. The worker's
:meth:`ReceiveCore.step` takes one item and returns what it led to;
:meth:`ReceiveCore.done` tells the core that those actions ran, so the stream
may go back to the inline path.
"""

from __future__ import annotations

import hashlib
import itertools
import math
import struct
from collections import Counter, OrderedDict, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Final

from skyseal.crypto import SUITES, Opened, Reason, Receiver, Rejected, Suite, TrustStore
from skyseal.crypto._codec import KIND_KEY
from skyseal.crypto._stream import SignatureCheck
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
_KIND_AT: Final = 6  # offset of the envelope's kind byte (docs/envelope-v1.md §2.1)
_MATCH_CACHE: Final = 1024
_MAX_STREAMS: Final = 4096  # verified streams remembered (least recently verified go first)
# samples kept per stream in the unverified class: a new publisher's first burst (before
# the worker has opened its first sample) fits; a full stream loses its second-oldest,
# never its first, which carries the stream's content-key block and proves the stream
_UNVERIFIED_PER_STREAM: Final = 16
_RECENT: Final = 4096  # identities of recently accepted envelopes (a replay of one: 1 lookup)
_EVICT_SCAN: Final = 8  # streams looked at, oldest first, for one to evict
_SEEN: Final = 1024  # unverified streams whose arrivals are remembered beyond their samples

_FIXED_LEN: Final = 70  # envelope-v1 fixed header
_SUITE_AT: Final = 5  # offset of the suite id
# stream-authenticated suites (envelope-v1 §3.3): their UNKNOWN_KEY comes before any
# authentication, so it proves no stream
_STREAM_SUITES: Final = frozenset(s.id for s in SUITES.values() if s.stream)
# what Receiver.open decides before its hash (the precheck's reasons); the others need one
_CHEAP: Final = frozenset(Reason) - {Reason.BAD_SIGNATURE, Reason.UNKNOWN_KEY,
                                     Reason.DECRYPT_FAILED, Reason.LATE}
# the envelope bytes a stream-authenticated DATA envelope's opening passes through
# AES-GCM (and SHA-256 for its MACs) for one token of the inline budget: about one
# signature check's time (bench crypto: 64 KiB costs an ed25519 receiver about 57 µs
# more than a setpoint does, one verification about 48)
_INLINE_AEAD_UNIT: Final = 65536.0

StreamKey = tuple[bytes, int]
"""``(sender id, epoch)`` as an envelope's header says (unauthenticated until opened)."""


def _identity(data: bytes) -> bytes:
    """What tells byte-identical copies apart in constant time, without a hash over the
    input: the fixed header (sender, epoch, sequence number, timestamp, nonce), the
    signature's last 32 bytes and the length. A tampered copy that keeps all of them
    is taken for a copy: rejected as ``REPLAYED`` rather than for what it changed."""
    return data[:_FIXED_LEN] + data[-32:] + len(data).to_bytes(4, "big")


def sender_id_of(data: bytes) -> bytes | None:
    """The (unauthenticated) sender id of an envelope's fixed header (envelope-v1 §2.1)."""
    if len(data) < 24 or data[:4] != _MAGIC or data[4] != 1:
        return None
    return bytes(data[8:24])


_STREAM_AT: Final = struct.Struct(">16sQ")  # sender id, epoch at offset 8 (§2.1)
_KEY_AT: Final = struct.Struct(">16sQ16xI")  # sender id, epoch, (seq, timestamp), key id
_KEY_KIND: Final = bytes([KIND_KEY])


def _stream_of(data: bytes) -> StreamKey:
    """The stream of an envelope the ingress filter passed (its fixed header is whole)."""
    sid, epoch = _STREAM_AT.unpack_from(data, 8)  # one call, on every sample's path
    return sid, epoch


def _claimed_stream(data: bytes) -> StreamKey | None:
    """The stream a v1 header claims, or ``None`` (nothing in it is checked yet)."""
    if len(data) < _FIXED_LEN or data[4] != 1 or data[:4] != _MAGIC:
        return None
    sid, epoch = _STREAM_AT.unpack_from(data, 8)
    return sid, epoch


# --- actions --------------------------------------------------------------------------


@dataclass(slots=True)
class Deliver:
    """Hand ``opened`` to subscription ``sub``.

    A value, never changed once made; not ``frozen`` only because a frozen
    dataclass's ``__init__`` costs a microsecond more, on every delivery.

    ``received`` is when Zenoh handed the sample to the core and ``taken`` when
    its opening began (the ``now`` of :meth:`ReceiveCore.feed` or
    :meth:`ReceiveCore.step`), both in the core's monotonic seconds; ``source``
    the router's timestamp of it (wall seconds) when it was fed one, else NaN.
    """

    sub: int
    opened: Opened
    received: float = math.nan
    taken: float = math.nan
    source: float = math.nan


@dataclass(frozen=True, slots=True)
class Reject:
    """A final rejection on ``keyexpr`` (``sub`` is ``None`` for a key reply).

    ``sender_id``: who the envelope says sent it, when its header was read (not
    proven unless it opened: a fan-out copy's), else ``None``. Information for
    whoever watches rejections: not part of the verdict, so not compared."""

    sub: int | None
    keyexpr: str
    reason: Reason
    sender_id: bytes | None = field(default=None, compare=False)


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
    queue_size: int  # per stream, for this subscription's samples
    inline: bool = False
    max_payload: int | None = None  # the route's payload cap (None: the receiver's)
    overflow: int = 0  # samples of this subscription dropped from a full stream queue
    suite_ids: frozenset[int] = frozenset()  # of ``suites`` (set from them)
    max_rate: float | None = None  # samples/s of one stream delivered at most (None: no cap)
    max_burst: float = 1.0

    def __post_init__(self) -> None:
        self.suite_ids = frozenset(s.id for s in self.suites)


@dataclass(slots=True)
class _Sample:
    sub: int
    keyexpr: str
    data: bytes = field(repr=False)
    since: float
    stream: StreamKey
    source: float = math.nan  # the router's timestamp (wall s), if the node was given it


@dataclass(frozen=True, slots=True)
class Pending:
    """A sample :meth:`ReceiveCore.take` handed out for :meth:`ReceiveCore.finish`."""

    sample: _Sample


@dataclass(slots=True)
class _Stream:
    """A stream's queue: a verified one's (with its place in the round-robin), or an
    unverified one's in the shared class (with how often it arrived)."""

    key: StreamKey
    queue: deque[_Sample] = field(default_factory=deque)
    ready: bool = False  # verified: in the round-robin of streams with queued samples
    inline: _Bucket | None = None  # verified: its samples opened on Zenoh's thread, at most
    rate: _Bucket | None = None  # verified, on a route with max_rate: its samples delivered


@dataclass(frozen=True, slots=True)
class _KeyReply:
    sender_id: bytes
    keyexpr: str
    envelope: bytes


@dataclass(frozen=True, slots=True)
class _SenderResult:
    sender_id: bytes
    known: bool


class _Bucket:
    """A token bucket over the core's monotonic ``now`` (seconds)."""

    __slots__ = ("burst", "last", "rate", "tokens")

    def __init__(self, rate: float, burst: float, now: float) -> None:
        self.rate, self.burst, self.tokens, self.last = rate, burst, burst, now

    def _fill(self, now: float) -> None:
        if now > self.last:
            self.tokens = min(self.burst, self.tokens + (now - self.last) * self.rate)
            self.last = now

    def take(self, now: float, cost: float = 1.0) -> bool:
        """Spend ``cost`` tokens if there are that many."""
        if now > self.last:  # _fill, inline: a call less per sample of an inline stream
            tokens = self.tokens + (now - self.last) * self.rate
            self.tokens = tokens if tokens < self.burst else self.burst
            self.last = now
        if self.tokens >= cost:
            self.tokens -= cost
            return True
        return False

    def ready_at(self, now: float) -> float:
        """When a token will be there (``now`` if one is)."""
        self._fill(now)
        return now if self.tokens >= 1.0 else now + (1.0 - self.tokens) / self.rate


class ReceiveCore:
    """The receive side of one node (see the module docstring).

    Args:
        receiver: the node's receiver (the core is its only user).
        trust: the receiver's trust store (fan-out copies re-check revocation).
        metrics: counts ``held``, ``overflow``, ``filtered``, ``unverified_dropped``
            and ``unwraps`` here.
        hold_seconds: how long a sample may wait for its key or sender.
        key_query_interval: least seconds between key queries per stream.
        fanout_seconds: how long a fan-out copy is remembered.
        look_up_senders: whether ``UNKNOWN_SENDER`` samples are held for a look-up.
        now: the monotonic time at creation (seconds).
        unverified_rate: samples of streams that have not verified opened per
            second at most (the burst is a quarter second's worth, at least 1).
        unverified_queue: the shared queue of those samples (oldest dropped).
        inline_rate: samples per second of one verified stream that an inline
            subscription opens on Zenoh's thread (the burst is a quarter second's
            worth, at least 1); beyond it the stream's samples wait in its queue
            for the worker, so a fast stream (an insider's flood, replays under a
            genuine stream's id) never holds up the thread every sample comes on.
    """

    __slots__ = (
        "_budget",
        "_control",
        "_fanout",
        "_holds",
        "_in_hand",
        "_inline_rate",
        "_look_up",
        "_match_cache",
        "_metrics",
        "_now",
        "_pending",
        "_ready",
        "_receiver",
        "_recent",
        "_recent_ttl",
        "_routes",
        "_seen",
        "_streams",
        "_trust",
        "_unverified",
        "_unverified_n",
        "_unverified_size",
        "_unwraps_seen",
        "wakeups",
    )

    def __init__(self, receiver: Receiver, trust: TrustStore, *, metrics: Metrics,
                 hold_seconds: float, key_query_interval: float, fanout_seconds: float,
                 look_up_senders: bool, now: float, unverified_rate: float = 200.0,
                 unverified_queue: int = 64, inline_rate: float = 200.0) -> None:
        self._receiver = receiver
        self._trust = trust
        self._metrics = metrics
        self._look_up = look_up_senders
        self._now = now
        clock: Callable[[], float] = self._clock
        self._holds = HoldBook(ttl=hold_seconds, query_interval=key_query_interval, clock=clock)
        self._fanout = FanOut(ttl=fanout_seconds, clock=clock)
        self._routes: dict[int, Route] = {}
        self._match_cache: dict[str, tuple[int, ...]] = {}
        self._control: deque[_KeyReply | _SenderResult] = deque()
        self._streams: OrderedDict[StreamKey, _Stream] = OrderedDict()  # verified, LRU
        self._ready: deque[_Stream] = deque()  # verified streams with samples, round-robin
        # unverified streams in the order they came (a served one goes last: round-robin);
        # at most unverified_queue samples in all
        self._unverified: OrderedDict[StreamKey, _Stream] = OrderedDict()
        self._unverified_n = 0
        self._unverified_size = unverified_queue
        # how often each recent unverified stream arrived, beyond the life of its samples:
        # a stream that keeps sending is not evicted for one seen once
        self._seen: OrderedDict[StreamKey, int] = OrderedDict()
        self._budget = _Bucket(unverified_rate, max(1.0, unverified_rate / 4), now)
        self._inline_rate = inline_rate
        # identities of envelopes accepted on single-subscription keys: (keyexpr, until)
        self._recent: OrderedDict[bytes, tuple[str, float]] = OrderedDict()
        self._recent_ttl = fanout_seconds
        self._pending: Counter[StreamKey] = Counter()  # queued samples per stream, all queues
        self._in_hand: set[StreamKey] = set()  # streams the worker's current step touches
        self._unwraps_seen = receiver.unwraps
        self.wakeups = 0
        """Grows whenever the worker's schedule changed (a sample queued or held): a
        caller whose :meth:`feed` changed it wakes the worker, and only then."""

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

    def verified(self, sender_id: bytes, epoch: int) -> bool:
        """Whether the stream ``(sender_id, epoch)`` has verified (is served first)."""
        return (sender_id, epoch) in self._streams

    # --- subscriptions ------------------------------------------------------------

    def add(self, route: Route) -> None:
        """Start routing samples to ``route``."""
        self._routes[route.id] = route
        self._match_cache.clear()

    def remove(self, sub: int) -> None:
        """Stop routing to subscription ``sub``; its queued samples are dropped."""
        if self._routes.pop(sub, None) is None:
            return
        self._match_cache.clear()
        for stream in self._streams.values():
            self._drop_sub(stream.queue, sub)
        for key in list(self._unverified):
            stream = self._unverified[key]
            self._unverified_n -= self._drop_sub(stream.queue, sub)
            if not stream.queue:
                del self._unverified[key]

    def _drop_sub(self, queue: deque[_Sample], sub: int) -> int:
        keep = [s for s in queue if s.sub != sub]
        for s in queue:
            if s.sub == sub:
                self._unpend(s.stream)
        dropped = len(queue) - len(keep)
        queue.clear()
        queue.extend(keep)
        return dropped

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

    def feed(self, sub: int, keyexpr: str, data: bytes, now: float,
             source: float = math.nan) -> list[Action]:
        """A sample Zenoh delivered to subscription ``sub`` at ``now`` (monotonic seconds).

        First the ingress filter (:meth:`~skyseal.crypto.Receiver.precheck`: the
        route's size cap, structure, key expression, content type, sender known,
        unrevoked and granted for this exact key, recipient, timestamp within
        skew and after the receiver's start, sequence number not a replay by the
        window): what fails is rejected here, counted as ``filtered``, and never
        queued; no hash, signature or unwrap is spent on it. An unknown sender
        is held for a look-up instead when the hold book's budget allows.
        What passes goes to its stream's queue if the stream has verified, else
        to the shared queue of unverified streams.

        Returns:
            What to do now: the filter's rejection; for an inline subscription
            whose sample could be opened at once, its delivery or rejection;
            otherwise nothing (the sample is queued for :meth:`step`).

        ``source`` (the router's timestamp of the sample, wall seconds) is only
        carried to its :class:`Deliver`, for latency accounting.
        """
        out = self.feed_one(sub, keyexpr, data, now, source)
        return [Deliver(sub, out, now, now, source)] if isinstance(out, Opened) else out

    def feed_one(self, sub: int, keyexpr: str, data: bytes, now: float,  # noqa: PLR0911 - per verdict
                 source: float = math.nan) -> Opened | list[Action]:
        """:meth:`feed`, where an inline route's sample opened at once for ``sub`` alone is
        the :class:`~skyseal.crypto.Opened` itself (to deliver to ``sub``, received and
        taken at ``now``), not a :class:`Deliver` in a list: the node's callback."""
        self._now = now
        route = self._routes.get(sub)
        if route is None:
            return []
        if route.inline and len(data) >= _FIXED_LEN:
            stream_suite = data[_SUITE_AT] in _STREAM_SUITES
            if data[_KIND_AT:_KIND_AT + 1] != _KEY_KIND:
                hot = self._hot(route, keyexpr, data, now, source, stream_suite=stream_suite)
                if hot is not None:
                    return hot
            elif stream_suite and self._known_key(data):
                return []
        elif data[_KIND_AT:_KIND_AT + 1] == _KEY_KIND and self._known_key(data):
            return []
        matching = self._match_cache.get(keyexpr)
        if matching is None:
            matching = self.matching(keyexpr)
        single = len(matching) == 1
        claimed = _claimed_stream(data) if single else None
        verified = self._streams.get(claimed) if claimed is not None else None
        if verified is not None:
            # the pre-gate's verified case, inline (every sample of a verified stream); not
            # for a stream-authenticated suite, whose receiver refuses a replay of an
            # established stream at about the cost of this look-up (Receiver.open_next)
            ident = None
            if data[_SUITE_AT] not in _STREAM_SUITES:
                ident = _identity(data)
                seen = self._recent.get(ident)
                if seen is not None and seen[0] == keyexpr and seen[1] >= now:
                    self._metrics.add("filtered")
                    return [Reject(sub, keyexpr, Reason.REPLAYED, data[8:24])]
        else:
            ident = None
            early = self._pregate(route, keyexpr, data, now, claimed=claimed, verified=None)
            if early is not None:
                return early
        # (a verified stream's header is whole: its suite and kind bytes are there)
        stream_suite = verified is not None and data[_SUITE_AT] in _STREAM_SUITES
        if route.inline and verified is not None \
                and not self._stream_busy(verified.key, keyexpr, stream_suite=stream_suite) \
                and self._inline_turn(verified, now, len(data) / _INLINE_AEAD_UNIT
                                      if stream_suite and data[_KIND_AT:_KIND_AT + 1]
                                      != _KEY_KIND else 1.0):
            # the common case of an inline route: a verified stream's next sample. open()
            # runs the filter's checks first, with the same verdicts (the precheck is pinned
            # to them), so the filter is not run twice; what they reject is counted alike
            out = self._process(route, keyexpr, data, now, source=source, matching=matching,
                                ident=ident)
            if out and isinstance(out[-1], Reject) and out[-1].reason in _CHEAP:
                self._metrics.add("filtered")
            return out
        return self._filter_or_queue(route, keyexpr, data, now, source, single=single)

    def _filter_or_queue(self, route: Route, keyexpr: str, data: bytes, now: float,
                         source: float, *, single: bool) -> list[Action]:
        """The ingress filter, then the worker's queue: what :meth:`feed` does with a
        sample it does not open on Zenoh's thread."""
        # a key several subscriptions match arrives once per subscription: the copies
        # after the first are judged by the fan-out, not by the window (replay=False)
        reason = self._receiver.precheck(data, keyexpr=keyexpr, content_type=route.content_type,
                                         suites=route.suites, max_payload=route.max_payload,
                                         replay=single)
        if reason is not None:
            return self._filtered(route, keyexpr, data, now, reason)
        key = _stream_of(data)
        stream = self._streams.get(key)
        if stream is None:
            self._queue_unverified(_Sample(route.id, keyexpr, data, now, key, source))
            return []
        self._queue_verified(stream, route, _Sample(route.id, keyexpr, data, now, key, source))
        return []

    def _hot(self, route: Route, keyexpr: str, data: bytes, now: float,  # noqa: PLR0911 - one per condition
             source: float, *, stream_suite: bool) -> Opened | list[Action] | None:
        """The next DATA envelope of a verified stream on an inline route, the one
        subscription its key reaches: what :meth:`feed` and :meth:`_process` would do,
        in one frame, its delivery the opened envelope itself (:meth:`feed_one`).
        ``None`` when any condition of that case does not hold (the
        general path then runs, from the start); once the inline budget is spent, the
        general path's outcome for it directly (the filter, then the worker's queue).

        The conditions are the general path's for opening on Zenoh's thread: one
        subscription matches, the header is v1's, the stream has verified, the worker
        has none of its samples (queued, in hand or held for its sender, and for a
        signed suite held for its key) and its inline budget has a token. A stream
        suite's DATA envelopes prove nothing held for a key, so those holds are not
        looked at, and never bring a key. A signed suite's samples held for a key
        send this one the general way (it may bring the key and release them); a
        copy of one opened moments ago is refused by the same look-up as
        :meth:`feed`'s, and an opened one is remembered there, as
        :meth:`_process` does."""
        matching = self._match_cache.get(keyexpr)
        if matching is None or len(matching) != 1 or data[4] != 1 or data[:4] != _MAGIC:
            return None
        key = _STREAM_AT.unpack_from(data, 8)
        stream = self._streams.get(key)
        if stream is None or key in self._pending or key in self._in_hand:
            return None
        holds = self._holds
        if not holds.empty and (holds.waiting_for_sender(key[0]) or (
                not stream_suite and holds.waiting_for_key(key[0], keyexpr))):
            return None
        ident = None
        if not stream_suite:
            # feed's pre-gate for a verified stream: a copy of a sample opened moments ago
            ident = _identity(data)
            seen = self._recent.get(ident)
            if seen is not None and seen[0] == keyexpr and seen[1] >= now:
                self._metrics.add("filtered")
                return [Reject(route.id, keyexpr, Reason.REPLAYED, data[8:24])]
        bucket, cost = stream.inline, len(data) / _INLINE_AEAD_UNIT if stream_suite else 1.0
        if not (bucket.take(now, cost) if bucket is not None
                else self._inline_turn(stream, now, cost)):
            # what feed's general path would come to, its conditions being the same: the
            # filter and the worker, without looking everything up again (a flood of
            # copies older than the look-up's memory lands here, once the budget is spent)
            return self._filter_or_queue(route, keyexpr, data, now, source, single=True)
        receiver = self._receiver
        try:
            opened = receiver.open_next(data, keyexpr, route.content_type, route.suites,
                                        route.max_payload)
            if opened is None:  # not the next of its stream: the whole procedure
                opened = receiver.open(data, keyexpr=keyexpr, content_type=route.content_type,
                                       suites=route.suites, max_payload=route.max_payload)
        except Rejected as exc:
            # as _process: a stream suite's UNKNOWN_KEY proved nothing (never promotes);
            # a signed suite's came after its signature verified (the stream is genuine)
            if not stream_suite and exc.reason is Reason.UNKNOWN_KEY:
                self._streams.move_to_end(key)
            out = self._rejected(route, keyexpr, data, now, exc.reason)
            if out and isinstance(out[-1], Reject) and out[-1].reason in _CHEAP:
                self._metrics.add("filtered")
            return out
        finally:
            if receiver.unwraps != self._unwraps_seen:
                self._count_unwraps()
        if opened.is_key:  # pragma: no cover - the kind byte said DATA, and open checks it
            return []
        self._streams.move_to_end(key)  # _promote of a verified stream
        if ident is not None:  # one subscription: remember it (a copy: one lookup)
            recent = self._recent
            recent[ident] = (keyexpr, self._now + self._recent_ttl)
            if len(recent) > _RECENT:
                recent.popitem(last=False)
        if route.max_rate is not None and not self._rate_take(route, stream, now):
            return []
        return opened

    def _known_key(self, data: bytes) -> bool:
        """A stream-authenticated KEY envelope whose key the receiver holds already: a
        repeat (the publisher's burst and periodic announcements) that opening would
        not change; counted ``key_known`` and dropped for one cache lookup, before its
        signature check. Other suites' KEY envelopes are left to the receiver."""
        if len(data) < _FIXED_LEN or data[_SUITE_AT] not in _STREAM_SUITES \
                or data[4] != 1 or data[:4] != _MAGIC:
            return False
        sid, epoch, key_id = _KEY_AT.unpack_from(data, 8)
        if not self._receiver.has_key(sid, epoch, key_id):
            return False
        self._metrics.add("key_known")
        return True

    def _rate_take(self, route: Route, verified: _Stream, now: float) -> bool:
        """A token of ``verified``'s bucket on ``route`` (a stream faster than its route
        takes, an insider's genuine flood), spent by envelopes that were accepted, and
        only by them: copies of the stream's envelopes (replays, moved, stale) and
        envelopes forged under its id from its header on the link (a bad signature, a
        key it never announced) cannot use its budget up and starve the genuine stream.
        The price: an insider's genuine flood is verified before it is dropped; its
        samples wait in its own stream's bounded queue and take their turn with the
        other streams', so it costs CPU, not another stream's delivery."""
        if route.max_rate is None:
            return True
        if verified.rate is None:
            verified.rate = _Bucket(route.max_rate, route.max_burst, now)
        if verified.rate.take(now):
            return True
        self._metrics.add("rate_dropped")
        return False

    def _pregate(self, route: Route, keyexpr: str, data: bytes, now: float, *,
                 claimed: StreamKey | None, verified: _Stream | None,
                 ident: bytes | None = None) -> list[Action] | None:
        """The verdicts one lookup at the header's fixed offsets reaches, before the
        receiver's steps parse anything; ``None`` when none applies. ``ident`` is
        ``_identity(data)`` when the caller has it."""
        sub = route.id
        if verified is not None:
            # a copy of an envelope accepted on this key moments ago is a replay (the
            # window would say so, after parsing it): one dict lookup instead of the
            # receiver's steps, for a replay flood (:func:`_identity`)
            seen = self._recent.get(_identity(data) if ident is None else ident)
            if seen is not None and seen[0] == keyexpr and seen[1] >= now:
                self._metrics.add("filtered")
                return [Reject(sub, keyexpr, Reason.REPLAYED, data[8:24])]
        elif claimed is not None and self._trust.peer(claimed[0]) is None \
                and data[5] in route.suite_ids:
            # nobody the trust store knows, in a suite the route takes: one lookup at the
            # header's fixed offset instead of the receiver's steps. The one difference
            # from their order: the rest of an unknown sender's header is not looked at,
            # so a malformed envelope of an unknown sender counts as unknown_sender
            return self._filtered(route, keyexpr, data, now, Reason.UNKNOWN_SENDER)
        elif claimed is not None:
            waiting = self._unverified.get(claimed)
            if waiting is not None and len(waiting.queue) >= _UNVERIFIED_PER_STREAM:
                # an unverified stream that already waits with all it may keep: this one
                # would only push out its own second-oldest (a flood under one stream id,
                # such as a known sender's forgeries), so it goes before any parsing
                self._metrics.add("unverified_dropped")
                return []
        return None

    def _inline_turn(self, stream: _Stream, now: float, cost: float) -> bool:
        """Whether one more of ``stream``'s samples may be opened on Zenoh's thread.

        ``cost``, in tokens of the stream's inline budget: 1 for a sample whose
        opening checks a signature; for a stream-authenticated DATA envelope (one
        AES-GCM pass, no signature) its size in units of ``_INLINE_AEAD_UNIT``, so a
        setpoint costs about 1/400 of a token. The budget bounds the time Zenoh's
        thread spends opening one stream's samples; a small stream-authenticated
        sample costs that thread less opened than filtered and queued for the worker
        (one warm run, one process: ``Receiver.precheck`` alone 22 µs, the whole
        fast open 17), and queueing adds a hand-over to the worker's thread."""
        if stream.inline is None:
            rate = self._inline_rate
            stream.inline = _Bucket(rate, max(1.0, rate / 4), now)
        return stream.inline.take(now, cost)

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
        return [Reject(route.id, keyexpr, reason, sender_id_of(data))]

    def _stream_busy(self, key: StreamKey, keyexpr: str, *, stream_suite: bool = False) -> bool:
        """Whether the worker has samples of the stream: queued, in hand or held.

        ``stream_suite``: the sample is of a stream-authenticated suite, whose samples
        held for a key proved nothing (their UNKNOWN_KEY comes before any check), so
        they do not hold the verified stream's next sample back from the inline path
        (a flood of them under its id would; a genuine new key comes in a KEY envelope,
        and the samples under it are held too)."""
        # _pending keeps no zero counts (_unpend deletes them): membership is the test,
        # without Counter's __missing__ call for the common absent key
        if key in self._pending or key in self._in_hand:
            return True
        holds = self._holds
        if holds.empty:
            return False
        sid = key[0]
        return (not stream_suite and holds.waiting_for_key(sid, keyexpr)) \
            or holds.waiting_for_sender(sid)

    def _queue_verified(self, stream: _Stream, route: Route, sample: _Sample) -> None:
        self.wakeups += 1
        if len(stream.queue) >= route.queue_size:
            old = stream.queue.popleft()  # the oldest: a stale setpoint is worth least
            self._unpend(old.stream)
            dropped = self._routes.get(old.sub, route)
            dropped.overflow += 1
            self._metrics.add("overflow")
        stream.queue.append(sample)
        self._pending[sample.stream] += 1
        if not stream.ready:
            stream.ready = True
            self._ready.append(stream)

    def _queue_unverified(self, sample: _Sample) -> None:
        """Into the shared class: per stream (at most a few samples each), all bounded.

        Fair between streams, so one sender id flooding forgeries in one stream
        cannot crowd out a genuine new stream of the same id; when full, a stream
        seen once (random epochs, random ids) goes before one that keeps sending.
        """
        if not self._unverified_n:
            # the worker's wait already counts with the budget while the class has
            # samples: only its first sample changes the schedule (not every forgery)
            self.wakeups += 1
        key = sample.stream
        stream = self._unverified.get(key)
        if stream is None:  # in order of first arrival: sending often moves no one back
            stream = self._unverified[key] = _Stream(key)
        self._seen[key] = self._seen.pop(key, 0) + 1
        if len(self._seen) > _SEEN:
            self._seen.popitem(last=False)
        if len(stream.queue) >= _UNVERIFIED_PER_STREAM:
            self._drop_unverified(stream, keep_first=True)
        elif self._unverified_n >= self._unverified_size:
            self._drop_unverified(self._victim(stream))
        self._unverified.setdefault(key, stream)  # a drop may have emptied and removed it
        stream.queue.append(sample)
        self._unverified_n += 1
        self._pending[key] += 1

    def _victim(self, arriving: _Stream) -> _Stream:
        """The stream that loses its oldest sample when the shared class is full: among
        the few longest there, one seen only once, else the first of them."""
        fallback = None
        for key in itertools.islice(self._unverified, _EVICT_SCAN):
            stream = self._unverified[key]
            if stream is arriving or not stream.queue:
                continue
            if self._seen.get(key, 0) <= 1:
                return stream
            fallback = fallback or stream
        if fallback is None:  # the few oldest are all the arriving stream's: look further
            fallback = next((s for s in self._unverified.values()
                             if s is not arriving and s.queue), arriving)
        return fallback

    def _drop_unverified(self, stream: _Stream, *, keep_first: bool = False) -> None:
        if keep_first and len(stream.queue) > 1:
            first = stream.queue.popleft()
            old = stream.queue.popleft()  # the oldest after the first
            stream.queue.appendleft(first)
        else:
            old = stream.queue.popleft()  # its oldest
        self._unverified_n -= 1
        self._unpend(old.stream)
        self._metrics.add("unverified_dropped")
        if not stream.queue and self._unverified.get(stream.key) is stream:
            del self._unverified[stream.key]

    def _unpend(self, key: StreamKey) -> None:
        left = self._pending[key] - 1
        if left > 0:
            self._pending[key] = left
        else:
            del self._pending[key]

    # --- the worker side ------------------------------------------------------------

    def post_key_reply(self, sender_id: bytes, keyexpr: str, envelope: bytes) -> None:
        """A candidate reply to a key query, for the worker to open."""
        self._control.append(_KeyReply(sender_id, keyexpr, envelope))

    def post_sender_result(self, sender_id: bytes, known: bool) -> None:
        """The answer of a look-up asked with :class:`AskSender`."""
        self._control.append(_SenderResult(sender_id, known))

    def pending(self) -> bool:
        """Whether :meth:`step` has a control result or a queued sample (verified or not)."""
        return bool(self._control or self._ready or self._unverified_n)

    def idle(self) -> bool:
        """Whether the worker has no sample at all: none queued, in hand or held."""
        return not self._pending and not self._in_hand and not len(self._holds) \
            and not self._control

    def next_deadline(self) -> float | None:
        """When :meth:`step` next has timed work: holds expiring or re-queried, or a
        token for the unverified queue."""
        deadline = self._holds.next_deadline()
        if self._unverified_n and not self._ready and not self._control:
            at = self._budget.ready_at(self._now)
            deadline = at if deadline is None else min(deadline, at)
        return deadline

    def step(self, now: float) -> list[Action] | None:
        """The worker's next piece of work: control results, then verified streams
        round-robin, then (within the budget) the unverified queue.

        Returns:
            The actions it led to (possibly none), or ``None`` when there was
            nothing to do now. Call :meth:`done` once the actions ran.
        """
        work = self.take(now)
        if isinstance(work, Pending):
            return self.finish(work, self.check_ahead(work), now)
        return work

    def take(self, now: float) -> list[Action] | Pending | None:
        """:meth:`step` in two halves, for a caller that checks signatures outside
        its lock: what :meth:`step` returns, or a :class:`Pending` sample whose
        signature :meth:`check_ahead` may check (outside the lock, on any thread)
        before :meth:`finish` opens it. Its stream counts as in hand (no sample of
        it is opened inline) until :meth:`done`."""
        self._now = now
        out: list[Action] | None = None
        if self._control:
            item = self._control.popleft()
            out = (self._on_key_reply(item) if isinstance(item, _KeyReply)
                   else self._on_sender_result(item))
        else:
            sample = self._take(now)
            if sample is not None:
                route = self._routes.get(sample.sub)
                self._in_hand.add(sample.stream)
                if route is not None and len(sample.data) > _SUITE_AT \
                        and sample.data[_SUITE_AT] not in _STREAM_SUITES:
                    return Pending(sample)
                out = [] if route is None else self._process(
                    route, sample.keyexpr, sample.data, sample.since, source=sample.source)
        due = self._housekeeping()
        if due:
            out = [*(out or []), *due]
        return out

    def check_ahead(self, pending: Pending) -> SignatureCheck | None:
        """The pending sample's signature, checked (thread-safe; changes nothing):
        :meth:`~skyseal.crypto.Receiver.check_ahead`."""
        return self._receiver.check_ahead(pending.sample.data)

    def finish(self, pending: Pending, signature: SignatureCheck | None,
               now: float) -> list[Action]:
        """Open a sample :meth:`take` handed out, with what :meth:`check_ahead` found
        (``None``: the receiver checks the signature itself). Every step of the
        receive procedure runs again, in order, on the state of now. Call
        :meth:`done` once the actions ran, as after :meth:`step`."""
        self._now = now
        sample = pending.sample
        route = self._routes.get(sample.sub)  # the subscription may have gone meanwhile
        out: list[Action] = [] if route is None else self._process(
            route, sample.keyexpr, sample.data, sample.since, source=sample.source,
            signature=signature)
        due = self._housekeeping()
        if due:
            out += due
        return out

    def done(self) -> None:
        """The actions of the last :meth:`step` ran: its streams may go inline again."""
        self._in_hand.clear()

    def _take(self, now: float) -> _Sample | None:
        """The next sample: verified streams round-robin, else one unverified if budget."""
        while self._ready:
            stream = self._ready.popleft()
            if not stream.queue:
                stream.ready = False
                continue
            sample = stream.queue.popleft()
            if stream.queue:
                self._ready.append(stream)  # its turn again after the others'
            else:
                stream.ready = False
            self._unpend(sample.stream)
            return sample
        if self._unverified_n and self._budget.take(now):
            # the unverified stream next in turn
            key, stream = next((k, s) for k, s in self._unverified.items() if s.queue)
            sample = stream.queue.popleft()
            self._unverified_n -= 1
            if stream.queue:
                self._unverified.move_to_end(key)  # its turn again after the others'
            else:
                del self._unverified[key]
            self._unpend(sample.stream)
            return sample
        return None

    def _housekeeping(self) -> list[Action]:
        deadline = self._holds.next_deadline()
        if deadline is None or self._now < deadline:
            return []
        out: list[Action] = [Reject(h.sub if h.sub in self._routes else None, h.keyexpr,
                                    h.reason, sender_id_of(h.data))
                             for h in self._holds.expired()]
        out += [AskKey(sid, keyexpr) for sid, keyexpr in self._holds.requery()]
        return out

    # --- verified streams -----------------------------------------------------------

    def _promote(self, key: StreamKey) -> None:
        """Stream ``key`` verified: serve it first from now on (and what it has waiting)."""
        if key in self._streams:
            self._streams.move_to_end(key)
            return
        stream = self._streams[key] = _Stream(key)
        waiting = self._unverified.pop(key, None)
        if waiting is not None and waiting.queue:  # its older samples: to its own queue
            self._unverified_n -= len(waiting.queue)
            stream.queue.extend(waiting.queue)
            stream.ready = True
            self._ready.append(stream)
        if len(self._streams) > _MAX_STREAMS:
            # forget the least recently verified idle streams (a few looked at, O(1));
            # forgotten, a stream is unverified again until its next sample opens
            for old_key in list(itertools.islice(self._streams, 8)):
                old = self._streams[old_key]
                if not old.queue and not old.ready and old_key not in self._in_hand:
                    del self._streams[old_key]
                    if len(self._streams) <= _MAX_STREAMS:
                        break

    # --- opening --------------------------------------------------------------------

    def _count_unwraps(self) -> None:
        now = self._receiver.unwraps
        if now != self._unwraps_seen:
            self._metrics.add("unwraps", now - self._unwraps_seen)
            self._unwraps_seen = now

    def _open(self, route: Route, keyexpr: str, data: bytes,
              signature: SignatureCheck | None = None) -> Opened | Reason:
        receiver = self._receiver
        try:
            return receiver.open(data, keyexpr=keyexpr, content_type=route.content_type,
                                 suites=route.suites, max_payload=route.max_payload,
                                 signature=signature)
        except Rejected as exc:
            return exc.reason
        finally:
            if receiver.unwraps != self._unwraps_seen:
                self._count_unwraps()

    def _process(self, route: Route, keyexpr: str, data: bytes, since: float, *,
                 releasing: bool = False, source: float = math.nan,
                 matching: tuple[int, ...] | None = None,
                 ident: bytes | None = None,
                 signature: SignatureCheck | None = None) -> list[Action]:
        """Open one sample for ``route`` (fan-out first) and say what follows.

        ``matching`` (the live subscriptions matching ``keyexpr``) and ``ident``
        (``_identity(data)``) when the caller has them already; ``signature`` when
        :meth:`check_ahead` checked it."""
        if matching is None:
            matching = self.matching(keyexpr)
        if data[_KIND_AT:_KIND_AT + 1] == _KEY_KIND and self._known_key(data):
            return []  # queued before its key was cached by an earlier copy
        digest = None
        if len(matching) > 1:
            digest = hashlib.sha256(data).digest()
            known, copy = self._fanout.claim(digest, route.id)
            if known:
                if copy is None:
                    return [Reject(route.id, keyexpr, Reason.REPLAYED, sender_id_of(data))]
                return self._copy(route, copy, since, source)
        result = self._open(route, keyexpr, data, signature)
        if isinstance(result, Reason):
            if result is Reason.UNKNOWN_KEY and data[_SUITE_AT] not in _STREAM_SUITES:
                self._promote(_stream_of(data))  # its signature verified: a genuine stream
            return self._rejected(route, keyexpr, data, since, result)
        sender_id = result.sender.sender_id
        self._promote((sender_id, result.epoch))
        if digest is not None:
            self._fanout.add(digest, result, set(self.matching(keyexpr)) - {route.id})
        elif not result.suite.stream:  # one subscription: remember it (a copy: one lookup)
            recent = self._recent
            recent[_identity(data) if ident is None else ident] = (
                keyexpr, self._now + self._recent_ttl)
            if len(recent) > _RECENT:
                recent.popitem(last=False)
        out: list[Action] = []
        # older samples first, when this one may have brought their key: any envelope of a
        # signed suite (a key block), a stream suite's KEY only (its DATA never carries a
        # key, and reopening what waits, forged or not, for each of them would make a
        # flood of held forgeries cost every genuine sample)
        if not releasing and not self._holds.empty \
                and (result.is_key or not result.suite.stream) \
                and self._holds.waiting_for_key(sender_id, keyexpr):
            out += self._release_key(sender_id, keyexpr)
        if not result.is_key:
            if route.max_rate is not None:
                # authenticated first, then the stream's budget (_rate_take)
                stream = self._streams.get((sender_id, result.epoch))
                if stream is not None and not self._rate_take(route, stream, self._now):
                    return out
            out.append(Deliver(route.id, result, since, self._now, source))
        return out

    def _copy(self, route: Route, opened: Opened, since: float,
              source: float) -> list[Action]:
        """An envelope opened for another subscription, under this one's rules."""
        sid = opened.sender.sender_id
        if route.content_type is not None and opened.content_type != route.content_type:
            return [Reject(route.id, opened.keyexpr, Reason.WRONG_CONTENT_TYPE, sid)]
        if opened.suite not in route.suites:
            return [Reject(route.id, opened.keyexpr, Reason.UNSUPPORTED_SUITE, sid)]
        current = self._trust.peer(sid)
        if current is None or current.revoked:
            return [Reject(route.id, opened.keyexpr,
                           Reason.UNKNOWN_SENDER if current is None else Reason.REVOKED, sid)]
        return [] if opened.is_key else [Deliver(route.id, opened, since, self._now, source)]

    def _rejected(self, route: Route, keyexpr: str, data: bytes, since: float,
                  reason: Reason) -> list[Action]:
        """Hold what may be opened later, reject the rest."""
        sender_id = sender_id_of(data)
        epoch = int.from_bytes(data[24:32], "big") if sender_id is not None else 0
        if sender_id is not None and reason is Reason.UNKNOWN_KEY:
            held, ask = self._holds.hold_for_key(sender_id, Held(route.id, keyexpr, data,
                                                                 since, reason, epoch))
            if held:
                self._metrics.add("held")
                self.wakeups += 1  # a new deadline for the worker
                return [AskKey(sender_id, keyexpr)] if ask else []
        elif sender_id is not None and reason is Reason.UNKNOWN_SENDER and self._look_up:
            held, ask = self._holds.hold_for_sender(sender_id, Held(route.id, keyexpr, data,
                                                                    since, reason, epoch))
            if held:
                self._metrics.add("held")
                self.wakeups += 1  # a new deadline for the worker
                return [AskSender(sender_id)] if ask else []
        return [Reject(route.id, keyexpr, reason, sender_id)]

    def _reopen(self, held: Iterable[Held]) -> list[Action]:
        out: list[Action] = []
        for h in held:
            # delivered by this step, outside the lock: no newer sample of the stream may
            # take the inline path before they are (done() lets it)
            self._in_hand.add((sender_id_of(h.data) or b"", h.epoch))
            route = self._routes.get(h.sub)
            if route is not None:
                out += self._process(route, h.keyexpr, h.data, h.since, releasing=True)
        return out

    def _release_key(self, sender_id: bytes, keyexpr: str) -> list[Action]:
        return self._reopen(self._holds.take_key(sender_id, keyexpr))

    def _on_key_reply(self, reply: _KeyReply) -> list[Action]:
        if len(reply.envelope) <= _KIND_AT or reply.envelope[_KIND_AT] != KIND_KEY:
            # only a KEY envelope answers a key query: an authentic DATA envelope opened
            # here would spend its sequence number, and its real copy would be REPLAYED
            return [Reject(None, reply.keyexpr, Reason.MALFORMED)]
        try:
            opened = self._receiver.open(reply.envelope, keyexpr=reply.keyexpr)
        except Rejected as exc:
            return [Reject(None, reply.keyexpr, exc.reason)]  # e.g. a rogue responder's junk
        finally:
            self._count_unwraps()
        self._promote((opened.sender.sender_id, opened.epoch))
        return self._release_key(reply.sender_id, reply.keyexpr)

    def _on_sender_result(self, result: _SenderResult) -> list[Action]:
        held = self._holds.take_sender(result.sender_id, known=result.known)
        if result.known:
            return self._reopen(held)
        return [Reject(h.sub if h.sub in self._routes else None, h.keyexpr, h.reason,
                       sender_id_of(h.data)) for h in held]
