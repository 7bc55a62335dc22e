"""Loopback ports and endpoints for throwaway links (tests, benches, the demo).

A port found free is free only a moment ago: another process may take it
before the caller binds it. :func:`on_free_port` retries for callers that can
see the clash (a Zenoh listener that fails to bind); the others live with the
small window, as every test rig on a shared machine does.
"""

from __future__ import annotations

import socket
from collections.abc import Callable
from typing import Final, TypeVar

__all__ = ["LOOPBACK", "free_port", "on_free_port"]

LOOPBACK: Final = "127.0.0.1"
"""The only address the harness listens on."""

_T = TypeVar("_T")


def free_port(*, udp: bool = False, host: str = LOOPBACK) -> int:
    """A TCP (or, with ``udp``, UDP) port on ``host`` that was free a moment ago.

    Args:
        udp: a UDP port instead of a TCP one.
        host: the address to probe, loopback by default.

    Returns:
        The port number the kernel handed out for a bind to port 0.
    """
    kind = socket.SOCK_DGRAM if udp else socket.SOCK_STREAM
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def on_free_port(open_at: Callable[[str], _T], *, protocol: str = "tcp",
                 tries: int = 5) -> tuple[_T, str]:
    """Open something listening on ``<protocol>/127.0.0.1:<free port>``, retrying a clash.

    Args:
        open_at: called with the endpoint (``"tcp/127.0.0.1:40123"``); it raises
            :class:`skyseal.transport.ConnectError` when the port was taken in between.
        protocol: the Zenoh endpoint protocol (``tcp``, ``tls``, ``udp``, ``quic``).
        tries: how many ports to try.

    Returns:
        What ``open_at`` returned, and the endpoint it listens on.

    Raises:
        AssertionError: no port worked in ``tries`` attempts (a test rig's failure).
    """
    from skyseal.transport import ConnectError  # noqa: PLC0415 - keep this module light

    udp = protocol in ("udp", "quic")
    for _ in range(tries):
        endpoint = f"{protocol}/{LOOPBACK}:{free_port(udp=udp)}"
        try:
            return open_at(endpoint), endpoint
        except ConnectError:  # the port was taken in between: try another
            continue
    raise AssertionError("no free port")
