"""A Zenoh router inside this process (there is no ``zenohd`` on PyPI; ``zenoh.open``
with ``mode: "router"`` is a full router: routing, TLS, access control).

Build one from a Zenoh JSON5 file (what ``skyseal keys zenoh-config`` writes
as ``router.json5``) or from a :class:`SessionConfig` with ``mode="router"``::

    with Router.from_file("zenoh/router.json5") as router:
        print(router.endpoints, router.zid)
        ...

As a process, until SIGINT or SIGTERM: ``skyseal router --config
zenoh/router.json5`` (also ``python -m skyseal.cli._router --config ...``),
which is :func:`run_router` around this class.

Access control applies to the links of remote sessions only, never to the
router's own in-process session (Zenoh's rule), so this module declares
nothing on it.
"""

from __future__ import annotations

import contextlib
import json
import re
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any

from skyseal.transport._config import SessionConfig, endpoint_host
from skyseal.transport._session import _init_log
from skyseal.transport._zenoh import translating, zenoh
from skyseal.transport.errors import TransportConfigError, TransportError

__all__ = ["Router", "run_router"]

_SOURCE_REF = re.compile(r"\s+at /\S+\.rs:\d+\.?")  # Zenoh appends its build's source paths
_KEY_PATHS = ("transport/link/tls/listen_private_key", "transport/link/tls/connect_private_key")


def _one_line(exc: BaseException) -> str:
    return " ".join(_SOURCE_REF.sub("", str(exc)).split())


def _get(conf: Any, key: str) -> object:  # conf: zenoh.Config
    with translating():
        text = conf.get_json(key)
    return json.loads(text)


def _endpoints(conf: Any) -> tuple[str, ...]:  # conf: zenoh.Config
    value = _get(conf, "listen/endpoints")
    if isinstance(value, dict):  # per-mode form: {"router": [...], "peer": [...]}
        value = value.get("router", [])
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise TransportConfigError("listen/endpoints must be a list of endpoints")
    return tuple(value)


def _check_key_files(conf: Any, source: str) -> None:  # conf: zenoh.Config
    from skyseal.keyring._files import read_private  # noqa: PLC0415 - only for TLS configs
    from skyseal.keyring.errors import KeystoreError  # noqa: PLC0415 - only for TLS configs

    for key in _KEY_PATHS:
        value = _get(conf, key)
        if isinstance(value, str) and value:
            try:
                read_private(Path(value), what="TLS private key")
            except KeystoreError as exc:
                raise TransportConfigError(f"{source}: {key}: {exc}") from None


def _weaknesses(conf: Any, endpoints: tuple[str, ...]) -> tuple[str, ...]:  # zenoh.Config
    """What a router configuration leaves open, one short phrase each (empty: hardened)."""
    out = [f"{ep} has no TLS" for ep in endpoints
           if endpoint_host(ep)[0] not in ("tls", "quic")]
    if _get(conf, "access_control/enabled") is not True:
        out.append("no access control")
    if _get(conf, "adminspace/enabled") is True:
        out.append("the admin space is on")
    if _get(conf, "scouting/multicast/enabled") is True:
        out.append("multicast scouting is on")
    return tuple(out)


class Router:
    """A running Zenoh router. A context manager; :meth:`close` stops it.

    ``warnings`` lists what its configuration leaves open (plain endpoints, no
    access control, admin space or multicast scouting on); :func:`run_router`
    prints them as one line.

    Raises:
        TransportConfigError: a bad configuration (the file, a TLS file, the ACL).
        ConnectError: a listen endpoint cannot be opened (e.g. the port is busy).
    """

    __slots__ = ("_closed", "_z", "endpoints", "source", "warnings")

    def __init__(self, conf: Any, *, source: str) -> None:  # conf: zenoh.Config
        """Open a router from a ``zenoh.Config`` (use :meth:`from_file` or :meth:`from_config`)."""
        mode = _get(conf, "mode")
        if mode is None:
            with translating():
                conf.insert_json5("mode", '"router"')
        elif mode != "router":
            raise TransportConfigError(
                f"{source}: mode is {mode!r}; a router configuration needs mode \"router\""
            )
        self.source = source
        try:
            self.endpoints = _endpoints(conf)
        except TransportConfigError as exc:
            raise TransportConfigError(f"{source}: {exc}") from exc
        _check_key_files(conf, source)
        self.warnings = _weaknesses(conf, self.endpoints)
        _init_log()
        try:
            with translating(endpoints=self.endpoints):
                self._z: Any = zenoh.open(conf)
        except TransportError as exc:  # same class, one line, naming the configuration
            raise type(exc)(f"{source}: {_one_line(exc)}") from exc
        self._closed = False

    @classmethod
    def from_file(cls, path: str | Path) -> Router:
        """Open a router from a Zenoh JSON5 (or YAML) configuration file.

        Raises:
            TransportConfigError: unreadable or invalid file.
            ConnectError: a listen endpoint cannot be opened.
        """
        from skyseal.keyring import KeystoreError, KeystoreNotFoundError  # noqa: PLC0415 - the file rule
        from skyseal.keyring._files import read_public  # noqa: PLC0415 - the file rule

        p = Path(path)
        try:  # a public file (docs/keystore.md §3); zenoh then reads it by name
            read_public(p, what="router configuration")
        except KeystoreNotFoundError:
            raise TransportConfigError(f"{p}: no such configuration file") from None
        except KeystoreError as exc:
            raise TransportConfigError(str(exc)) from None
        try:
            with translating():
                conf = zenoh.Config.from_file(str(p))
        except TransportError as exc:
            raise TransportConfigError(f"{p}: {_one_line(exc)}") from exc
        return cls(conf, source=str(p))

    @classmethod
    def from_config(cls, config: SessionConfig) -> Router:
        """Open a router from a :class:`SessionConfig` whose mode is ``router``.

        Raises:
            TransportConfigError: the mode is not ``router``, or a bad value.
            ConnectError: a listen endpoint cannot be opened.
        """
        if config.mode != "router":
            raise TransportConfigError(
                f"a router configuration needs mode \"router\", not {config.mode!r}"
            )
        return cls(config.to_zenoh(), source="router")

    def __enter__(self) -> Router:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    @property
    def zid(self) -> str:
        """The router's Zenoh id."""
        with translating():
            return str(self._z.zid())

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` ran."""
        return self._closed

    def links(self) -> list[tuple[str, str | None]]:
        """``(remote locator, certificate CN or None)`` of each open link."""
        with translating():
            return [(str(link.dst), link.auth_identifier) for link in self._z.info.links()]

    def close(self) -> None:
        """Stop the router (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            with translating():
                self._z.close()
        except TransportError:
            pass  # already closed from Zenoh's side: nothing left to stop

    def __repr__(self) -> str:
        state = "closed" if self._closed else "running"
        return f"Router({self.source!r}, endpoints={list(self.endpoints)!r}, {state})"


@contextlib.contextmanager
def _stop_on_signals(stop: threading.Event | None) -> Iterator[threading.Event]:
    """Install SIGINT/SIGTERM handlers that set the event; restore the old ones on exit."""
    event = stop if stop is not None else threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        del signum, frame
        event.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield event
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def run_router(router_factory: Callable[[], Router], *, out: Callable[[str], None] = print,
               stop: threading.Event | None = None) -> int:
    """Open a router, announce it, serve until SIGINT/SIGTERM (or ``stop``), close it.

    The handlers are installed before the router opens, so a signal that comes
    right after the ready line ``skyseal router: listening on EP[, EP] (zid
    ZID)`` still stops it cleanly. Must run on the main thread.

    Returns:
        Exit status 0.

    Raises:
        TransportError: the router could not be opened.
    """
    with _stop_on_signals(stop) as event, router_factory() as router:
        where = ", ".join(router.endpoints) or "no endpoint"
        if router.warnings:
            print(f"skyseal router: warning: {'; '.join(router.warnings)}", file=sys.stderr,
                  flush=True)
        out(f"skyseal router: listening on {where} (zid {router.zid})")
        sys.stdout.flush()
        while not event.wait(0.5):
            pass
    return 0
