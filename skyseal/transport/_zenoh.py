"""The one place that imports :mod:`zenoh` and translates its exceptions.

Everything Zenoh-typed (``Any`` from the extension module) stays inside this
adapter and :mod:`skyseal.transport._session`.

A failure to open a session is one line that names the endpoint, says what
went wrong and what to check, without Zenoh's Rust source locations:

- a listen endpoint Zenoh cannot open: the port is in use, the address is not
  this host's, a ``tls/``/``quic/`` listener has no certificate and key;
- a connect endpoint no link reached: Zenoh says only "Unable to connect to
  any of [...]", so each endpoint is looked at here: its form, whether a
  ``tls/``/``quic/`` endpoint has TLS configured, and (``tcp/``, ``tls/``)
  one plain TCP connection attempt of at most :data:`PROBE_TIMEOUT` seconds,
  which tells "nothing is listening there" from "something answered but the
  link was refused" (TLS or Zenoh handshake);
- a malformed endpoint (unknown protocol, no port, a port out of range).
"""

from __future__ import annotations

import contextlib
import re
import socket
from collections.abc import Iterator, Sequence
from typing import Final

import zenoh

from skyseal.transport.errors import (
    ClosedError,
    ConnectError,
    TransportConfigError,
    TransportError,
)

__all__ = ["PROBE_TIMEOUT", "endpoint_problem", "explain_connect", "translate", "translating",
           "zenoh"]

_CONNECT = ("Unable to connect", "Timeout", "No peer specified", "Address already in use",
            "Can not create a new TCP listener")
_CLOSED = ("session closed", "Undeclared", "closed")
_CONFIG = ("Invalid Key Expr", "unknown key", "unknown variant", "Json5", "invalid socket",
           "forbidden", "canon-form", "may only be preceded", "Missing TLS", "Invalid TLS",
           "not supported", "No such file", "does not exist", "does not intersect",
           "Access control")

PROBE_TIMEOUT: Final = 1.0
"""Seconds the one TCP connection attempt behind a failed ``tcp/``/``tls/`` connect may take."""

_PROTOCOLS: Final = ("tcp", "tls", "quic", "udp", "ws", "unixsock-stream", "unixpipe", "serial",
                     "vsock")
"""Endpoint protocols Zenoh knows (skyseal uses tcp/, tls/ and quic/)."""
_HOST_PORT: Final = frozenset({"tcp", "tls", "quic", "udp", "ws"})
_TLS: Final = ("tls", "quic")

_SOURCE_REF = re.compile(r"\s*\bat /\S+\.rs:\d+\.?")  # Zenoh appends its build's source paths
_OS_ERROR = re.compile(r"\s*\(os error \d+\)")
_UNABLE = re.compile(r"Unable to connect to any of \[(.*)\]")
_SINGLE = re.compile(r"Single\(([^)]*)\)")
_LISTENER = re.compile(r"(?:Can not|Cannot) create a new (\w+) listener (?:bound to |on )"
                       r"(\S+?)[.:]? (.*)")
_BAD_ENDPOINT = ("invalid socket address", "invalid port value", "failed to lookup address",
                 "Unicast not supported")
_LISTEN_REASONS: Final = (
    ("Address already in use", "the port is in use (another router or skyseal process? "
                               "pick a free port)"),
    ("Cannot assign requested address", "the address is not one of this host's"),
    ("Permission denied", "permission denied (a port below 1024 needs privileges)"),
    ("Missing TLS", "no TLS certificate and private key configured (a tls/ or quic/ listener "
                    "needs both: a session's [tls] certificate and private_key)"),
)
_NOTHING_THERE: Final = "nothing is listening there (is the router running? is this its address?)"


def _plain(text: str) -> str:
    """Zenoh's message on one line, without its Rust source locations and OS error numbers."""
    text = _OS_ERROR.sub("", _SOURCE_REF.sub("", text))
    return " ".join(text.split()).rstrip("!. ")


def endpoint_problem(endpoint: str) -> str | None:
    """What is wrong with the form of ``endpoint`` (``None``: nothing this check sees)."""
    proto, sep, rest = endpoint.partition("/")
    if not sep or not rest:
        return "not of the form protocol/address, e.g. tcp/127.0.0.1:7447"
    if proto not in _PROTOCOLS:
        return f"unknown protocol {proto!r} (use tcp/, tls/ or quic/)"
    if proto not in _HOST_PORT:
        return None
    addr = re.split(r"[?#]", rest, maxsplit=1)[0]
    host, colon, port = addr.rpartition(":")
    if not colon or not host or (host.startswith("[") and not host.endswith("]")):
        return "no port: give host:port, e.g. 127.0.0.1:7447"
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        return f"{port!r} is not a port (0 to 65535)"
    return None


def _host_port(endpoint: str) -> tuple[str, int]:
    addr = re.split(r"[?#]", endpoint.partition("/")[2], maxsplit=1)[0]
    host, _, port = addr.rpartition(":")
    return host.strip("[]"), int(port)


def _probe(endpoint: str) -> str | None:
    """One TCP connection attempt: why nothing answered, or ``None`` if something did."""
    host, port = _host_port(endpoint)
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError):
        return f"cannot resolve host {host!r} (check the address)"
    family, kind, proto, _, addr = infos[0]
    with socket.socket(family, kind, proto) as s:
        s.settimeout(PROBE_TIMEOUT)
        try:
            s.connect(addr)
        except ConnectionRefusedError:
            return _NOTHING_THERE
        except TimeoutError:
            return (f"no answer within {PROBE_TIMEOUT:g} s (is the host up and this its address? "
                    "a firewall?)")
        except OSError as exc:
            return f"{(exc.strerror or type(exc).__name__).lower()} (check the address)"
    return None


_ANSWERED: Final = {
    "tls": ("something listens there but the TLS link was refused (is [tls] root_ca the "
            "router's authority, the certificate this node's link certificate, the endpoint "
            "host the name in the router's certificate? or is it a tcp/ port?)"),
    "tcp": ("something listens there but no Zenoh link was made (a tls/ port? a router that "
            "refused this session?)"),
}
"""Why a probed endpoint failed although its TCP port accepted a connection."""
_UNPROBED: Final = {
    "quic": ("no QUIC link could be opened (is a router listening on quic/ there, and is "
             "[tls] root_ca its authority and the certificate this node's?)"),
}


def _connect_reason(endpoint: str, *, tls: bool | None) -> str:
    proto = endpoint.partition("/")[0]
    problem = endpoint_problem(endpoint)
    if problem is None and proto in _TLS and tls is False:
        problem = ("no TLS configured: a tls/ or quic/ endpoint needs the session's [tls] "
                   "root_ca, certificate and private_key")
    if problem is None and proto in _ANSWERED:
        problem = _probe(endpoint) or _ANSWERED[proto]
    return problem or _UNPROBED.get(
        proto, "no link could be opened (is the router running? is this its address?)")


def explain_connect(endpoints: Sequence[str], *, tls: bool | None = None) -> str:
    """One line: why no link to any of ``endpoints`` could be opened.

    Args:
        endpoints: the connect endpoints Zenoh gave up on.
        tls: whether the session has TLS material (``None``: unknown, not judged).

    Returns:
        ``cannot connect to EP: REASON`` (several endpoints: each with its reason).
    """
    reasons = [(ep, _connect_reason(ep, tls=tls)) for ep in endpoints]
    if len(reasons) == 1:
        return f"cannot connect to {reasons[0][0]}: {reasons[0][1]}"
    if not reasons:
        return "cannot connect: no connect endpoint"
    return "cannot connect to any of " + "; ".join(f"{ep}: {why}" for ep, why in reasons)


def _listen_error(text: str, endpoints: Sequence[str]) -> TransportError | None:
    """The error for a listen endpoint Zenoh could not open, or ``None``."""
    m = _LISTENER.search(text)
    if m is None:
        return None
    proto, where, why = m.group(1).lower(), m.group(2), m.group(3)
    endpoint = where if "/" in where else f"{proto}/{where}"
    # Zenoh may print the address it resolved: name the endpoint as the user wrote it
    endpoint = next((ep for ep in endpoints if ep == endpoint), None) or next(
        (ep for ep in endpoints if ep.startswith(f"{proto}/")
         and ep.endswith(":" + where.rpartition(":")[2])), endpoint)
    why = why.strip("[] ")
    for needle, reason in _LISTEN_REASONS:
        if needle in why:
            why = reason
            break
    cls = TransportConfigError if "TLS" in why else ConnectError
    return cls(f"cannot listen on {endpoint}: {why}")


def _endpoint_error(text: str, endpoints: Sequence[str]) -> TransportConfigError | None:
    if not any(k in text for k in _BAD_ENDPOINT):
        return None
    for ep in endpoints:
        problem = endpoint_problem(ep)
        if problem is not None:
            return TransportConfigError(f"bad endpoint {ep}: {problem}")
    if "failed to lookup address" in text:
        hosts = [ep for ep in endpoints if ep.partition("/")[0] in _HOST_PORT]
        return TransportConfigError(f"cannot resolve the host of {' or '.join(hosts) or 'an'} "
                                    "endpoint (check the address)")
    return TransportConfigError(f"bad endpoint: {text}")


def translate(exc: BaseException, *, endpoints: Sequence[str] = (),
              tls: bool | None = None) -> TransportError:
    """The skyseal error for an exception raised by Zenoh.

    Args:
        exc: what Zenoh raised.
        endpoints: the session's listen and connect endpoints, when opening one (names
            the endpoint a message of Zenoh's does not).
        tls: whether that session has TLS material (``None``: unknown).
    """
    text = _plain(str(exc))
    if isinstance(exc, TypeError | ValueError):
        return TransportConfigError(f"zenoh: {text}")
    unable = _UNABLE.search(text)
    known = (ConnectError(explain_connect(_SINGLE.findall(unable.group(1)), tls=tls))
             if unable is not None else
             _listen_error(text, endpoints) or _endpoint_error(text, endpoints))
    if known is not None:
        return known
    for needles, cls in ((_CONNECT, ConnectError), (_CLOSED, ClosedError),
                         (_CONFIG, TransportConfigError)):
        if any(k in text for k in needles):
            return cls(f"zenoh: {text}")
    return TransportError(f"zenoh: {text}")


@contextlib.contextmanager
def translating(*, endpoints: Sequence[str] = (), tls: bool | None = None) -> Iterator[None]:
    """Run a block of Zenoh calls; re-raise anything Zenoh raised as a :class:`TransportError`.

    ``endpoints`` and ``tls`` are :func:`translate`'s, for the block that opens a session.
    """
    try:
        yield
    except (zenoh.ZError, TypeError, ValueError) as exc:
        raise translate(exc, endpoints=endpoints, tls=tls) from exc
