"""The harness: what skyseal's demo, benches, attack runner and tests share.

Nothing here is on the secured path of a fleet; it is the equipment around
it. It may import every skyseal package except :mod:`skyseal.cli` (which is
thin and calls into it).

- :class:`Impairment`, :class:`UdpImpairment`, :class:`TcpImpairment`,
  :func:`proxy_for`: a seeded, loopback-only link impairment proxy (loss,
  delay, jitter, reorder, duplication, blackouts) for a kernel without
  ``tc netem``; :class:`ProxyStats` / :class:`DirectionStats` count what it did.
- :func:`free_port`, :func:`on_free_port`, :data:`LOOPBACK`: loopback ports
  and endpoints for throwaway links.
- :func:`pct`, :func:`median`, :func:`nan_to_none`: the reports' percentiles.
- :class:`Child`, :class:`ProcessGroup`, :func:`cpu_seconds`: child processes
  started, waited for (a ready line), talked to, and stopped by pid.
- :func:`keystore_fleet`, :class:`KeystoreFleet`, :func:`link_configs`: a
  throwaway fleet in a keystore and its mutual-TLS Zenoh links.
- :func:`ros_context`, :func:`ros_node`, :func:`ros_qos`, :func:`ros_env`,
  :class:`RosSpinner`: ROS 2 as the gateway makes it (DDS on this host, PX4's
  QoS), for monitors and stand-ins.
- :class:`Attackers`, :data:`ATTACKS`: every attack of the threat model, on a
  live link; :func:`run_local_demo` (with :class:`Case`, :func:`format_cases`)
  the same in one process.
- :func:`run_flight_demo` (:class:`FlightDemo`, :func:`format_flight_report`):
  the sealed flight under attack that ``skyseal demo`` runs; its baselines
  are ``python -m skyseal.lab._baseline`` (plain rclpy) and
  ``python -m skyseal.lab._plain_relay`` (a plain Zenoh → rclpy relay, also
  the gateway bench's).
- :mod:`skyseal.lab.bench`: the benchmarks behind ``skyseal bench``.
- :mod:`skyseal.lab.errors`: :class:`LabError` and its subclasses.

Only the standard-library parts are imported with the package; the others
(which load the keyring, Zenoh or rclpy) on first use.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from skyseal.lab._impair import (
    DirectionStats,
    Impairment,
    ProxyStats,
    TcpImpairment,
    UdpImpairment,
    proxy_for,
)
from skyseal.lab._net import LOOPBACK, free_port, on_free_port
from skyseal.lab._procs import Child, ProcessGroup, cpu_seconds
from skyseal.lab._stats import median, nan_to_none, pct
from skyseal.lab.errors import ImpairmentValueError, LabError, LabValueError

if TYPE_CHECKING:
    from skyseal.lab._attacks import ATTACKS, Attackers
    from skyseal.lab._fleet import KeystoreFleet, keystore_fleet, link_configs
    from skyseal.lab._flight import FlightDemo, run_flight_demo
    from skyseal.lab._flight_report import format_flight_report
    from skyseal.lab._local import Case, format_cases, run_local_demo
    from skyseal.lab._ros import RosSpinner, ros_context, ros_env, ros_node, ros_qos

__all__ = [
    "ATTACKS",
    "LOOPBACK",
    "Attackers",
    "Case",
    "Child",
    "DirectionStats",
    "FlightDemo",
    "Impairment",
    "ImpairmentValueError",
    "KeystoreFleet",
    "LabError",
    "LabValueError",
    "ProcessGroup",
    "ProxyStats",
    "RosSpinner",
    "TcpImpairment",
    "UdpImpairment",
    "cpu_seconds",
    "format_cases",
    "format_flight_report",
    "free_port",
    "keystore_fleet",
    "link_configs",
    "median",
    "nan_to_none",
    "on_free_port",
    "pct",
    "proxy_for",
    "ros_context",
    "ros_env",
    "ros_node",
    "ros_qos",
    "run_flight_demo",
    "run_local_demo",
]

_LAZY = {
    "ATTACKS": "_attacks",
    "Attackers": "_attacks",
    "KeystoreFleet": "_fleet",
    "keystore_fleet": "_fleet",
    "link_configs": "_fleet",
    "FlightDemo": "_flight",
    "run_flight_demo": "_flight",
    "format_flight_report": "_flight_report",
    "Case": "_local",
    "format_cases": "_local",
    "run_local_demo": "_local",
    "RosSpinner": "_ros",
    "ros_context": "_ros",
    "ros_env": "_ros",
    "ros_node": "_ros",
    "ros_qos": "_ros",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is not None:  # the keyring, Zenoh and rclpy load only when asked
        import importlib  # noqa: PLC0415

        return getattr(importlib.import_module(f"skyseal.lab.{module}"), name)
    raise AttributeError(f"module 'skyseal.lab' has no attribute {name!r}")
