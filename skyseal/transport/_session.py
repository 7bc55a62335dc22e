"""A Zenoh session with skyseal's vocabulary: bytes in, bytes out, errors translated.

This is a thin adapter. Secure publishing and subscribing live in
:mod:`skyseal.transport._node`; this module only moves bytes. Callbacks given
to :meth:`Session.subscribe` and :meth:`Session.serve` run on Zenoh's callback
threads: they must hand work off and return, and never call Zenoh back.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Final

from skyseal.transport._config import SessionConfig
from skyseal.transport._zenoh import translate, translating, zenoh
from skyseal.transport.errors import ClosedError, TransportConfigError, TransportError

__all__ = ["PRIORITIES", "Query", "Reply", "Session"]

PRIORITIES: Final = ("real_time", "interactive_high", "interactive_low", "data_high", "data",
                     "data_low", "background")
"""Zenoh's priorities, highest first (``zenoh.Priority``); ``data`` is Zenoh's default."""

_PRIORITY: Final[dict[str, Any]] = {
    "real_time": zenoh.Priority.REAL_TIME,
    "interactive_high": zenoh.Priority.INTERACTIVE_HIGH,
    "interactive_low": zenoh.Priority.INTERACTIVE_LOW,
    "data_high": zenoh.Priority.DATA_HIGH,
    "data": zenoh.Priority.DATA,
    "data_low": zenoh.Priority.DATA_LOW,
    "background": zenoh.Priority.BACKGROUND,
}

_LOG_ONCE = threading.Lock()
_log_initialised = False


def _init_log() -> None:
    global _log_initialised  # noqa: PLW0603 - Zenoh's logger is process-wide, set it once
    with _LOG_ONCE:
        if not _log_initialised:
            zenoh.init_log_from_env_or("error")
            _log_initialised = True


@dataclass(frozen=True, slots=True)
class Reply:
    """One successful reply to :meth:`Session.query`."""

    keyexpr: str
    payload: bytes


class Query:
    """A query handed to a :meth:`Session.serve` handler; reply at most a few times."""

    __slots__ = ("_q", "keyexpr", "parameters", "payload")

    def __init__(self, q: Any) -> None:
        self._q = q
        self.keyexpr = str(q.key_expr)
        self.parameters = str(q.parameters)
        self.payload = q.payload.to_bytes() if q.payload is not None else b""

    def reply(self, payload: bytes, *, keyexpr: str | None = None) -> None:
        """Send ``payload`` back on ``keyexpr`` (default: the queried key expression)."""
        with translating():
            self._q.reply(keyexpr or self.keyexpr, bytes(payload))

    def reply_err(self, payload: bytes) -> None:
        """Send an error reply."""
        with translating():
            self._q.reply_err(bytes(payload))


class _Handle:
    """Something declared on the session; ``close()`` undeclares it."""

    __slots__ = ("_obj",)

    def __init__(self, obj: Any) -> None:
        self._obj = obj

    def close(self) -> None:
        obj, self._obj = self._obj, None
        if obj is not None:
            try:
                with translating():
                    obj.undeclare()
            except ClosedError:
                pass  # the session closed first: nothing left to undeclare


class Publisher(_Handle):
    """A declared Zenoh publisher of raw bytes."""

    __slots__ = ()

    def put(self, payload: bytes | bytearray) -> None:
        """Publish ``payload`` (Zenoh copies it before this returns: a bytearray may be reused).

        Raises:
            ClosedError: the publisher or session is closed.
        """
        obj = self._obj
        if obj is None:
            raise ClosedError("publisher is closed")
        try:  # translating()'s work without its context manager (~1 µs a put)
            obj.put(payload)
        except (zenoh.ZError, TypeError, ValueError) as exc:
            raise translate(exc) from exc


class Session:
    """One Zenoh session (peer, client or router). A context manager.

    Raises:
        TransportConfigError: bad configuration (a malformed endpoint, a TLS listener
            without certificate and key).
        ConnectError: a client could not reach any endpoint, or a listen endpoint is
            busy; the message is one line naming the endpoint and what to check
            (:mod:`skyseal.transport._zenoh`).
    """

    __slots__ = ("_closed", "_z", "config")

    def __init__(self, config: SessionConfig) -> None:
        _init_log()
        self.config = config
        conf = config.to_zenoh()
        tls = config.tls is not None or any(
            str(k).strip("/").startswith("transport/link/tls") for k in config.zenoh)
        with translating(endpoints=(*config.listen, *config.connect), tls=tls):
            self._z: Any = zenoh.open(conf)
        self._closed = False

    def __enter__(self) -> Session:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    @property
    def zid(self) -> str:
        """This session's Zenoh id."""
        with translating():
            return str(self._z.zid())

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` ran."""
        return self._closed

    def _check(self) -> None:
        if self._closed:
            raise ClosedError("session is closed")

    def put(self, keyexpr: str, payload: bytes) -> None:
        """One-shot publish."""
        self._check()
        with translating():
            self._z.put(keyexpr, payload)

    def publisher(self, keyexpr: str, *, express: bool = True, block: bool = False,
                  priority: str = "data") -> Publisher:
        """Declare a publisher.

        Args:
            keyexpr: where it publishes.
            express: send each sample at once rather than batch it (lower latency).
            block: under congestion, block instead of dropping (back-pressure).
            priority: one of :data:`PRIORITIES`; Zenoh's links and routers send
                higher priorities first (``real_time`` for setpoints and commands).

        Raises:
            TransportConfigError: an unknown priority or a bad key expression.
            ClosedError: the session is closed.
        """
        self._check()
        level = _PRIORITY.get(priority) if isinstance(priority, str) else None
        if level is None:
            raise TransportConfigError(
                f"priority must be one of {', '.join(PRIORITIES)}, not {priority!r}")
        if not isinstance(express, bool):
            raise TransportConfigError("express must be true or false")
        with translating():
            cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
            return Publisher(self._z.declare_publisher(keyexpr, express=express,
                                                       congestion_control=cc,
                                                       priority=level))

    def subscribe(self, keyexpr: str, callback: Callable[..., None], *,
                  max_size: int | None = None,
                  on_oversize: Callable[[str], None] | None = None,
                  stamped: bool = False) -> _Handle:
        """Call ``callback(keyexpr, payload)`` for each sample on a Zenoh thread.

        The callback must not block: decode, hand off, return.

        Args:
            keyexpr: what to subscribe to.
            callback: gets each sample's key and payload bytes.
            max_size: a sample whose payload is longer is never copied out of
                Zenoh: ``on_oversize(keyexpr)`` is called instead (if given).
            on_oversize: see ``max_size``.
            stamped: call ``callback(keyexpr, payload, source)`` instead, where
                ``source`` is the sample's Zenoh timestamp in seconds since the
                Unix epoch (a router stamps what it forwards) or NaN: for
                latency accounting, at the cost of one more lookup per sample.
        """
        self._check()

        def on_sample(sample: Any) -> None:
            payload = sample.payload
            if max_size is not None and len(payload) > max_size:
                if on_oversize is not None:
                    on_oversize(str(sample.key_expr))
                return
            if not stamped:
                callback(str(sample.key_expr), payload.to_bytes())
                return
            ts = sample.timestamp
            source = ts.get_time_as_ntp64().as_secs_f64() if ts is not None else math.nan
            callback(str(sample.key_expr), payload.to_bytes(), source)

        with translating():
            return _Handle(self._z.declare_subscriber(keyexpr, on_sample))

    def serve(self, keyexpr: str, handler: Callable[[Query], None]) -> _Handle:
        """Declare a queryable; ``handler(query)`` runs on a Zenoh thread."""
        self._check()

        def on_query(q: Any) -> None:
            handler(Query(q))

        with translating():
            return _Handle(self._z.declare_queryable(keyexpr, on_query))

    def replies(self, selector: str, *, payload: bytes | None = None,
                timeout: float = 1.0) -> Iterator[Reply]:
        """Ask every matching queryable; yield each successful reply as it arrives.

        Every queryable is asked and every reply kept (Zenoh's query target
        ``ALL``, consolidation ``NONE``; Zenoh's own defaults ask the best
        matching queryable and keep one reply per key), so a rogue or stale
        responder on the same key expression cannot hide another's answer.
        Error replies are skipped. Blocks up to ``timeout`` seconds in all:
        never call it from a Zenoh callback. Stop iterating to stop waiting.

        Raises:
            ClosedError: the session is closed.
            TransportError: Zenoh refused the query.
        """
        self._check()
        with translating():
            it = iter(self._z.get(selector, payload=payload, timeout=timeout,
                                  target=zenoh.QueryTarget.ALL,
                                  consolidation=zenoh.ConsolidationMode.NONE))
        while True:
            with translating():
                r = next(it, None)
            if r is None:
                return
            if r.ok is not None:
                yield Reply(str(r.ok.key_expr), r.ok.payload.to_bytes())

    def query(self, selector: str, *, payload: bytes | None = None,
              timeout: float = 1.0) -> list[Reply]:
        """:meth:`replies`, all of them: waits the whole ``timeout`` unless every
        queryable has answered; returns the successful replies (may be empty)."""
        return list(self.replies(selector, payload=payload, timeout=timeout))

    def close(self) -> None:
        """Close the session (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            with translating():
                self._z.close()
        except TransportError:
            pass  # closing twice from Zenoh's side is not an error for the caller
