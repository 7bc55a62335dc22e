"""Secure publish/subscribe over a :class:`~skyseal.transport.Session`: envelopes on the wire.

A :class:`SecureNode` is one fleet member on one Zenoh session. Its
:class:`~skyseal.transport.SecurePublisher` objects (:mod:`._publisher`) seal
every payload into an envelope v1. Its :class:`SecureSubscriber` objects hand
what Zenoh delivers to the node's receive core (:mod:`._core`, no threads and
no I/O), which opens it with the node's one :class:`~skyseal.crypto.Receiver`;
this module owns the threads, the lock and Zenoh, and carries out what the
core decides (deliver a :class:`Message`, reject, ask for a key or a sender).

Threads (all the node's own, named ``skyseal-*-<node name>``):

* Zenoh's callback threads feed each sample to the core under the node's lock
  and return; an inline subscription's sample may be opened right there.
  They never block on the network and never call Zenoh.
* the **worker** takes the core's next work (open, hold, release) and runs
  handlers. It never waits on the network.
* the **recovery** thread sends key queries and calls ``on_unknown_sender``,
  one at a time, and posts the results back to the core.
* the **ticker** publishes alerts (rate-limited) and periodic metrics, and
  re-resolves every publisher's recipients when the trust or policy store
  changed (a revoked recipient's stream key is rotated even if nothing is put).

Trust: unless told ``NodeOptions(static_trust=True)``, a node follows its key
service through a :class:`~skyseal.transport.TrustSync` (its own, or the
caller's via ``trust_sync=``) and refuses to start when none answers
(:class:`~skyseal.transport.NoTrustSourceError`).

The key expressions, formats and rates are in docs/transport.md.
"""

from __future__ import annotations

import functools
import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sized
from dataclasses import dataclass, field, fields
from types import TracebackType
from typing import Any, Final

from skyseal.crypto import (
    Authorizer,
    Clock,
    EncryptionKey,
    EnvelopeValueError,
    Opened,
    Reason,
    Receiver,
    Suite,
    TrustStore,
    envelope_overhead,
    follows_changes,
    suite_by_name,
)
from skyseal.keyring import (
    FleetTrust,
    KeyringValueError,
    NodeIdentity,
    PolicyAuthorizer,
    PolicyStore,
    matches,
    validate_key,
    validate_keyexpr,
)
from skyseal.transport._core import (
    Action,
    AskKey,
    AskSender,
    Deliver,
    Pending,
    ReceiveCore,
    Reject,
    Route,
    sender_id_of,
)
from skyseal.transport._kem import KemKeys
from skyseal.transport._ksproto import iter_replies
from skyseal.transport._metrics import AlertBuffer, Metrics
from skyseal.transport._publisher import (
    Directory,
    JsonOut,
    SecurePublisher,
    alerts_keyexpr,
    check_ctype,
    key_keyexpr,
    metrics_keyexpr,
)
from skyseal.transport._session import Session
from skyseal.transport._trustsync import TrustSync
from skyseal.transport.errors import (
    ClosedError,
    NoTrustSourceError,
    TransportConfigError,
    TransportError,
)

__all__ = [
    "Handler",
    "Message",
    "NodeOptions",
    "SecureNode",
    "SecureSubscriber",
    "SteadyClock",
    "UnknownSenderHook",
]

_log = logging.getLogger("skyseal.transport")

_MAX_KEY_REPLIES: Final = 16        # replies to one key query that are opened
_RECOVERY_BACKLOG: Final = 64       # pending key queries and look-ups
_TICK_S: Final = 0.1
_JOIN_S: Final = 2.0

UnknownSenderHook = Callable[[bytes], bool]
"""``on_unknown_sender(sender_id) -> bool``: make the trust store know ``sender_id``
(e.g. fetch its certificate); ``True`` if it now does."""

RejectionHook = Callable[[Reason, str, bytes | None], None]
"""``callback(reason, keyexpr, sender_id)`` of :meth:`SecureNode.watch_rejections`."""

Handler = Callable[["Message"], None]
"""A subscription callback; runs on the node's worker thread, or for an ``inline``
subscription on Zenoh's callback thread; never on two threads at once."""


DEFAULT_MAX_PAYLOAD: Final = 16 * 1024 * 1024
"""The default payload cap of a node (the receiver's own default)."""
MAX_PAYLOAD_LIMIT: Final = 2**30
"""The largest payload cap skyseal.crypto accepts."""


class SteadyClock:
    """µs since the Unix epoch that never steps: the wall clock read once, at
    construction, then advanced by ``CLOCK_MONOTONIC``.

    A :class:`SecureNode`'s default clock (docs/envelope-v1.md §6, "Clock steps"):
    freshness windows and the timestamps the node seals follow it, so a step of
    the host's wall clock after the start (an operator's ``date``, NTP stepping,
    a spoofed GNSS time) moves neither; an envelope refused ``stale`` during a
    step cannot become fresh when the clock steps back. NTP's slewing still
    reaches it (the kernel slews ``CLOCK_MONOTONIC`` too). Start nodes after the
    host's time is synchronised (systemd: ``After=time-sync.target``);
    :meth:`step_us` tells how far the wall clock has stepped away since.
    """

    __slots__ = ("_base_us", "_mono0_ns")

    def __init__(self) -> None:
        self._mono0_ns = time.monotonic_ns()
        self._base_us = time.time_ns() // 1000

    def __call__(self) -> int:
        return self._base_us + (time.monotonic_ns() - self._mono0_ns) // 1000

    def step_us(self) -> int:
        """The wall clock minus this clock, µs: how far the host's clock stepped."""
        return time.time_ns() // 1000 - self()


def _is_payload_cap(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) \
        and 0 <= value <= MAX_PAYLOAD_LIMIT


@dataclass(frozen=True, slots=True)
class Stamps:
    """Where one delivered message was when (wall seconds, the receiving host's clock).

    Attributes:
        source: the Zenoh timestamp the router gave the sample on its way in
            (NaN when none came: a peer link with no router, or a held sample).
        received: when Zenoh handed the sample to the node's callback.
        taken: when its opening began (after any wait in its stream's queue).
        handed: when it was opened (verified, decrypted) and handed to the handler.
        received_ns: ``received`` as ``CLOCK_MONOTONIC`` ns (:func:`time.monotonic_ns`),
            comparable with any process's monotonic stamps on the same host (0 when
            not recorded).
        taken_ns: ``taken`` likewise.
        handed_ns: ``handed`` likewise.
    """

    source: float
    received: float
    taken: float
    handed: float
    received_ns: int = 0
    taken_ns: int = 0
    handed_ns: int = 0


@dataclass(frozen=True, slots=True)
class _Who:
    """A message's sender when the message is built by hand (what :class:`Peer` says)."""

    name: str
    role: str
    sender_id: bytes


@dataclass(frozen=True, slots=True)
class _SuiteName:
    name: str


@dataclass(frozen=True, slots=True)
class _Given:
    """The fields of a message built by hand, shaped as the :class:`Opened` it wraps."""

    payload: bytes = field(repr=False)
    keyexpr: str
    sender: _Who
    seq: int
    epoch: int
    timestamp_us: int
    content_type: str
    suite: _SuiteName


class Message:
    """A verified, fresh, authorized and decrypted sample (immutable).

    Delivery builds nothing: a message wraps the receiver's
    :class:`~skyseal.crypto.Opened` as it is, and each attribute reads it.
    ``Message(payload=..., keyexpr=..., ...)`` (keyword-only, every attribute
    but ``stamps`` required) builds one by hand, for tests and benches.

    Attributes:
        payload: the plaintext (never in ``repr``).
        keyexpr: the key expression it was published on.
        sender: the sender's node name (from its certificate).
        role: the sender's role.
        sender_id: the sender's 16-byte id.
        seq: sequence number in the sender's stream epoch.
        epoch: the sender's stream epoch.
        timestamp_us: the sender's timestamp, µs since the Unix epoch.
        content_type: the content type bound into the envelope.
        suite: the suite name (``ed25519``, ``ed25519-signed``, ...).
        stamps: where it was when, with ``NodeOptions(stage_stamps=True)``; else ``None``.
    """

    __slots__ = ("_o", "_stamps")
    _o: Opened | _Given
    # Stamps, None, or what they are built from on first read: (source, received and
    # taken in monotonic seconds, handed in monotonic ns, the wall offset), so delivery
    # does not build them
    _stamps: Stamps | tuple[float, float, float, int, float] | None

    def __init__(self, *, payload: bytes, keyexpr: str, sender: str, role: str,
                 sender_id: bytes, seq: int, epoch: int, timestamp_us: int,
                 content_type: str, suite: str, stamps: Stamps | None = None) -> None:
        _setattr(self, "_o", _Given(payload, keyexpr, _Who(sender, role, sender_id), seq,
                                    epoch, timestamp_us, content_type, _SuiteName(suite)))
        _setattr(self, "_stamps", stamps)

    @classmethod
    def _from(cls, opened: Opened,
              stamps: Stamps | tuple[float, float, float, int, float] | None = None
              ) -> Message:
        m = object.__new__(cls)
        _setattr(m, "_o", opened)
        _setattr(m, "_stamps", stamps)
        return m

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError(f"Message is immutable: cannot set {name!r}")

    def __reduce__(self) -> tuple[Any, ...]:
        # pickle and copy rebuild it by hand (its __setattr__ refuses the default way)
        return (_rebuilt, (self.payload, self.keyexpr, self.sender, self.role, self.sender_id,
                           self.seq, self.epoch, self.timestamp_us, self.content_type,
                           self.suite, self.stamps))

    def __delattr__(self, name: str) -> None:
        raise AttributeError(f"Message is immutable: cannot delete {name!r}")

    @property
    def payload(self) -> bytes:
        """The plaintext."""
        return self._o.payload

    @property
    def keyexpr(self) -> str:
        """The key expression it was published on."""
        return self._o.keyexpr

    @property
    def sender(self) -> str:
        """The sender's node name."""
        return self._o.sender.name

    @property
    def role(self) -> str:
        """The sender's role."""
        return self._o.sender.role

    @property
    def sender_id(self) -> bytes:
        """The sender's 16-byte id."""
        return self._o.sender.sender_id

    @property
    def seq(self) -> int:
        """Sequence number in the sender's stream epoch."""
        return self._o.seq

    @property
    def epoch(self) -> int:
        """The sender's stream epoch."""
        return self._o.epoch

    @property
    def timestamp_us(self) -> int:
        """The sender's timestamp, µs since the Unix epoch."""
        return self._o.timestamp_us

    @property
    def content_type(self) -> str:
        """The content type bound into the envelope."""
        return self._o.content_type

    @property
    def suite(self) -> str:
        """The suite name."""
        return self._o.suite.name

    @property
    def stamps(self) -> Stamps | None:
        """Where it was when (``NodeOptions(stage_stamps=True)``), else ``None``."""
        raw = self._stamps
        if not isinstance(raw, tuple):
            return raw
        source, received, taken, handed, off = raw
        built = Stamps(source, received + off, taken + off, handed / 1e9 + off,
                       round(received * 1e9), round(taken * 1e9), handed)
        _setattr(self, "_stamps", built)  # the same answer from any thread: no lock
        return built

    def _key(self) -> tuple[object, ...]:
        return (self.payload, self.keyexpr, self.sender, self.role, self.sender_id, self.seq,
                self.epoch, self.timestamp_us, self.content_type, self.suite, self.stamps)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Message):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    def __repr__(self) -> str:
        return (f"Message(keyexpr={self.keyexpr!r}, sender={self.sender!r}, role={self.role!r}, "
                f"sender_id={self.sender_id!r}, seq={self.seq!r}, epoch={self.epoch!r}, "
                f"timestamp_us={self.timestamp_us!r}, content_type={self.content_type!r}, "
                f"suite={self.suite!r}, stamps={self.stamps!r})")


_setattr: Final = object.__setattr__  # past Message's own __setattr__, which refuses


def _rebuilt(*fields: Any) -> Message:
    """A pickled :class:`Message` again (its fields in ``__reduce__``'s order)."""
    names = ("payload", "keyexpr", "sender", "role", "sender_id", "seq", "epoch",
             "timestamp_us", "content_type", "suite", "stamps")
    return Message(**dict(zip(names, fields, strict=True)))


@dataclass(frozen=True, slots=True, kw_only=True)
class NodeOptions:
    """Tunables of a :class:`SecureNode`; the defaults suit a radio link.

    Attributes:
        max_age_seconds: oldest envelope timestamp accepted (receiver ``max_age``).
        max_skew_seconds: furthest future timestamp accepted.
        hold_seconds: how long a sample may wait for its key or sender certificate.
        key_query_timeout: seconds a key-recovery query waits for replies.
        key_query_interval: least seconds between key queries per (sender, keyexpr).
        queue_size: default per-subscription queue (and channel) length.
        alerts: publish alerts on ``@skyseal/alerts/<name>``.
        alert_rate: alerts per second at most (counts aggregate meanwhile).
        metrics_period: seconds between metrics on ``@skyseal/metrics/<name>``; 0 disables.
        static_trust: follow no key service: the trust store, policy and CRL change only
            when the caller changes them, so a revocation published by the key service
            never reaches this node. The explicit opt-out for in-process fleets, tests
            and benches; without it the node needs a trust source (docs/transport.md §1).
        trust_wait_seconds: how long the node waits at start for its key service to
            answer (a policy or CRL) before it refuses to start.
        key_cache_size: unwrapped content keys the receiver keeps, all senders
            together (fair between senders, docs/envelope-v1.md §5); size it for the
            streams the node receives.
        max_payload: the largest payload any subscription accepts (bytes, at most
            2**30); ``subscriber(max_payload=)`` narrows it per route. A sample
            longer than the cap plus the envelope's header allowance is rejected
            ``too_large`` before Zenoh's buffer is even copied.
        unverified_rate: samples of streams that have not verified yet (unknown
            or failing senders, a new publisher's first samples) opened per
            second at most, all together; they wait while any verified stream
            has work (docs/transport.md §4).
        unverified_queue: the shared queue of those samples; when full, the
            oldest is dropped (``unverified_dropped``).
        inline_rate: signature checks per second of one verified stream that an
            ``inline`` subscription makes on Zenoh's callback thread; beyond it
            the stream's samples are queued for the worker (docs/transport.md
            §4): the thread every sample arrives on only filters and queues
            while a stream floods (an insider's genuine envelopes, replays
            under a genuine stream's id). A stream-authenticated DATA envelope
            (no signature, one AES-GCM pass) counts as its size / 64 KiB of one:
            a setpoint as 1/400.
        realtime_keyexprs: publishers on a key these expressions match send at
            Zenoh's ``real_time`` priority unless told otherwise (setpoints and
            commands); every other publisher at ``data``.
        stage_stamps: give each delivered :class:`Message` its :class:`Stamps`
            (router, callback, queue, opened): for latency accounting (``skyseal
            gateway --trace``, ``skyseal bench flood``); costs a Zenoh timestamp
            lookup per sample.
        start_guard: refuse (``stale``) every envelope stamped up to
            ``max_skew_seconds`` after the node started (docs/envelope-v1.md §6,
            the restart rule): a sender whose clock runs ahead within the skew may
            have sealed it before a restart emptied the replay windows. It costs
            the first ``max_skew_seconds`` of every sender's stream after a start.
            ``False`` only where no sender's clock can run ahead (in-process
            fleets, tests).
        kem_rotate_seconds: make a new epoch KEM key this often and publish it
            signed on ``@skyseal/kem/<name>`` (docs/envelope-v1.md §5.1); senders
            that know it wrap for it instead of the certificate's key. 0: off
            (every sender wraps for the certificate's key, as without rotation).
        kem_grace_seconds: destroy an epoch key this long after it stopped being
            current (senders stop wrapping for it half as long after that); it
            covers late and held envelopes, key queries and senders that
            missed the successor's document.
    """

    max_age_seconds: float = 2.0
    max_skew_seconds: float = 0.5
    hold_seconds: float = 1.0
    key_query_timeout: float = 0.5
    key_query_interval: float = 0.25
    queue_size: int = 256
    alerts: bool = True
    alert_rate: float = 5.0
    metrics_period: float = 5.0
    static_trust: bool = False
    trust_wait_seconds: float = 5.0
    key_cache_size: int = 1024
    max_payload: int = DEFAULT_MAX_PAYLOAD
    unverified_rate: float = 200.0
    unverified_queue: int = 64
    inline_rate: float = 200.0
    realtime_keyexprs: tuple[str, ...] = ("fleet/*/cmd/**",)
    stage_stamps: bool = False
    start_guard: bool = True
    kem_rotate_seconds: float = 0.0
    kem_grace_seconds: float = 60.0

    def __post_init__(self) -> None:
        exprs = self.realtime_keyexprs
        if isinstance(exprs, str) or not isinstance(exprs, tuple | list):
            raise TransportConfigError("node option realtime_keyexprs must be a list of "
                                       "key expressions")
        for expr in exprs:
            try:
                validate_keyexpr(expr)
            except KeyringValueError as exc:
                raise TransportConfigError(f"node option realtime_keyexprs: {exc}") from None
        object.__setattr__(self, "realtime_keyexprs", tuple(exprs))  # a TOML list is fine
        for name in ("max_age_seconds", "max_skew_seconds", "hold_seconds",
                     "key_query_timeout", "key_query_interval", "alert_rate",
                     "trust_wait_seconds", "unverified_rate", "inline_rate"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or value <= 0:
                raise TransportConfigError(f"node option {name} must be a positive number")
        if isinstance(self.queue_size, bool) or not isinstance(self.queue_size, int) \
                or self.queue_size < 1:
            raise TransportConfigError("node option queue_size must be a positive integer")
        for name in ("key_cache_size", "unverified_queue"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise TransportConfigError(f"node option {name} must be a positive integer")
        if not _is_payload_cap(self.max_payload):
            raise TransportConfigError(
                f"node option max_payload must be an integer in 0..{MAX_PAYLOAD_LIMIT}")
        if isinstance(self.metrics_period, bool) or not isinstance(self.metrics_period,
                                                                  int | float) \
                or self.metrics_period < 0:
            raise TransportConfigError("node option metrics_period must be >= 0 (0 disables)")
        if not isinstance(self.alerts, bool):
            raise TransportConfigError("node option alerts must be true or false")
        for name, off in (("kem_rotate_seconds", True), ("kem_grace_seconds", False)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) \
                    or not (value >= 0 if off else value > 0) or value == float("inf"):
                raise TransportConfigError(f"node option {name} must be a finite number "
                                           + (">= 0 (0 disables)" if off else "> 0"))
        for name in ("static_trust", "stage_stamps", "start_guard"):
            if not isinstance(getattr(self, name), bool):
                raise TransportConfigError(f"node option {name} must be true or false")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> NodeOptions:
        """Build from a mapping (e.g. a ``[node]`` TOML table).

        Raises:
            TransportConfigError: an unknown key or a bad value.
        """
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise TransportConfigError(f"node: unknown key {sorted(unknown)[0]!r}")
        return cls(**dict(data))


# --- the node's work items --------------------------------------------------------


@dataclass(slots=True)
class _Sub:
    """Node-side state of one subscription (the core has its :class:`Route`)."""

    route: Route
    handler: Handler | None
    channel: queue.Queue[Any] | None
    overflow: int = 0  # messages dropped because the channel was full
    overflow_reported: int = 0
    closed: bool = False
    handle: Any = None  # the session's subscription handle (has close())
    # held while this subscription's handler runs: with ``inline`` the worker and
    # the Zenoh thread could otherwise both be in it (different streams)
    delivering: threading.Lock = field(default_factory=threading.Lock)

    @property
    def id(self) -> int:
        return self.route.id

    @property
    def keyexpr(self) -> str:
        return self.route.keyexpr


@dataclass(frozen=True, slots=True)
class _KeyTask:
    sender_id: bytes
    keyexpr: str


@dataclass(frozen=True, slots=True)
class _SenderTask:
    sender_id: bytes


_CLOSED: Final = object()  # wakes channel readers when a subscription closes


# --- subscriber -------------------------------------------------------------------


class SecureSubscriber:
    """Verified messages on a key expression; created by :meth:`SecureNode.subscriber`.

    With a handler, messages go to it (on the node's worker thread, or Zenoh's
    for an ``inline`` subscription). Without one, read them with :meth:`recv`,
    :meth:`try_recv` or by iterating. A context manager.
    """

    __slots__ = ("_node", "_st")

    def __init__(self, node: SecureNode, st: _Sub) -> None:
        # Private: use SecureNode.subscriber().
        self._node = node
        self._st = st

    @property
    def keyexpr(self) -> str:
        """The subscribed key expression (may contain wildcards)."""
        return self._st.keyexpr

    @property
    def content_type(self) -> str | None:
        """The content type required, or ``None`` for any."""
        return self._st.route.content_type

    @property
    def suites(self) -> tuple[str, ...]:
        """The suites accepted on this subscription."""
        return tuple(s.name for s in self._st.route.suites)

    @property
    def max_payload(self) -> int:
        """This route's payload cap in bytes."""
        cap = self._st.route.max_payload
        assert cap is not None
        return cap

    @property
    def overflow(self) -> int:
        """Samples dropped because this subscription's queue or channel was full."""
        return self._st.route.overflow + self._st.overflow

    @property
    def closed(self) -> bool:
        """Whether the subscription is closed."""
        return self._st.closed

    def _channel(self) -> queue.Queue[Any]:
        if self._st.channel is None:
            raise TransportConfigError("this subscription has a handler; recv() is not available")
        return self._st.channel

    def recv(self, timeout: float | None = None) -> Message:
        """The next message; waits up to ``timeout`` seconds (``None``: forever).

        Raises:
            TimeoutError: nothing arrived in time.
            ClosedError: the subscription is closed (and drained).
            TransportConfigError: the subscription has a handler.
        """
        channel = self._channel()
        try:
            item = channel.get(timeout=timeout)
        except queue.Empty:
            raise TimeoutError(f"no message on {self._st.keyexpr!r} within {timeout} s") from None
        if item is _CLOSED:
            channel.put(_CLOSED)  # for any other reader
            raise ClosedError("subscription is closed")
        assert isinstance(item, Message)
        return item

    def try_recv(self) -> Message | None:
        """The next message if one is waiting, else ``None``.

        Raises:
            ClosedError: the subscription is closed (and drained).
        """
        channel = self._channel()
        try:
            item = channel.get_nowait()
        except queue.Empty:
            return None
        if item is _CLOSED:
            channel.put(_CLOSED)
            raise ClosedError("subscription is closed")
        assert isinstance(item, Message)
        return item

    def __iter__(self) -> Iterator[Message]:
        """Messages until the subscription is closed."""
        while True:
            try:
                yield self.recv()
            except ClosedError:
                return

    def close(self) -> None:
        """Undeclare the subscription (idempotent); blocked readers get ``ClosedError``."""
        self._node._close_sub(self._st)

    def __enter__(self) -> SecureSubscriber:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"SecureSubscriber({self._st.keyexpr!r})"


# --- node ---------------------------------------------------------------------------


class SecureNode:
    """One fleet member on one Zenoh session: secure publishers and subscribers.

    Args:
        session: the Zenoh session (not closed by the node; close it after the node).
        identity: this node's keys and name.
        trust: who the senders are (e.g. :class:`~skyseal.keyring.FleetTrust`).
        authorize: may a sender publish on a key expression (e.g.
            :class:`~skyseal.keyring.PolicyAuthorizer`).
        policies: the policy store; with a trust store that lists its peers,
            publishers resolve their recipients from it.
        clock: µs since the Unix epoch; default a :class:`SteadyClock` (the wall
            clock at the start, advanced by the monotonic clock: no steps).
        suites: suites the node's receiver accepts at all; default the three
            suites of the identity's family (encrypting per-message-signed,
            signed-only, stream-authenticated). Subscriptions accept only the
            per-message-signed encrypting one unless given ``suites=``.
        on_unknown_sender: called (on the node's recovery thread, one call at a
            time) with the sender id of an envelope from an unknown sender;
            returns ``True`` once the trust store knows it. Held samples are
            then opened again. Default with a trust source: its
            :meth:`TrustSync.fetch_sender`.
        trust_sync: a :class:`TrustSync` the caller owns (e.g. one that also
            records updates in a keystore) over this node's ``trust`` and
            ``policies``; started if it was not. Default: the node makes its
            own over ``session`` and closes it with itself.
        options: tunables (:class:`NodeOptions`).

    Trust source: the node follows revocations and policy updates from the
    key service unless ``options.static_trust`` is true. It waits up to
    ``options.trust_wait_seconds`` at start for the service's policy or CRL.

    Raises:
        NoTrustSourceError: no key service answered in time, or ``trust`` is not a
            :class:`~skyseal.keyring.FleetTrust` with a ``policies`` store to keep
            current, and ``static_trust`` is not set.
        TransportConfigError: inconsistent suites, options or trust source.
        TransportError: Zenoh refused to declare the alerts or metrics publisher.
    """

    def __init__(
        self,
        session: Session,
        identity: NodeIdentity,
        trust: TrustStore,
        authorize: Authorizer,
        *,
        policies: PolicyStore | None = None,
        clock: Clock | None = None,
        suites: Iterable[Suite | str] | None = None,
        on_unknown_sender: UnknownSenderHook | None = None,
        trust_sync: TrustSync | None = None,
        options: NodeOptions | None = None,
    ) -> None:
        self.session = session
        self.identity = identity
        self.options = opts = options or NodeOptions()
        self.clock: Clock = clock or SteadyClock()
        self.metrics = Metrics()
        self._trust = trust
        self._policies = policies
        self._authorize = authorize
        self._hook = on_unknown_sender
        self._on_reject: RejectionHook | None = None
        family = identity.family
        try:
            names = (family.value, f"{family.value}-signed", f"{family.value}-stream") \
                if suites is None else suites
            accepted = tuple(s if isinstance(s, Suite) else suite_by_name(s) for s in names)
            receiver = Receiver(
                trust=trust, authorize=authorize, clock=self.clock,
                started_at_us=None if opts.start_guard else self.clock(),
                decryption_key=identity.decryption_key, suites=accepted,
                max_age_seconds=opts.max_age_seconds, max_skew_seconds=opts.max_skew_seconds,
                key_cache_size=opts.key_cache_size, max_payload=opts.max_payload,
            )
        except EnvelopeValueError as exc:
            raise TransportConfigError(f"node {identity.name!r}: {exc}") from exc
        self.suites: tuple[Suite, ...] = tuple(dict.fromkeys(accepted))
        encrypting = tuple(s for s in self.suites if s.encrypted)
        # a route's default: the per-message-signed encrypting suites; signed-only and
        # stream-authenticated data only where a route names them (suites=[...])
        signed = tuple(s for s in encrypting if not s.stream)
        self._route_default = signed or encrypting or self.suites
        self._in_handler = threading.local()  # a thread running one of our handlers
        self._wall_offset = time.time() - time.monotonic()  # Stamps are wall seconds
        # the node's one lock: every call into the core, and the worker's wake-ups (never
        # taken twice by one thread: a plain lock, cheaper than Condition's default RLock)
        self._mutex = threading.Lock()
        self._cond = threading.Condition(self._mutex)
        self._stamped = opts.stage_stamps
        # what _trust_version reads, looked up once
        self._crls = trust.revocations if isinstance(trust, FleetTrust) else None
        self._sized: Sized | None = trust if isinstance(trust, Sized) else None
        # every store _trust_version reads bumps CHANGES when what it reads changes (a
        # KEM directory always does): a publisher reads it only after a bump
        self._counted = all(s is None or follows_changes(s)
                            for s in (policies, self._crls, self._sized))
        self._closed = False
        self._stopping = False
        self._subs: dict[int, _Sub] = {}
        self._next_sub = 1
        self._publishers: set[SecurePublisher] = set()
        self._pub_keys: set[str] = set()
        self._recovery: queue.Queue[_KeyTask | _SenderTask | None] = queue.Queue()
        self._alerts = AlertBuffer(rate=opts.alert_rate, burst=max(1, int(opts.alert_rate)))
        self._stop = threading.Event()
        self._alert_out: JsonOut | None = None
        self._metrics_out: JsonOut | None = None
        self._seen_version: tuple[int, ...] | None = None  # the ticker's, see _tick
        self._kem: KemKeys | None = None
        self._sync: TrustSync | None = None
        self._own_sync = False
        try:
            self._sync = self._trust_source(trust_sync)
            if self._hook is None and self._sync is not None:
                self._hook = self._sync.fetch_sender
            if opts.alerts:
                self._alert_out = JsonOut(self, alerts_keyexpr(identity.name))
            if opts.metrics_period > 0:
                self._metrics_out = JsonOut(self, metrics_keyexpr(identity.name))
        except BaseException:
            self._close_outputs()
            self._close_sync()
            raise
        self._core = ReceiveCore(receiver, trust, metrics=self.metrics,
                                 hold_seconds=opts.hold_seconds,
                                 key_query_interval=opts.key_query_interval,
                                 fanout_seconds=opts.max_age_seconds + opts.max_skew_seconds,
                                 look_up_senders=self._hook is not None, now=time.monotonic(),
                                 unverified_rate=opts.unverified_rate,
                                 unverified_queue=opts.unverified_queue,
                                 inline_rate=opts.inline_rate)
        if encrypting:
            try:
                self._kem = KemKeys(self, rotate_seconds=opts.kem_rotate_seconds,
                                    grace_seconds=opts.kem_grace_seconds)
                self._kem.tick()  # the first epoch key, published before anyone can need it
            except BaseException:
                if self._kem is not None:
                    self._kem.close()
                self._close_outputs()
                self._close_sync()
                raise
        name = identity.name
        self._threads = [
            threading.Thread(target=self._work, name=f"skyseal-rx-{name}", daemon=True),
            threading.Thread(target=self._recover, name=f"skyseal-recovery-{name}", daemon=True),
            threading.Thread(target=self._tick, name=f"skyseal-ticker-{name}", daemon=True),
        ]
        for t in self._threads:
            t.start()

    def _trust_source(self, given: TrustSync | None) -> TrustSync | None:
        """The TrustSync this node follows (started and synced), or ``None`` if static."""
        opts, name = self.options, self.identity.name
        if opts.static_trust:
            if given is not None:
                raise TransportConfigError(
                    f"node {name!r}: static_trust and trust_sync= exclude each other")
            _log.warning("node %r: static trust: revocations and policy updates from a key "
                         "service are not followed", name)
            return None
        hint = "or set NodeOptions(static_trust=True) to run without revocation updates"
        if isinstance(self._authorize, PolicyAuthorizer) \
                and self._authorize.policies is not self._policies:
            raise TransportConfigError(
                f"node {name!r}: authorize reads another policy store than policies=, so "
                "policy updates would never reach it: pass PolicyAuthorizer(policies)")
        if given is not None:
            if given.trust is not self._trust or given.policies is not self._policies:
                raise TransportConfigError(
                    f"node {name!r}: trust_sync= must keep this node's own trust and "
                    "policies stores")
            sync = given.start()
        else:
            if not isinstance(self._trust, FleetTrust) or self._policies is None:
                raise NoTrustSourceError(
                    f"node {name!r} has no trust source: give it a FleetTrust and "
                    f"policies= (it then follows the key service), {hint}")
            sync = TrustSync(self.session, self._trust, self._policies)
            self._own_sync = True
            self._sync = sync  # closed by _close_sync if anything below fails
            sync.start()
        if not sync.wait_synced(opts.trust_wait_seconds):
            raise NoTrustSourceError(
                f"node {name!r} has no trust source: no key service answered within "
                f"{opts.trust_wait_seconds:g} s (start one: skyseal keyservice), {hint}")
        return sync

    def _close_sync(self) -> None:
        if self._own_sync and self._sync is not None:
            self._sync.close()

    # --- properties ---------------------------------------------------------------

    @property
    def trust_sync(self) -> TrustSync | None:
        """The :class:`TrustSync` this node follows; ``None`` with ``static_trust``."""
        return self._sync

    @property
    def name(self) -> str:
        """This node's name."""
        return self.identity.name

    @property
    def sender_id(self) -> bytes:
        """This node's 16-byte sender id."""
        return self.identity.sender_id

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` ran."""
        return self._closed

    def _check_open(self) -> None:
        if self._closed:
            raise ClosedError(f"node {self.name!r} is closed")

    def __enter__(self) -> SecureNode:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"SecureNode({self.name!r}, subscriptions={len(self._subs)})"

    # --- publishing ---------------------------------------------------------------

    def publisher(
        self,
        keyexpr: str,
        *,
        content_type: str = "",
        suite: Suite | str | None = None,
        recipients: Iterable[EncryptionKey] | None = None,
        rotate_after_messages: int = 100_000,
        rotate_after_seconds: float = 600.0,
        key_repeat_seconds: float = 0.25,
        block: bool = False,
        priority: str | None = None,
        express: bool = True,
    ) -> SecurePublisher:
        """Declare the node's secure publisher on the exact key expression ``keyexpr``.

        One per key and node: the key's stream, its content key and its key
        queryable belong to this publisher until it is closed.

        Args:
            keyexpr: a key without wildcards.
            content_type: bound into every envelope, e.g. ``ros2:px4_msgs/msg/...``.
            suite: default the encrypting suite of the node's family.
            recipients: fixed recipients; default: resolved from the policy on
                every change (every trusted, valid, non-revoked peer the policy
                lets subscribe to ``keyexpr``; this node only if it is one).
                Must be empty or ``None`` for signed-only suites.
            rotate_after_messages: new content key after this many messages.
            rotate_after_seconds: new content key after this long.
            key_repeat_seconds: repeat the key block in data this often.
            block: under congestion, block instead of dropping.
            priority: Zenoh priority (``real_time``, ``interactive_high``,
                ``interactive_low``, ``data_high``, ``data``, ``data_low``,
                ``background``); default ``real_time`` on a key
                :attr:`NodeOptions.realtime_keyexprs` matches (setpoints and
                commands), else ``data``.
            express: send each sample at once instead of batching it.

        Raises:
            TransportConfigError: a wildcard or invalid key, a key this node already
                publishes on, bad suite, recipients or options, or no way to
                resolve recipients.
            ClosedError: the node or session is closed.
        """
        self._check_open()
        try:
            validate_key(keyexpr)
        except KeyringValueError as exc:
            raise TransportConfigError(f"publisher: {exc}") from exc
        content_type = check_ctype(content_type)
        family = self.identity.family
        chosen = self._suite(suite) if suite is not None else suite_by_name(family.value)
        if chosen.family is not self.identity.family:
            raise TransportConfigError(
                f"a {self.identity.family.value} node cannot publish suite {chosen.name}")
        fixed: tuple[EncryptionKey, ...] | None = None
        if recipients is not None:
            fixed = tuple(recipients)
            if not chosen.encrypted and fixed:
                raise TransportConfigError(f"suite {chosen.name} has no recipients")
            if chosen.encrypted and not fixed:
                raise TransportConfigError("recipients= must name at least one key")
        elif chosen.encrypted and (self._policies is None
                                   or not isinstance(self._trust, Directory)):
            raise TransportConfigError(
                "recipients are resolved from the policy: give the node policies= and a "
                "trust store that lists its peers, or pass recipients=")
        if isinstance(rotate_after_messages, bool) or not isinstance(rotate_after_messages, int) \
                or rotate_after_messages < 1:
            raise TransportConfigError("rotate_after_messages must be a positive integer")
        if not rotate_after_seconds > 0 or not key_repeat_seconds > 0:
            raise TransportConfigError("rotate_after_seconds and key_repeat_seconds must be > 0")
        if priority is None:
            priority = "real_time" if any(matches(e, keyexpr)
                                          for e in self.options.realtime_keyexprs) else "data"
        options = {"rotate_after_messages": rotate_after_messages,
                   "rotate_after_seconds": rotate_after_seconds,
                   "key_repeat_seconds": key_repeat_seconds}
        with self._cond:
            if keyexpr in self._pub_keys:
                raise TransportConfigError(
                    f"node {self.name!r} already publishes on {keyexpr!r} (one stream per key)")
            self._pub_keys.add(keyexpr)  # reserved while the publisher is declared
        try:
            pub = SecurePublisher(self, keyexpr, content_type=content_type, suite=chosen,
                                  recipients=fixed, sender_options=options, block=block,
                                  priority=priority, express=express)
        except BaseException:
            with self._cond:
                self._pub_keys.discard(keyexpr)
            raise
        with self._cond:
            closed = self._closed
            if not closed:
                self._publishers.add(pub)
        if closed:
            pub.close()
            raise ClosedError(f"node {self.name!r} is closed")
        return pub

    def _forget_publisher(self, pub: SecurePublisher) -> None:
        with self._cond:
            self._publishers.discard(pub)
            self._pub_keys.discard(pub.keyexpr)

    def _suite(self, value: Suite | str) -> Suite:
        try:
            return value if isinstance(value, Suite) else suite_by_name(value)
        except EnvelopeValueError as exc:
            raise TransportConfigError(str(exc)) from exc

    def _trust_version(self) -> tuple[int, ...]:
        """Cheap per-put check: policy serial, number of peers, CRL number, epoch
        documents learned (a recipient's new KEM key re-keys the stream); the stores
        it reads are looked up once, at the node's start."""
        policies, crls, sized, kem = self._policies, self._crls, self._sized, self._kem
        policy = None if policies is None else policies.current
        crl = None if crls is None else crls.current
        return (0 if policy is None else policy.serial, -1 if sized is None else len(sized),
                0 if crl is None else crl.number, 0 if kem is None else kem.directory.version)

    def _peer_count(self) -> int:
        sized = self._sized
        return -1 if sized is None else len(sized)

    def _unrevoked(self, keys: tuple[EncryptionKey, ...]) -> tuple[EncryptionKey, ...]:
        """Fixed recipients minus those of peers the trust store lists as revoked."""
        if not isinstance(self._trust, Directory):
            return keys
        revoked = {p.encryption_key.rcpt_id for p in self._trust.peers()
                   if p.revoked and p.encryption_key is not None}
        return tuple(k for k in keys if k.rcpt_id not in revoked) if revoked else keys

    def _is_revoked(self, sender_id: bytes) -> bool:
        """Whether the trust store knows ``sender_id`` and lists it as revoked."""
        peer = self._trust.peer(sender_id)
        return peer is not None and peer.revoked

    def _refuse_key(self, keyexpr: str) -> None:
        """Count and alert a key query refused because the asker is revoked."""
        self.metrics.add("key_refused")
        self.metrics.reject(Reason.REVOKED)
        _log.debug("node %r refused a key query on %r: the asker is revoked", self.name,
                   keyexpr)
        if self._alert_out is not None:
            self._alerts.add(Reason.REVOKED.value, keyexpr, fold=keyexpr)

    def _resolve_recipients(self, keyexpr: str, suite: Suite) -> tuple[EncryptionKey, ...]:
        """The recipients of ``keyexpr`` under the current policy (``Policy.recipients``)."""
        policy = self._policies.current if self._policies is not None else None
        if policy is None or not isinstance(self._trust, Directory):
            return ()
        now = self.clock()
        try:
            peers = policy.recipients(keyexpr, self._trust.peers(), now_us=now,
                                      family=suite.family)
        except KeyringValueError:
            return ()
        if self._kem is None:
            keys = (p.encryption_key for p in peers)
        else:  # each peer's newest verified epoch key, else its certificate's
            keys = (self._kem.directory.key_for(p, now) for p in peers)
        return tuple(k for k in keys if k is not None)

    # --- subscribing --------------------------------------------------------------

    def subscriber(
        self,
        keyexpr: str,
        handler: Handler | None = None,
        *,
        content_type: str | None = None,
        suites: Iterable[Suite | str] | None = None,
        queue_size: int | None = None,
        inline: bool = False,
        max_payload: int | None = None,
        max_rate: float | None = None,
        max_burst: int | None = None,
    ) -> SecureSubscriber:
        """Subscribe to ``keyexpr`` (wildcards allowed).

        Args:
            keyexpr: a key expression.
            handler: called with each :class:`Message` on the node's worker
                thread (keep it short), or on Zenoh's thread with ``inline``;
                ``None``: read with ``recv()``.
            content_type: required content type, or ``None`` for any.
            suites: suites accepted here (a subset of the node's); default the
                node's per-message-signed encrypting suites, so signed-only and
                stream-authenticated data are accepted only where a route asks
                for them (no downgrade).
            queue_size: bound of the sample queue and of the message channel;
                default :attr:`NodeOptions.queue_size`.
            inline: open each sample and run ``handler`` on the Zenoh callback
                thread that delivered it, with no hand-off to the worker: less
                latency and CPU per sample, for handlers that return at once
                and never block (a blocked handler holds up that Zenoh link).
                Samples that must wait (unknown key or sender), samples behind
                older ones of their stream that the worker has, and key
                expressions with overlapping subscriptions still go through the
                worker (docs/transport.md §2).
            max_payload: this route's payload cap in bytes; default
                :attr:`NodeOptions.max_payload` (a larger value does not widen it).
                Size it for the route's messages: a longer sample is rejected
                ``too_large`` on Zenoh's thread, before it is copied or hashed.
            max_rate: samples per second of one verified stream this route
                delivers at most (a token bucket of ``max_burst``, default a quarter
                second's worth); beyond it they are dropped once they verified
                (``rate_dropped``). Only accepted envelopes spend the budget, so
                replays and envelopes forged under the stream's id cannot use it up
                and starve the genuine stream; a fleet member flooding genuine
                envelopes costs their verification in its own stream's bounded
                queue (docs/transport.md §4). ``None``: no cap.
            max_burst: the bucket of ``max_rate``.

        Raises:
            TransportConfigError: invalid key expression, content type, suites or size.
            ClosedError: the node or session is closed.
        """
        self._check_open()
        try:
            validate_keyexpr(keyexpr)
        except KeyringValueError as exc:
            raise TransportConfigError(f"subscriber: {exc}") from exc
        if content_type is not None:
            content_type = check_ctype(content_type)
        if suites is None:
            accepted = self._route_default
        else:
            accepted = tuple(dict.fromkeys(self._suite(s) for s in suites))
            foreign = [s.name for s in accepted if s not in self.suites]
            if not accepted or foreign:
                raise TransportConfigError(
                    f"subscriber suites must be some of the node's: "
                    f"{', '.join(s.name for s in self.suites)}")
        size = self.options.queue_size if queue_size is None else queue_size
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise TransportConfigError("queue_size must be a positive integer")
        if max_payload is not None and not _is_payload_cap(max_payload):
            raise TransportConfigError(
                f"max_payload must be an integer in 0..{MAX_PAYLOAD_LIMIT}")
        cap = self.options.max_payload if max_payload is None \
            else min(max_payload, self.options.max_payload)
        if max_rate is not None and (isinstance(max_rate, bool)
                                     or not isinstance(max_rate, int | float)
                                     or not 0 < max_rate < float("inf")):
            raise TransportConfigError("max_rate must be a positive number of samples/s")
        if max_burst is not None and (max_rate is None or isinstance(max_burst, bool)
                                      or not isinstance(max_burst, int) or max_burst < 1):
            raise TransportConfigError("max_burst must be a positive integer, with max_rate")
        burst = float(max_burst) if max_burst is not None else \
            max(1.0, (max_rate or 0.0) / 4)
        # what Zenoh may hand over at most: the cap and the largest header of the route
        max_size = cap + max(envelope_overhead(s) for s in accepted)
        with self._cond:
            self._check_open()
            route = Route(id=self._next_sub, keyexpr=keyexpr, content_type=content_type,
                          suites=accepted, queue_size=size, inline=bool(inline),
                          max_payload=cap, max_rate=max_rate, max_burst=burst)
            st = _Sub(route=route, handler=handler,
                      channel=None if handler is not None else queue.Queue())
            self._next_sub += 1
            self._subs[st.id] = st
            self._core.add(route)
        try:
            st.handle = self.session.subscribe(
                keyexpr, functools.partial(self._on_sample, st), max_size=max_size,
                on_oversize=functools.partial(self._on_oversize, st),
                stamped=self.options.stage_stamps)
        except BaseException:
            self._unregister(st)
            raise
        return SecureSubscriber(self, st)

    def _on_sample(self, st: _Sub, keyexpr: str, data: bytes,
                   source: float = math.nan) -> None:
        """Zenoh callback: feed the core, run what it says. Never blocks on the network."""
        try:
            now = time.monotonic_ns() / 1e9
            core = self._core
            with self._mutex:  # the condition's own lock, without its Python-level __enter__
                if st.closed:
                    return
                before = core.wakeups
                out = core.feed_one(st.id, keyexpr, data, now, source)
                if core.wakeups != before:  # queued or held: the worker has work
                    self._cond.notify()
            if isinstance(out, Opened):  # an inline route's one delivery
                self._deliver(st, out, now, now, source)
            elif out:
                self._run(out)
        except Exception as exc:  # noqa: BLE001 - outermost boundary of a Zenoh callback
            self.metrics.add("internal_error")
            _log.error("node %r: receive error %s", self.name, type(exc).__name__)

    def _on_oversize(self, st: _Sub, keyexpr: str) -> None:
        """Zenoh callback: a sample over the route's cap, rejected without copying it."""
        try:
            with self._cond:
                if st.closed:
                    return
                actions = self._core.too_large(st.id, keyexpr)
            self._run(actions)
        except Exception as exc:  # noqa: BLE001 - outermost boundary of a Zenoh callback
            self.metrics.add("internal_error")
            _log.error("node %r: receive error %s", self.name, type(exc).__name__)

    def _unregister(self, st: _Sub) -> bool:
        with self._cond:
            if st.closed:
                return False
            st.closed = True
            self._subs.pop(st.id, None)
            self._core.remove(st.id)
            return True

    def _close_sub(self, st: _Sub) -> None:
        if not self._unregister(st):
            return
        if st.handle is not None:
            st.handle.close()  # outside the lock: a Zenoh callback may be waiting on it
        if st.channel is not None:
            st.channel.put(_CLOSED)
        if not getattr(self._in_handler, "active", False):
            # Zenoh's undeclare does not wait for a callback in progress: wait for a
            # handler that is running now, so none runs after close() returns (a
            # handler closing its own node or subscription cannot wait for itself)
            with st.delivering:
                pass

    # --- carrying out the core's actions ------------------------------------------

    def _run(self, actions: Iterable[Action]) -> None:
        """Carry out the core's actions, in order (never under the node's lock)."""
        for action in actions:
            if isinstance(action, Deliver):
                st = self._subs.get(action.sub)
                if st is not None:
                    self._deliver(st, action.opened, action.received, action.taken,
                                  action.source)
            elif isinstance(action, Reject):
                self._reject(self._subs.get(action.sub) if action.sub is not None else None,
                             action.keyexpr, action.reason, action.sender_id)
            elif isinstance(action, AskKey):
                self._ask(_KeyTask(action.sender_id, action.keyexpr))
            elif isinstance(action, AskSender):
                if not self._ask(_SenderTask(action.sender_id)):
                    self._post(action.sender_id, known=False)  # no room: the answer is no
            else:  # pragma: no cover - the four actions above are all there are
                raise TypeError(f"unknown action {type(action).__name__}")

    def _ask(self, task: _KeyTask | _SenderTask) -> bool:
        """Queue a task for the recovery thread; ``False`` if its backlog is full."""
        if self._recovery.qsize() >= _RECOVERY_BACKLOG:
            return False
        self._recovery.put(task)
        return True

    def watch_rejections(self, callback: RejectionHook | None) -> None:
        """Call ``callback(reason, keyexpr, sender_id)`` for every envelope this node
        rejects from now on (``None``: stop), after it was counted.

        ``sender_id`` is who the envelope says sent it when its header could be read,
        else ``None``: not proven (an envelope that failed its checks proves nothing),
        so name it as a claim. Called on the thread that rejected it (Zenoh's, or the
        node's worker), outside the node's lock; keep it short. What it raises is
        counted as ``handler_error`` and logged by type, never passed on.
        """
        self._on_reject = callback

    def _reject(self, st: _Sub | None, keyexpr: str, reason: Reason,
                sender_id: bytes | None = None) -> None:
        self.metrics.reject(reason)
        hook = self._on_reject
        if hook is not None:
            try:
                hook(reason, keyexpr, sender_id)
            except Exception as exc:  # noqa: BLE001 - outermost boundary of user code
                self.metrics.add("handler_error")
                _log.warning("node %r: rejection watcher raised %s", self.name,
                             type(exc).__name__)
        _log.debug("node %r rejected an envelope on %r: %s", self.name, keyexpr, reason.value)
        if self._alert_out is not None and not keyexpr.startswith("@skyseal/"):
            # rejections on skyseal's own keys are counted, not alerted: no alert loops
            self._alerts.add(reason.value, keyexpr, fold=st.keyexpr if st else keyexpr)

    def _deliver(self, st: _Sub, opened: Opened, received: float, taken: float,
                 source: float) -> None:
        """Hand ``opened`` to ``st`` (received and taken: the core's monotonic seconds;
        source: the router's stamp, wall seconds, or NaN)."""
        if st.closed:
            return
        # the stamps are built when read (Message.stamps), not on the way to the handler
        stamps = (source, received, taken, time.monotonic_ns(), self._wall_offset) \
            if self._stamped else None
        message = Message._from(opened, stamps)
        if st.handler is not None:
            with st.delivering:
                if st.closed:  # closed while this thread waited for the lock
                    return
                self.metrics.add("accepted")
                self._in_handler.active = True
                try:
                    st.handler(message)
                except Exception as exc:  # noqa: BLE001 - outermost boundary of user code
                    self.metrics.add("handler_error")
                    _log.warning("node %r: handler of %r raised %s", self.name, st.keyexpr,
                                 type(exc).__name__)
                finally:
                    self._in_handler.active = False
            return
        assert st.channel is not None
        if st.channel.qsize() >= st.route.queue_size:  # one producer per link: a few over
            with self._cond:
                st.overflow += 1
            self.metrics.add("overflow")
            return
        self.metrics.add("accepted")
        st.channel.put(message)

    # --- the worker thread ------------------------------------------------------

    def _work(self) -> None:
        core = self._core
        while True:
            work: list[Action] | Pending | None = None
            try:
                with self._cond:
                    while work is None:
                        if self._stopping:
                            return
                        work = core.take(time.monotonic())
                        if work is None:
                            deadline = core.next_deadline()
                            self._cond.wait(None if deadline is None else
                                            max(0.005, deadline - time.monotonic()))
                if isinstance(work, Pending):
                    # the signature outside the lock: Zenoh's thread feeds the core (and
                    # opens inline routes) while libsodium checks it without the GIL
                    check = core.check_ahead(work)
                    with self._mutex:
                        work = core.finish(work, check, time.monotonic())
                self._run(work)
            except Exception as exc:  # noqa: BLE001 - outermost boundary of the worker
                self.metrics.add("internal_error")
                _log.error("node %r: worker error %s", self.name, type(exc).__name__)
            finally:
                with self._cond:
                    self._core.done()

    # --- the recovery thread ----------------------------------------------------

    def _recover(self) -> None:
        while True:
            task = self._recovery.get()
            if task is None:
                return
            if isinstance(task, _KeyTask):
                self._query_key(task)
            elif not self._post(task.sender_id, known=self._look_up(task.sender_id)):
                return

    def _post(self, sender_id: bytes, *, known: bool | None = None,
              reply: tuple[str, bytes] | None = None) -> bool:
        """Hand a look-up answer or a key reply to the core; ``False`` once stopping."""
        with self._cond:
            if self._stopping:
                return False
            if reply is not None:
                self._core.post_key_reply(sender_id, *reply)
            else:
                self._core.post_sender_result(sender_id, bool(known))
            self._cond.notify()
            return True

    def _query_key(self, task: _KeyTask) -> None:
        """Ask every queryable for the key; pass each candidate to the core at once.

        Every responder is heard and no reply is consolidated away
        (:func:`iter_replies`): a rogue queryable on the same key expression can
        add junk, which the receiver rejects, but cannot hide the real answer.
        """
        self.metrics.add("key_queries")
        passed = 0
        try:
            for envelope in iter_replies(self.session,
                                         key_keyexpr(task.sender_id, task.keyexpr),
                                         payload=self.sender_id,  # who asks (§6.1)
                                         timeout=self.options.key_query_timeout):
                if sender_id_of(envelope) != task.sender_id:
                    continue  # not even claiming to be from that sender
                if not self._post(task.sender_id, reply=(task.keyexpr, envelope)):
                    return
                passed += 1
                if passed >= _MAX_KEY_REPLIES:
                    return
        except ClosedError:
            return
        except TransportError as exc:
            _log.warning("node %r: key query failed: %s", self.name, exc)

    def _look_up(self, sender_id: bytes) -> bool:
        assert self._hook is not None
        self.metrics.add("hook_calls")
        try:
            return bool(self._hook(sender_id))
        except Exception as exc:  # noqa: BLE001 - outermost boundary of the user's hook
            self.metrics.add("hook_errors")
            _log.warning("node %r: on_unknown_sender raised %s", self.name, type(exc).__name__)
            return False


    # --- the ticker thread ------------------------------------------------------

    def _tick(self) -> None:
        period = self.options.metrics_period
        next_metrics = time.monotonic() + period if self._metrics_out is not None else None
        while not self._stop.wait(_TICK_S):
            try:
                if self._kem is not None:
                    self._kem.tick()
                self._follow_trust()
                if self._alert_out is not None:
                    self._flush_alerts(self._alert_out)
                if self._metrics_out is not None and next_metrics is not None \
                        and time.monotonic() >= next_metrics:
                    next_metrics = time.monotonic() + period
                    self._metrics_out.put_json(self.metrics.snapshot())
            except ClosedError:
                return  # the session closed under the node: nothing left to publish on
            except TransportError as exc:
                _log.warning("node %r: alert/metrics publish failed: %s", self.name, exc)
            except Exception as exc:  # noqa: BLE001 - outermost boundary of the ticker
                self.metrics.add("internal_error")
                _log.error("node %r: ticker error %s", self.name, type(exc).__name__)

    def _follow_trust(self) -> None:
        """After a trust or policy change, re-resolve every publisher's recipients now.

        A put re-resolves too, but an idle publisher would otherwise keep
        its content key, and its key queryable would go on answering with it,
        until its next put: here a revoked recipient loses the stream key
        within a tick of the CRL reaching this node.
        """
        version = self._trust_version()
        if version == self._seen_version:
            return
        self._seen_version = version
        with self._cond:
            pubs = list(self._publishers)
        for pub in pubs:
            pub._refresh_recipients()

    def _flush_alerts(self, out: JsonOut) -> None:
        with self._cond:
            overflows = []
            for st in self._subs.values():
                total = st.route.overflow + st.overflow
                if total > st.overflow_reported:
                    overflows.append((st.keyexpr, total - st.overflow_reported))
                    st.overflow_reported = total
        for keyexpr, n in overflows:
            self._alerts.add("overflow", keyexpr, fold=keyexpr, n=n)
        for alert in self._alerts.take():
            if out.put_json(alert.to_json_dict()):
                self.metrics.add("alerts")

    # --- closing ----------------------------------------------------------------

    def _close_outputs(self) -> None:
        for out in (self._alert_out, self._metrics_out):
            if out is not None:
                out.close()

    def close(self) -> None:
        """Undeclare everything, stop the node's threads (idempotent).

        The session stays open: it belongs to the caller.
        """
        with self._cond:
            if self._closed:
                return
            self._closed = True
            subs = list(self._subs.values())
            pubs = list(self._publishers)
        for st in subs:
            self._close_sub(st)
        for pub in pubs:
            pub.close()
        self._stop.set()
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        self._recovery.put(None)
        me = threading.current_thread()
        # from inside a handler the worker may be waiting for this very handler (a
        # subscription's handler runs on one thread at a time): the threads stop on
        # their own, do not wait for them
        from_handler = getattr(self._in_handler, "active", False)
        for t in self._threads:
            if t is not me and not from_handler:
                t.join(_JOIN_S)
                if t.is_alive():
                    _log.warning("node %r: thread %s did not stop in %.0f s (a slow hook?)",
                                 self.name, t.name, _JOIN_S)
        self._close_outputs()
        if self._kem is not None:
            self._kem.close()
        self._close_sync()
