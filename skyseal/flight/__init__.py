"""The vehicle side: a simulated multirotor that honours PX4's offboard contract.

:class:`Multirotor` (pure Python, injected time, no I/O) is the vehicle model and
PX4-like mode logic that every face drives. :class:`SimVehicle` puts it on PX4's
ROS 2 px4_msgs topics; it and :class:`Px4Topics` are imported on first use, so
``import skyseal.flight`` alone does not load rclpy. :class:`MavlinkVehicle` is the
same vehicle's MAVLink face and :class:`MavlinkSetpointSink` a signed MAVLink 2
link for autopilots reached over MAVLink (docs/mavlink.md); pymavlink also loads
on first use. :func:`confine_dds` keeps every DDS participant of the process on
this host (the gateway's too; docs/gateway.md). See ``docs/flight.md``.

Errors are in :mod:`skyseal.flight.errors` (re-exported here; importing them
loads neither rclpy nor pymavlink).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from skyseal.flight._dds import (
    confine_dds,
    confinement_check,
    profile_xml,
    write_profile,
)
from skyseal.flight._model import (
    Ack,
    ArmingState,
    CommandResult,
    DisarmReason,
    Multirotor,
    NavState,
    OffboardLossAction,
    VehicleParams,
    VehicleState,
    nav_state_for_custom_mode,
    px4_custom_mode,
)
from skyseal.flight.errors import (
    DdsConfinementError,
    MavlinkConfigError,
    MavlinkError,
    NoAckError,
)

if TYPE_CHECKING:
    from skyseal.flight._mavlink_common import MavResult
    from skyseal.flight._mavlink_face import FACE_COUNTERS, MavlinkVehicle
    from skyseal.flight._mavlink_sink import SINK_COUNTERS, MavlinkSetpointSink
    from skyseal.flight._ros_vehicle import Px4Topics, SimVehicle

__all__ = [
    "FACE_COUNTERS",
    "SINK_COUNTERS",
    "Ack",
    "ArmingState",
    "CommandResult",
    "DdsConfinementError",
    "DisarmReason",
    "MavResult",
    "MavlinkConfigError",
    "MavlinkError",
    "MavlinkSetpointSink",
    "MavlinkVehicle",
    "Multirotor",
    "NavState",
    "NoAckError",
    "OffboardLossAction",
    "Px4Topics",
    "SimVehicle",
    "VehicleParams",
    "VehicleState",
    "confine_dds",
    "confinement_check",
    "nav_state_for_custom_mode",
    "profile_xml",
    "px4_custom_mode",
    "write_profile",
]

_LAZY = {
    "Px4Topics": "_ros_vehicle",
    "SimVehicle": "_ros_vehicle",
    "MavlinkVehicle": "_mavlink_face",
    "FACE_COUNTERS": "_mavlink_face",
    "MavlinkSetpointSink": "_mavlink_sink",
    "SINK_COUNTERS": "_mavlink_sink",
    "MavResult": "_mavlink_common",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is not None:  # rclpy / pymavlink load only when asked
        import importlib  # noqa: PLC0415

        return getattr(importlib.import_module(f"skyseal.flight.{module}"), name)
    raise AttributeError(f"module 'skyseal.flight' has no attribute {name!r}")
