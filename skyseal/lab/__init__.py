"""The harness: what skyseal's demo, benches, attack runner and tests share.

Nothing here is on the secured path of a fleet; it is the equipment around
it. It may import every skyseal package except :mod:`skyseal.cli` (which is
thin and calls into it).

- :class:`Impairment`, :class:`UdpImpairment`, :class:`TcpImpairment`,
  :func:`proxy_for`: a seeded, loopback-only link impairment proxy (loss,
  delay, jitter, reorder, duplication, blackouts) for a kernel without
  ``tc netem``; :class:`ProxyStats` / :class:`DirectionStats` count what it did.
- :mod:`skyseal.lab.errors`: :class:`LabError` and its subclasses.
"""

from skyseal.lab._impair import (
    DirectionStats,
    Impairment,
    ProxyStats,
    TcpImpairment,
    UdpImpairment,
    proxy_for,
)
from skyseal.lab.errors import ImpairmentValueError, LabError, LabValueError

__all__ = [
    "DirectionStats",
    "Impairment",
    "ImpairmentValueError",
    "LabError",
    "LabValueError",
    "ProxyStats",
    "TcpImpairment",
    "UdpImpairment",
    "proxy_for",
]
