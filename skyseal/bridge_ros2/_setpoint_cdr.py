"""TrajectorySetpoint in CDR without rclpy: the gateway's per-setpoint fast path.

A ``px4_msgs/msg/TrajectorySetpoint`` has a fixed layout: ``uint64 timestamp``
then fourteen ``float32`` (position[3], velocity[3], acceleration[3], jerk[3],
yaw, yawspeed). rclpy serializes it as XCDR1 little-endian: the 4-byte
encapsulation header ``00 01 00 00``, the timestamp at offset 4 (8-aligned
after the header), the floats from offset 12: 68 bytes in all, no padding.

:func:`decode` reads exactly that encoding and returns ``None`` for anything
else (big-endian, trailing bytes, another length), so the caller falls back
to rclpy's general deserializer, which decides what is malformed. Every
float32 bit pattern is a float, so nothing else can be wrong with 68 bytes
under this header; the safety filter then judges the values (NaN, inf).
"""

from __future__ import annotations

import struct
from typing import Final

from skyseal.bridge_ros2._safety import Setpoint

__all__ = ["HEADER", "LAYOUT", "SIZE", "decode", "encode"]

LAYOUT: Final = struct.Struct("<4sQ14f")
"""The encapsulation header, the timestamp, the fourteen floats."""
HEADER: Final = b"\x00\x01\x00\x00"  # CDR_LE, no options
SIZE: Final = LAYOUT.size  # 68


def decode(data: bytes) -> tuple[int, Setpoint] | None:
    """``(timestamp_us, setpoint)`` from rclpy's 68-byte CDR, or ``None`` for another encoding."""
    if len(data) != SIZE:
        return None
    header, stamp, *f = LAYOUT.unpack(data)
    if header != HEADER:
        return None
    return stamp, Setpoint(position=(f[0], f[1], f[2]), velocity=(f[3], f[4], f[5]),
                           acceleration=(f[6], f[7], f[8]), jerk=(f[9], f[10], f[11]),
                           yaw=f[12], yawspeed=f[13])


def encode(timestamp_us: int, sp: Setpoint) -> bytes:
    """The 68-byte CDR rclpy would produce for this setpoint (values rounded to float32)."""
    return LAYOUT.pack(HEADER, timestamp_us, *sp.position, *sp.velocity, *sp.acceleration,
                        *sp.jerk, sp.yaw, sp.yawspeed)
