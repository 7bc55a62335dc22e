"""Link impairment in user space, for UDP and TCP on loopback.

This kernel has no ``tc netem`` (``CONFIG_NET_SCH_NETEM`` is not set), so
tests and benches put a proxy between two endpoints instead: a client talks
to ``127.0.0.1:<proxy port>``, the proxy forwards to ``127.0.0.1:<target>``
and impairs what passes, in both directions. Only loopback is ever used: a
target or listen address off loopback is refused.

One frozen value, :class:`Impairment`, says what the link does; the proxies
apply it: :class:`UdpImpairment` (also for QUIC, which runs over UDP) and
:class:`TcpImpairment` (also for TLS); :func:`proxy_for` picks one by Zenoh
endpoint protocol.

Model, UDP (per datagram, each direction on its own)
    Each datagram is judged when it enters the proxy, in this order:

    1. *blackout*: during a blackout window every datagram that arrives is dropped
       (one already waiting in the proxy when the blackout starts still leaves);
    2. *loss*: dropped with probability ``loss``;
    3. *delay and jitter*: released ``delay_ms`` plus a uniform draw in
       ``[-jitter_ms, +jitter_ms]`` (never below 0) after it arrived. Jitter
       does not reorder: a datagram never leaves before the one in front of it
       in its flow and direction (a radio's queue is FIFO), so only the next
       knob reorders;
    4. *reorder*: with probability ``reorder`` a datagram is held back until
       ``reorder_gap`` later datagrams of its flow and direction have been
       released, or ``reorder_timeout_ms`` after its due time if the traffic
       stops first;
    5. *duplicate*: with probability ``duplicate`` a second copy follows the
       first (same release time, same hold-back).

    Datagrams wait in one heap of ``(release time, sequence, entry)`` served
    by a scheduler thread that sleeps until the earliest release (no busy
    wait). More than ``max_held_packets`` datagrams or ``max_held_bytes`` bytes
    waiting: the new datagram is dropped and counted (``dropped_overflow``).

    The proxy keeps, like a NAT, one upstream socket per client address, so the
    target sees one source per client and replies reach the right client. At
    most ``max_flows`` clients; beyond that the least recently active one is
    forgotten.

Model, TCP (per chunk, order always kept)
    A byte stream cannot lose or reorder bytes: what a lossy radio does to TCP
    is make it *late*. The proxy reads each direction in chunks of at most
    ``chunk_size`` bytes (default 1448, one Ethernet-sized segment) and gives
    every chunk a release time:

    - ``delay_ms`` ± ``jitter_ms`` as for UDP, never earlier than the chunk in
      front of it (a connection's bytes arrive complete and in order);
    - *loss as retransmission latency*: with probability ``loss`` a chunk is
      delayed by a further ``rto_ms`` (default 200 ms, Linux's minimum
      retransmission timeout), and every later chunk waits behind it, which is
      TCP's head-of-line blocking. Consecutive losses do not double the RTO:
      a first-order model, not a TCP simulator;
    - *blackout*: nothing is written while a blackout lasts; the proxy keeps
      reading (the sender's writes land in its buffer) and sends what it holds
      when the blackout ends;
    - *duplicate* and *reorder* have no meaning for a byte stream (TCP hides
      both from the application) and are ignored; :attr:`TcpImpairment.ignored`
      names the ones that were set, so a bench can print it.

    Memory is bounded per connection and direction: at ``max_held_bytes`` or
    ``max_held_packets`` chunks the proxy stops reading that side, and TCP's
    own flow control holds the sender back (counted as ``paused``); nothing is
    dropped. Each connection's upstream side is opened when the client
    connects; at most ``max_flows`` connections at a time.

Randomness and time
    Every flow and direction draws from its own ``random.Random`` seeded from
    ``(seed, protocol, flow number, direction)``, with the same number of draws
    per datagram whatever its fate, so the k-th datagram of a flow meets the
    same fate in every run with the same seed (blackouts and caps depend on
    the clock, which is :func:`time.monotonic`). Blackout windows in
    :attr:`Impairment.blackouts` are relative to the proxy's start;
    :meth:`UdpImpairment.blackout` starts one now.

This module uses the standard library only (and :mod:`skyseal.lab.errors`).
"""

from __future__ import annotations

import contextlib
import errno
import heapq
import ipaddress
import itertools
import math
import random
import selectors
import socket
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, fields
from types import TracebackType
from typing import Any, Final, Literal, Self

from skyseal.lab.errors import ImpairmentValueError

__all__ = [
    "DirectionStats",
    "Impairment",
    "ProxyStats",
    "TcpImpairment",
    "UdpImpairment",
    "proxy_for",
]

_HOST: Final = "127.0.0.1"
_MAX_DATAGRAM: Final = 65535
_READS_PER_WAKE: Final = 64  # datagrams read from one socket before serving the others
_JOIN_TIMEOUT: Final = 5.0
_SOCKET_BUFFER: Final = 1 << 21  # asked for; the kernel caps it at net.core.[rw]mem_max

Direction = Literal["upstream", "downstream"]


# --------------------------------------------------------------------------- values


def _check_number(name: str, value: object, *, low: float, high: float = math.inf) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ImpairmentValueError(f"{name} must be a number, not {type(value).__name__}")
    v = float(value)
    if not math.isfinite(v):
        raise ImpairmentValueError(f"{name} must be finite, not {value!r}")
    if not low <= v <= high:
        bound = f"between {low:g} and {high:g}" if math.isfinite(high) else f"at least {low:g}"
        raise ImpairmentValueError(f"{name} must be {bound}, not {value!r}")
    return v


@dataclass(frozen=True, slots=True, kw_only=True)
class Impairment:
    """What an impaired link does to traffic (the module docstring has the model).

    Attributes:
        loss: probability a datagram is dropped (UDP) or a chunk is retransmitted,
            i.e. delayed by ``rto_ms`` (TCP); 0..1.
        delay_ms: one-way delay added in each direction.
        jitter_ms: half-width of the uniform spread around ``delay_ms``.
        reorder: probability a datagram is held back behind later ones (UDP); 0..1.
        reorder_gap: how many later datagrams overtake a held-back one.
        reorder_timeout_ms: a held-back datagram leaves at most this long after its
            due time even if no later datagram comes.
        duplicate: probability a datagram is sent twice (UDP); 0..1.
        blackouts: ``(start_s, duration_s)`` windows, relative to the proxy's start,
            during which nothing gets through (any sequence; stored as a tuple).
        rto_ms: TCP: the extra delay of a "lost" (retransmitted) chunk.
        seed: seeds every random decision; the same seed gives the same decisions.

    Raises:
        ImpairmentValueError: a field of the wrong type or out of range.
    """

    loss: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    reorder: float = 0.0
    reorder_gap: int = 1
    reorder_timeout_ms: float = 100.0
    duplicate: float = 0.0
    blackouts: Sequence[tuple[float, float]] = ()
    rto_ms: float = 200.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("loss", "reorder", "duplicate"):
            object.__setattr__(self, name, _check_number(name, getattr(self, name),
                                                         low=0.0, high=1.0))
        for name in ("delay_ms", "jitter_ms", "reorder_timeout_ms", "rto_ms"):
            object.__setattr__(self, name, _check_number(name, getattr(self, name), low=0.0))
        for name in ("reorder_gap", "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ImpairmentValueError(
                    f"{name} must be an integer, not {type(value).__name__}")
        if self.reorder_gap < 1:
            raise ImpairmentValueError(f"reorder_gap must be at least 1, not {self.reorder_gap}")
        object.__setattr__(self, "blackouts", _check_blackouts(self.blackouts))

    @classmethod
    def lossy_link(cls, *, seed: int = 0) -> Impairment:
        """The lossy-link series of the benches: 20 % loss, 50 ± 20 ms, 5 % reorder,
        1 % duplicates."""
        return cls(loss=0.2, delay_ms=50.0, jitter_ms=20.0, reorder=0.05, duplicate=0.01,
                   seed=seed)


def _check_blackouts(value: object) -> tuple[tuple[float, float], ...]:
    if isinstance(value, str | bytes) or not isinstance(value, Iterable):
        raise ImpairmentValueError("blackouts must be a sequence of (start_s, duration_s)")
    out: list[tuple[float, float]] = []
    for item in value:
        if isinstance(item, str | bytes) or not isinstance(item, Iterable):
            raise ImpairmentValueError(f"blackout {item!r} is not a (start_s, duration_s) pair")
        pair = tuple(item)
        if len(pair) != 2:
            raise ImpairmentValueError(f"blackout {item!r} is not a (start_s, duration_s) pair")
        out.append((_check_number("blackout start_s", pair[0], low=0.0),
                    _check_number("blackout duration_s", pair[1], low=0.0)))
    return tuple(out)


@dataclass(frozen=True, slots=True, kw_only=True)
class DirectionStats:
    """Counters for one direction of a proxy (a snapshot).

    ``packets`` are datagrams (UDP) or chunks (TCP). For UDP, once nothing waits
    in the proxy, ``forwarded == packets_in - dropped + duplicated - send_failed``.

    Attributes:
        packets_in: datagrams or chunks read.
        bytes_in: bytes read.
        forwarded: datagrams or chunks sent on (duplicates included).
        bytes_forwarded: bytes sent on.
        dropped_loss: UDP: dropped by ``loss``.
        dropped_blackout: UDP: dropped during a blackout.
        dropped_overflow: UDP: dropped because the proxy held too much already.
        duplicated: UDP: datagrams sent twice.
        reordered: UDP: datagrams held back behind later ones.
        send_failed: UDP: sends the operating system refused (no listener, ...).
        retransmitted: TCP: chunks given the ``rto_ms`` of a retransmission.
        stalled: TCP: chunks whose sending a blackout postponed.
        paused: TCP: times reading stopped because the hold cap was reached.
    """

    packets_in: int = 0
    bytes_in: int = 0
    forwarded: int = 0
    bytes_forwarded: int = 0
    dropped_loss: int = 0
    dropped_blackout: int = 0
    dropped_overflow: int = 0
    duplicated: int = 0
    reordered: int = 0
    send_failed: int = 0
    retransmitted: int = 0
    stalled: int = 0
    paused: int = 0

    @property
    def dropped(self) -> int:
        """Datagrams dropped for any reason."""
        return self.dropped_loss + self.dropped_blackout + self.dropped_overflow


@dataclass(frozen=True, slots=True, kw_only=True)
class ProxyStats:
    """A snapshot of a proxy's counters.

    Attributes:
        upstream: client → target.
        downstream: target → client.
        flows: UDP clients remembered or TCP connections open, now.
        flows_total: UDP clients or TCP connections seen since the start.
        flows_refused: UDP clients forgotten to make room, or TCP connections
            refused (too many, or the target did not accept).
        held_packets: datagrams or chunks waiting, now.
        held_bytes: bytes waiting, now.
    """

    upstream: DirectionStats
    downstream: DirectionStats
    flows: int
    flows_total: int
    flows_refused: int
    held_packets: int
    held_bytes: int


class _Counters:
    """The mutable twin of :class:`DirectionStats` (updated under the proxy's lock)."""

    __slots__ = tuple(f.name for f in fields(DirectionStats))

    def __init__(self) -> None:
        for name in self.__slots__:
            setattr(self, name, 0)

    def add(self, name: str, n: int = 1) -> None:
        setattr(self, name, getattr(self, name) + n)

    def snapshot(self) -> DirectionStats:
        return DirectionStats(**{name: getattr(self, name) for name in self.__slots__})


# --------------------------------------------------------------------------- addresses


def _loopback_host(host: object, what: str) -> str:
    if not isinstance(host, str):
        raise ImpairmentValueError(f"{what} host must be a string, not {type(host).__name__}")
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        raise ImpairmentValueError(
            f"{what} host {host!r} is not an IPv4 address; the proxy works on loopback "
            f"only (give 127.0.0.1)") from None
    if addr.version != 4 or not addr.is_loopback:
        raise ImpairmentValueError(
            f"{what} host {host} is not IPv4 loopback; the proxy never sends anywhere but "
            f"127.0.0.0/8")
    return host


def _port(value: object, what: str, *, allow_zero: bool) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ImpairmentValueError(f"{what} port must be an integer, not {type(value).__name__}")
    if not ((0 if allow_zero else 1) <= value <= 65535):
        raise ImpairmentValueError(f"{what} port {value} is out of range")
    return value


def _target(target: object) -> tuple[str, int]:
    if isinstance(target, int) and not isinstance(target, bool):
        return _HOST, _port(target, "target", allow_zero=False)
    if isinstance(target, tuple) and len(target) == 2:
        return (_loopback_host(target[0], "target"),
                _port(target[1], "target", allow_zero=False))
    raise ImpairmentValueError(f"target must be a port or a (host, port) pair, not {target!r}")


def _positive_int(value: object, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ImpairmentValueError(f"{name} must be a positive integer, not {value!r}")
    return value


# --------------------------------------------------------------------------- shared base


class _Blackouts:
    """Windows ``[start, end)`` in monotonic seconds; overlapping ones chain."""

    __slots__ = ("_windows",)

    def __init__(self) -> None:
        self._windows: list[tuple[float, float]] = []

    def set_static(self, origin: float, windows: Sequence[tuple[float, float]],
                   dynamic: list[tuple[float, float]]) -> None:
        self._windows = [(origin + s, origin + s + d) for s, d in windows if d > 0] + dynamic

    def add(self, start: float, end: float) -> None:
        self._windows = [w for w in self._windows if w[1] > start]  # forget past ones
        self._windows.append((start, end))

    def end_of(self, now: float) -> float | None:
        """When the blackout covering ``now`` ends, or ``None`` if none does."""
        end: float | None = None
        t = now
        changed = True
        while changed:
            changed = False
            for start, stop in self._windows:
                if start <= t < stop:
                    end = t = stop
                    changed = True
        return end


class _Proxy:
    """Life cycle, impairment, blackouts and counters shared by both proxies."""

    _kind: str = ""
    _protocols: tuple[str, ...] = ()

    def __init__(self, kind: int, target: object, impairment: Impairment | None, *,
                 port: int, host: str, max_held_packets: int, max_held_bytes: int,
                 max_flows: int, protocol: str) -> None:
        if protocol not in self._protocols:
            raise ImpairmentValueError(
                f"a {self._kind.upper()} proxy carries {' or '.join(self._protocols)}, "
                f"not {protocol!r}")
        self._protocol = protocol
        if impairment is None:
            impairment = Impairment()
        if not isinstance(impairment, Impairment):
            raise ImpairmentValueError(
                f"impairment must be an Impairment, not {type(impairment).__name__}")
        self._target = _target(target)
        host = _loopback_host(host, "listen")
        port = _port(port, "listen", allow_zero=True)
        self._max_packets = _positive_int(max_held_packets, "max_held_packets")
        self._max_bytes = _positive_int(max_held_bytes, "max_held_bytes")
        self._max_flows = _positive_int(max_flows, "max_flows")
        self._impairment = impairment
        self._lock = threading.Lock()
        self._counters: dict[Direction, _Counters] = {
            "upstream": _Counters(), "downstream": _Counters()}
        self._flows_total = 0
        self._flows_refused = 0
        self._generation = 0
        self._closed = False
        self._threads: list[threading.Thread] = []
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._listener = socket.socket(socket.AF_INET, kind)
        try:
            self._listener.bind((host, port))
        except OSError:
            self._close_base()
            raise
        self._address: tuple[str, int] = self._listener.getsockname()
        if self._address == self._target:
            self._close_base()
            raise ImpairmentValueError(
                f"target {self._target[0]}:{self._target[1]} is the proxy itself")
        self._start = time.monotonic()
        self._dynamic_blackouts: list[tuple[float, float]] = []
        self._blackouts = _Blackouts()
        self._blackouts.set_static(self._start, impairment.blackouts, self._dynamic_blackouts)

    # -- public surface, the same for both proxies

    @property
    def port(self) -> int:
        """The port the proxy listens on (clients connect here)."""
        return self._address[1]

    @property
    def address(self) -> tuple[str, int]:
        """``(host, port)`` the proxy listens on."""
        return self._address

    @property
    def target(self) -> tuple[str, int]:
        """``(host, port)`` the proxy forwards to."""
        return self._target

    @property
    def impairment(self) -> Impairment:
        """The impairment applied now."""
        return self._impairment

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` ran."""
        return self._closed

    def endpoint(self, protocol: str | None = None) -> str:
        """The Zenoh endpoint a client connects to, e.g. ``udp/127.0.0.1:40123``.

        Args:
            protocol: the endpoint's protocol; by default the one the proxy was made
                for (``protocol=`` of the constructor).
        """
        return f"{protocol or self._protocol}/{self._address[0]}:{self._address[1]}"

    def set_impairment(self, impairment: Impairment) -> None:
        """Apply another impairment from now on (e.g. connect clean, then impair).

        Every flow's random streams are re-seeded from the new value's ``seed``;
        its blackout windows are relative to the proxy's start, as before.
        """
        if not isinstance(impairment, Impairment):
            raise ImpairmentValueError(
                f"impairment must be an Impairment, not {type(impairment).__name__}")
        with self._lock:
            self._impairment = impairment
            self._generation += 1
            self._blackouts.set_static(self._start, impairment.blackouts,
                                       self._dynamic_blackouts)
            self._reseed_locked()
        self._wake()

    def blackout(self, seconds: float) -> None:
        """Let nothing through for ``seconds`` from now."""
        d = _check_number("blackout seconds", seconds, low=0.0)
        now = time.monotonic()
        with self._lock:
            self._dynamic_blackouts[:] = [w for w in self._dynamic_blackouts if w[1] > now]
            self._dynamic_blackouts.append((now, now + d))
            self._blackouts.add(now, now + d)
        self._wake()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """Stop the proxy's threads and close every socket it opened (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._stop_threads()
        for t in self._threads:
            t.join(_JOIN_TIMEOUT)
        self._close_sockets()
        self._close_base()
        alive = [t.name for t in self._threads if t.is_alive()]
        if alive:  # pragma: no cover - a thread stuck in a system call
            raise RuntimeError(f"impairment proxy threads did not stop: {', '.join(alive)}")

    # -- for subclasses

    def _close_base(self) -> None:
        self._listener.close()
        self._wake_r.close()
        self._wake_w.close()

    def _rng(self, flow: int, direction: Direction) -> random.Random:
        seed = self._impairment.seed
        # S311: these draws impair a test link reproducibly; nothing secret comes from them
        return random.Random(  # noqa: S311 - seeded impairment, not a secret
            f"{seed}:{self._kind}:{self._generation}:{flow}:{direction}")

    def _reseed_locked(self) -> None:
        raise NotImplementedError

    def _stop_threads(self) -> None:
        self._wake()

    def _close_sockets(self) -> None:
        raise NotImplementedError

    def _wake(self) -> None:
        with contextlib.suppress(OSError):  # full (already woken) or closed
            self._wake_w.send(b"\0")

    def _drain_wake(self) -> None:
        with contextlib.suppress(OSError):
            while self._wake_r.recv(4096):
                pass

    def _start_thread(self, name: str, target: Callable[[], None]) -> None:
        t = threading.Thread(target=target, name=f"skyseal-impair-{self._kind}-"
                             f"{name}:{self.port}", daemon=True)
        self._threads.append(t)
        t.start()

    def _stats(self, flows: int, held_packets: int, held_bytes: int) -> ProxyStats:
        return ProxyStats(upstream=self._counters["upstream"].snapshot(),
                          downstream=self._counters["downstream"].snapshot(),
                          flows=flows, flows_total=self._flows_total,
                          flows_refused=self._flows_refused, held_packets=held_packets,
                          held_bytes=held_bytes)


def _delay(imp: Impairment, u: float) -> float:
    """Seconds of delay for a uniform draw ``u`` in [0, 1)."""
    return max(0.0, imp.delay_ms + (2.0 * u - 1.0) * imp.jitter_ms) / 1000.0


def _tune(sock: socket.socket) -> None:
    for opt in (socket.SO_RCVBUF, socket.SO_SNDBUF):
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, opt, _SOCKET_BUFFER)


# --------------------------------------------------------------------------- UDP


class _Entry:
    """One datagram copy waiting for release."""

    __slots__ = ("data", "direction", "flow", "held", "order", "sent")

    def __init__(self, order: int, flow: _UdpFlow, direction: Direction, data: bytes, *,
                 held: bool) -> None:
        self.order = order  # admission order, over the whole proxy
        self.flow = flow
        self.direction = direction
        self.data = data
        self.held = held
        self.sent = False


class _Held:
    """A held-back datagram: leaves once ``remaining`` datagrams admitted after it
    (in its flow and direction) have left."""

    __slots__ = ("entry", "remaining")

    def __init__(self, entry: _Entry, remaining: int) -> None:
        self.entry = entry
        self.remaining = remaining


class _UdpFlow:
    """One client: its address, its upstream socket, its random streams and queues."""

    __slots__ = ("addr", "held", "last_release", "number", "rng", "sock")

    def __init__(self, number: int, addr: tuple[str, int], sock: socket.socket,
                 rng: dict[Direction, random.Random]) -> None:
        self.number = number
        self.addr = addr
        self.sock = sock
        self.rng = rng
        self.last_release: dict[Direction, float] = {"upstream": 0.0, "downstream": 0.0}
        self.held: dict[Direction, list[_Held]] = {"upstream": [], "downstream": []}


class UdpImpairment(_Proxy):
    """An impairing UDP proxy on loopback (also carries QUIC). A context manager.

    Args:
        target: the port on 127.0.0.1 to forward to, or a ``(host, port)`` pair
            with a loopback IPv4 host.
        impairment: what to do to the traffic (none by default).
        port: the port to listen on; 0 picks a free one (see :attr:`port`).
        host: the loopback address to listen on.
        max_held_packets: datagrams waiting at most; more are dropped and counted.
        max_held_bytes: bytes waiting at most; likewise.
        max_flows: clients remembered at most; the least recently active is forgotten.
        protocol: what the clients speak over it, ``udp`` or ``quic`` (for :meth:`endpoint`).

    Raises:
        ImpairmentValueError: a non-loopback address, a bad port or cap, or a target
            that is the proxy itself.
        OSError: the listen port could not be bound.

    Example::

        with UdpImpairment(7447, Impairment(loss=0.2, delay_ms=50, jitter_ms=20,
                                            seed=1)) as proxy:
            connect = proxy.endpoint()          # "udp/127.0.0.1:<proxy.port>"
            ...
            proxy.blackout(3.0)
            print(proxy.stats().upstream.dropped_loss)
    """

    _kind = "udp"
    _protocols = ("udp", "quic")

    def __init__(self, target: int | tuple[str, int], impairment: Impairment | None = None, *,
                 port: int = 0, host: str = _HOST, max_held_packets: int = 10_000,
                 max_held_bytes: int = 16 << 20, max_flows: int = 64,
                 protocol: str = "udp") -> None:
        super().__init__(socket.SOCK_DGRAM, target, impairment, port=port, host=host,
                         max_held_packets=max_held_packets, max_held_bytes=max_held_bytes,
                         max_flows=max_flows, protocol=protocol)
        _tune(self._listener)
        self._listener.setblocking(False)
        self._flows: OrderedDict[tuple[str, int], _UdpFlow] = OrderedDict()
        self._by_fd: dict[int, _UdpFlow] = {}
        self._heap: list[tuple[float, int, _Entry]] = []
        self._seq = itertools.count()
        self._held_packets = 0
        self._held_bytes = 0
        self._cond = threading.Condition(self._lock)
        self._selector = selectors.DefaultSelector()
        self._selector.register(self._listener, selectors.EVENT_READ, None)
        self._selector.register(self._wake_r, selectors.EVENT_READ, None)
        self._start_thread("io", self._run_io)
        self._start_thread("scheduler", self._run_scheduler)

    def stats(self) -> ProxyStats:
        """A snapshot of the counters."""
        with self._lock:
            return self._stats(len(self._flows), self._held_packets, self._held_bytes)

    # -- receiving (I/O thread)

    def _run_io(self) -> None:
        while not self._closed:
            for key, _ in self._selector.select():
                if key.fileobj is self._wake_r:
                    self._drain_wake()
                elif key.fileobj is self._listener:
                    self._read_clients()
                else:
                    flow = self._by_fd.get(key.fd)
                    if flow is not None:
                        self._read_target(flow)

    def _read_clients(self) -> None:
        for _ in range(_READS_PER_WAKE):
            try:
                data, addr = self._listener.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue  # e.g. ECONNREFUSED reported for an earlier send to a client
            flow = self._flows.get(addr)
            if flow is None:
                flow = self._new_flow(addr)
                if flow is None:
                    continue
            else:
                self._flows.move_to_end(addr)
            self._admit(flow, "upstream", data)

    def _read_target(self, flow: _UdpFlow) -> None:
        for _ in range(_READS_PER_WAKE):
            try:
                data = flow.sock.recv(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue  # ECONNREFUSED: the target had no listener for an earlier datagram
            self._admit(flow, "downstream", data)

    def _new_flow(self, addr: tuple[str, int]) -> _UdpFlow | None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            _tune(sock)
            sock.bind((self._address[0], 0))
            sock.connect(self._target)
            sock.setblocking(False)
        except OSError:
            sock.close()
            with self._lock:
                self._flows_refused += 1
            return None
        with self._lock:
            if len(self._flows) >= self._max_flows:
                _, old = self._flows.popitem(last=False)
                self._forget(old)
                self._flows_refused += 1
            number = self._flows_total
            self._flows_total += 1
            flow = _UdpFlow(number, addr, sock, {d: self._rng(number, d)
                                                 for d in ("upstream", "downstream")})
            self._flows[addr] = flow
        self._by_fd[sock.fileno()] = flow
        self._selector.register(sock, selectors.EVENT_READ, None)
        return flow

    def _forget(self, flow: _UdpFlow) -> None:
        """Drop a flow (lock held); datagrams still waiting for it fail to send."""
        self._by_fd.pop(flow.sock.fileno(), None)
        with contextlib.suppress(KeyError, ValueError):
            self._selector.unregister(flow.sock)
        flow.sock.close()

    def _reseed_locked(self) -> None:
        for flow in self._flows.values():
            flow.rng = {d: self._rng(flow.number, d) for d in ("upstream", "downstream")}

    def _admit(self, flow: _UdpFlow, direction: Direction, data: bytes) -> None:
        """Judge one datagram (module docstring, steps 1-5) and queue what survives."""
        now = time.monotonic()
        size = len(data)
        with self._cond:
            imp = self._impairment
            c = self._counters[direction]
            c.add("packets_in")
            c.add("bytes_in", size)
            rng = flow.rng[direction]
            u_loss, u_delay, u_reorder, u_dup = (rng.random(), rng.random(), rng.random(),
                                                 rng.random())
            if self._blackouts.end_of(now) is not None:
                c.add("dropped_blackout")
                return
            if u_loss < imp.loss:
                c.add("dropped_loss")
                return
            copies = 2 if u_dup < imp.duplicate else 1
            if (self._held_packets + copies > self._max_packets
                    or self._held_bytes + copies * size > self._max_bytes):
                c.add("dropped_overflow")
                return
            release = max(now + _delay(imp, u_delay), flow.last_release[direction])
            flow.last_release[direction] = release  # so no later datagram leaves before it
            held = u_reorder < imp.reorder
            if held:
                c.add("reordered")
                release += imp.reorder_timeout_ms / 1000.0
            if copies == 2:
                c.add("duplicated")
            for _ in range(copies):
                order = next(self._seq)
                entry = _Entry(order, flow, direction, data, held=held)
                if held:
                    flow.held[direction].append(_Held(entry, imp.reorder_gap))
                heapq.heappush(self._heap, (release, order, entry))
                self._held_packets += 1
                self._held_bytes += size
            self._cond.notify()

    # -- releasing (scheduler thread)

    def _run_scheduler(self) -> None:
        while True:
            with self._cond:
                batch = self._due_locked()
                if batch is None:
                    return
            for e in batch:
                # counted as sent in the same step (the sockets never block), so a
                # datagram a client has received is in the counters already
                with self._lock:
                    c = self._counters[e.direction]
                    if self._send(e):
                        c.add("forwarded")
                        c.add("bytes_forwarded", len(e.data))
                    else:
                        c.add("send_failed")

    def _due_locked(self) -> list[_Entry] | None:
        """Wait for the next release; pop what is due, with the held-back datagrams
        that the due ones release. ``None`` when the proxy closes."""
        while not self._closed:
            if not self._heap:
                self._cond.wait()
                continue
            wait = self._heap[0][0] - time.monotonic()
            if wait > 0:
                self._cond.wait(wait)
                continue
            now = time.monotonic()
            out: list[_Entry] = []
            while self._heap and self._heap[0][0] <= now:
                _, _, entry = heapq.heappop(self._heap)
                if entry.sent:
                    continue  # a held-back datagram released early by later ones
                held_list = entry.flow.held[entry.direction]
                self._take(entry, out)
                if entry.held:  # its timeout: it leaves without being overtaken further
                    held_list[:] = [h for h in held_list if h.entry is not entry]
                    continue
                still: list[_Held] = []
                for h in held_list:
                    if h.entry.order < entry.order:
                        h.remaining -= 1  # overtaken by a datagram that came after it
                    if h.remaining <= 0:
                        self._take(h.entry, out)
                    else:
                        still.append(h)
                held_list[:] = still
            if out:
                return out
        return None

    def _take(self, entry: _Entry, out: list[_Entry]) -> None:
        entry.sent = True
        self._held_packets -= 1
        self._held_bytes -= len(entry.data)
        out.append(entry)

    def _send(self, entry: _Entry) -> bool:
        try:
            if entry.direction == "upstream":
                entry.flow.sock.send(entry.data)
            else:
                self._listener.sendto(entry.data, entry.flow.addr)
        except OSError:
            return False
        return True

    # -- closing

    def _stop_threads(self) -> None:
        with self._cond:
            self._cond.notify_all()
        self._wake()

    def _close_sockets(self) -> None:
        with self._lock:
            for flow in self._flows.values():
                flow.sock.close()
            self._flows.clear()
            self._by_fd.clear()
            self._heap.clear()
            self._held_packets = 0
            self._held_bytes = 0
        self._selector.close()


# --------------------------------------------------------------------------- TCP


class _Chunk:
    __slots__ = ("data", "release", "stalled")

    def __init__(self, release: float, data: bytes) -> None:
        self.release = release
        self.data: bytes | memoryview = data
        self.stalled = False


class _Pipe:
    """One direction of one connection: read from ``src``, write to ``dst`` in order."""

    __slots__ = ("blocked", "direction", "dst", "eof", "held", "last_release", "paused",
                 "queue", "rng", "shut", "src")

    def __init__(self, src: socket.socket, dst: socket.socket, direction: Direction,
                 rng: random.Random) -> None:
        self.src = src
        self.dst = dst
        self.direction = direction
        self.rng = rng
        self.queue: deque[_Chunk] = deque()
        self.held = 0
        self.last_release = 0.0
        self.eof = False
        self.shut = False
        self.paused = False
        self.blocked = False


class _Conn:
    __slots__ = ("client", "connected", "down", "number", "server", "up")

    def __init__(self, number: int, client: socket.socket, server: socket.socket,
                 rng: dict[Direction, random.Random]) -> None:
        self.number = number
        self.client = client
        self.server = server
        self.connected = False
        self.up = _Pipe(client, server, "upstream", rng["upstream"])
        self.down = _Pipe(server, client, "downstream", rng["downstream"])


class TcpImpairment(_Proxy):
    """An impairing TCP proxy on loopback (also carries TLS). A context manager.

    Bytes always arrive complete and in order; the module docstring says how
    delay, jitter, loss (as retransmission latency) and blackouts act on a
    stream, and why ``duplicate`` and ``reorder`` are ignored.

    Args:
        target: the port on 127.0.0.1 to forward to, or a ``(host, port)`` pair
            with a loopback IPv4 host.
        impairment: what to do to the traffic (none by default).
        port: the port to listen on; 0 picks a free one (see :attr:`port`).
        host: the loopback address to listen on.
        max_held_packets: chunks held per connection and direction before reading pauses.
        max_held_bytes: bytes held per connection and direction before reading pauses.
        max_flows: connections open at most; more are accepted and closed at once.
        chunk_size: most bytes read at once; each chunk gets its own delay and loss.
        protocol: what the clients speak over it, ``tcp`` or ``tls`` (for :meth:`endpoint`).

    Raises:
        ImpairmentValueError: a non-loopback address, a bad port or cap, or a target
            that is the proxy itself.
        OSError: the listen port could not be bound.

    Example::

        with TcpImpairment(7447, Impairment(loss=0.2, delay_ms=50, seed=1)) as proxy:
            connect = proxy.endpoint()          # "tcp/127.0.0.1:<proxy.port>"
    """

    _kind = "tcp"
    _protocols = ("tcp", "tls")

    def __init__(self, target: int | tuple[str, int], impairment: Impairment | None = None, *,
                 port: int = 0, host: str = _HOST, max_held_packets: int = 4096,
                 max_held_bytes: int = 4 << 20, max_flows: int = 64,
                 chunk_size: int = 1448, protocol: str = "tcp") -> None:
        self._chunk_size = _positive_int(chunk_size, "chunk_size")
        super().__init__(socket.SOCK_STREAM, target, impairment, port=port, host=host,
                         max_held_packets=max_held_packets, max_held_bytes=max_held_bytes,
                         max_flows=max_flows, protocol=protocol)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._listener.listen(64)
        self._listener.setblocking(False)
        self._conns: dict[int, _Conn] = {}
        self._by_sock: dict[socket.socket, _Conn] = {}
        self._masks: dict[socket.socket, int] = {}
        self._selector = selectors.DefaultSelector()
        self._selector.register(self._listener, selectors.EVENT_READ, None)
        self._selector.register(self._wake_r, selectors.EVENT_READ, None)
        self._start_thread("loop", self._run)

    @property
    def ignored(self) -> tuple[str, ...]:
        """Fields of the impairment that are set but mean nothing to a stream."""
        imp = self._impairment
        return tuple(n for n in ("duplicate", "reorder") if getattr(imp, n) > 0)

    def stats(self) -> ProxyStats:
        """A snapshot of the counters."""
        with self._lock:
            pipes = [p for c in self._conns.values() for p in (c.up, c.down)]
            return self._stats(len(self._conns), sum(len(p.queue) for p in pipes),
                               sum(p.held for p in pipes))

    def _reseed_locked(self) -> None:
        for conn in self._conns.values():
            conn.up.rng = self._rng(conn.number, "upstream")
            conn.down.rng = self._rng(conn.number, "downstream")

    # -- the event loop (one thread for every connection)

    def _run(self) -> None:
        while not self._closed:
            now = time.monotonic()
            with self._lock:
                blackout_end = self._blackouts.end_of(now)
            timeout: float | None = None
            for conn in list(self._conns.values()):
                for pipe in (conn.up, conn.down):
                    due = self._flush(conn, pipe, now, blackout_end)
                    if conn.number not in self._conns:
                        break
                    if due is not None:
                        timeout = due if timeout is None else min(timeout, due)
            for conn in self._conns.values():
                self._interest(conn)
            wait = None if timeout is None else max(0.0, timeout - time.monotonic())
            for key, mask in self._selector.select(wait):
                sock = key.fileobj
                if sock is self._wake_r:
                    self._drain_wake()
                elif sock is self._listener:
                    self._accept()
                else:
                    assert isinstance(sock, socket.socket)
                    event_conn = self._by_sock.get(sock)
                    if event_conn is not None:
                        self._on_event(event_conn, sock, mask)

    def _accept(self) -> None:
        for _ in range(16):
            try:
                client, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue
            with self._lock:
                if len(self._conns) >= self._max_flows:
                    self._flows_refused += 1
                    client.close()
                    continue
                number = self._flows_total
                self._flows_total += 1
                rng: dict[Direction, random.Random] = {
                    d: self._rng(number, d) for d in ("upstream", "downstream")}
            server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            for s in (client, server):
                s.setblocking(False)
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            err = server.connect_ex(self._target)
            if err not in (0, errno.EINPROGRESS):
                client.close()
                server.close()
                with self._lock:
                    self._flows_refused += 1
                continue
            conn = _Conn(number, client, server, rng)
            with self._lock:
                self._conns[number] = conn
            self._by_sock[client] = conn
            self._by_sock[server] = conn
            self._set_mask(server, selectors.EVENT_WRITE)  # connect completes
            self._set_mask(client, selectors.EVENT_READ)

    def _on_event(self, conn: _Conn, sock: socket.socket, mask: int) -> None:
        if not conn.connected and sock is conn.server:
            if not mask & selectors.EVENT_WRITE:
                return
            if sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR) != 0:
                self._drop(conn, refused=True)  # the target did not accept
                return
            conn.connected = True
        if mask & selectors.EVENT_READ:
            pipe = conn.up if sock is conn.client else conn.down
            self._read(conn, pipe)
        # writability needs no handling here: the next pass of the loop flushes

    def _read(self, conn: _Conn, pipe: _Pipe) -> None:
        try:
            data = pipe.src.recv(self._chunk_size)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(conn)
            return
        if not data:
            pipe.eof = True
            return
        now = time.monotonic()
        with self._lock:
            imp = self._impairment
            c = self._counters[pipe.direction]
            c.add("packets_in")
            c.add("bytes_in", len(data))
            u_loss, u_delay = pipe.rng.random(), pipe.rng.random()
            release = now + _delay(imp, u_delay)
            if u_loss < imp.loss:
                release += imp.rto_ms / 1000.0
                c.add("retransmitted")
            release = max(release, pipe.last_release)
            pipe.last_release = release
            pipe.queue.append(_Chunk(release, data))
            pipe.held += len(data)

    def _flush(self, conn: _Conn, pipe: _Pipe, now: float,
               blackout_end: float | None) -> float | None:
        """Write what is due; returns when to look again (``None``: nothing waits on
        the clock, or the selector will report writability)."""
        if not conn.connected:
            return None
        if pipe.queue and pipe.queue[0].release <= now and blackout_end is not None:
            self._stall(pipe, now)
            return blackout_end
        if not self._write_due(conn, pipe, now):
            return None
        if pipe.queue:
            return pipe.queue[0].release
        if pipe.eof and not pipe.shut:
            pipe.shut = True
            with contextlib.suppress(OSError):
                pipe.dst.shutdown(socket.SHUT_WR)
            if conn.up.shut and conn.down.shut:
                self._drop(conn)
        return None

    def _stall(self, pipe: _Pipe, now: float) -> None:
        """Count the due chunks a blackout holds (each once)."""
        with self._lock:
            for chunk in pipe.queue:
                if chunk.release > now:
                    break
                if not chunk.stalled:
                    chunk.stalled = True
                    self._counters[pipe.direction].add("stalled")

    def _write_due(self, conn: _Conn, pipe: _Pipe, now: float) -> bool:
        """Send the due chunks in order; ``False`` if a write could not complete
        (the socket is full, or the peer is gone and the connection was dropped)."""
        while pipe.queue and pipe.queue[0].release <= now:
            chunk = pipe.queue[0]
            with self._lock:  # sent and counted in one step (the socket never blocks)
                try:
                    n = pipe.dst.send(chunk.data)
                except (BlockingIOError, InterruptedError):
                    pipe.blocked = True
                    return False
                except OSError:
                    n = -1
                else:
                    pipe.held -= n
                    c = self._counters[pipe.direction]
                    c.add("bytes_forwarded", n)
                    pipe.blocked = n < len(chunk.data)
                    if pipe.blocked:
                        chunk.data = memoryview(chunk.data)[n:]
                        return False
                    pipe.queue.popleft()
                    c.add("forwarded")
            if n < 0:
                self._drop(conn)
                return False
        return True

    def _interest(self, conn: _Conn) -> None:
        """Register what each of the connection's sockets waits for."""
        for sock, out_pipe, in_pipe in ((conn.client, conn.up, conn.down),
                                        (conn.server, conn.down, conn.up)):
            mask = 0
            if sock is conn.server and not conn.connected:
                mask = selectors.EVENT_WRITE
            else:
                full = (out_pipe.held >= self._max_bytes
                        or len(out_pipe.queue) >= self._max_packets)
                if full and not out_pipe.paused:
                    with self._lock:
                        self._counters[out_pipe.direction].add("paused")
                out_pipe.paused = full
                if not out_pipe.eof and not full:
                    mask |= selectors.EVENT_READ
                if in_pipe.blocked:
                    mask |= selectors.EVENT_WRITE  # a write is waiting for room
            self._set_mask(sock, mask)

    def _set_mask(self, sock: socket.socket, mask: int) -> None:
        old = self._masks.get(sock, 0)
        if mask == old:
            return
        if old == 0:
            self._selector.register(sock, mask, None)
        elif mask == 0:
            self._selector.unregister(sock)
        else:
            self._selector.modify(sock, mask, None)
        self._masks[sock] = mask

    def _drop(self, conn: _Conn, *, refused: bool = False) -> None:
        """Close both sides of a connection and forget it (count it as refused)."""
        for sock in (conn.client, conn.server):
            if self._masks.pop(sock, 0):
                with contextlib.suppress(KeyError, ValueError, OSError):
                    self._selector.unregister(sock)
            self._by_sock.pop(sock, None)
            sock.close()
        with self._lock:
            self._conns.pop(conn.number, None)
            self._flows_refused += refused

    def _close_sockets(self) -> None:
        for conn in list(self._conns.values()):
            self._drop(conn)
        self._selector.close()


def proxy_for(protocol: str, target: int | tuple[str, int],
              impairment: Impairment | None = None, **options: Any
              ) -> UdpImpairment | TcpImpairment:
    """The proxy that carries a Zenoh endpoint protocol: UDP for ``udp``/``quic``,
    TCP for ``tcp``/``tls``; its :meth:`~UdpImpairment.endpoint` names ``protocol``.

    Args:
        protocol: a Zenoh endpoint protocol.
        target: as for the proxies.
        impairment: as for the proxies.
        **options: keyword options of the proxy class.

    Raises:
        ImpairmentValueError: another protocol, or what the proxy refuses.
    """
    if protocol in UdpImpairment._protocols:
        return UdpImpairment(target, impairment, protocol=protocol, **options)
    if protocol in TcpImpairment._protocols:
        return TcpImpairment(target, impairment, protocol=protocol, **options)
    raise ImpairmentValueError(f"no impairment proxy for protocol {protocol!r} "
                               "(udp, quic, tcp, tls)")
