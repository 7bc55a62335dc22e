"""The vehicle side: a simulated multirotor that honours PX4's offboard contract.

:class:`Multirotor` (pure Python, injected time, no I/O) is the vehicle model and
PX4-like mode logic that every face drives. :class:`SimVehicle` puts it on PX4's
ROS 2 px4_msgs topics; it and :class:`Px4Topics` are imported on first use, so
``import skyseal.flight`` alone does not load rclpy. See ``docs/flight.md``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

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

if TYPE_CHECKING:
    from skyseal.flight._ros_vehicle import Px4Topics, SimVehicle

__all__ = [
    "Ack",
    "ArmingState",
    "CommandResult",
    "DisarmReason",
    "Multirotor",
    "NavState",
    "OffboardLossAction",
    "Px4Topics",
    "SimVehicle",
    "VehicleParams",
    "VehicleState",
    "nav_state_for_custom_mode",
    "px4_custom_mode",
]

_ROS_NAMES = frozenset({"Px4Topics", "SimVehicle"})


def __getattr__(name: str) -> Any:
    if name in _ROS_NAMES:
        from skyseal.flight import _ros_vehicle  # noqa: PLC0415 - rclpy only when asked

        return getattr(_ros_vehicle, name)
    raise AttributeError(f"module 'skyseal.flight' has no attribute {name!r}")
