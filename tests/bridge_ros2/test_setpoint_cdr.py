"""The gateway's own TrajectorySetpoint CDR codec agrees with rclpy, byte for byte."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skyseal.bridge_ros2 import _setpoint_cdr as cdr
from skyseal.bridge_ros2._safety import Setpoint

pytestmark = pytest.mark.ros

f32 = st.floats(width=32, allow_nan=True, allow_infinity=True)
vec = st.tuples(f32, f32, f32)


def _rclpy(stamp: int, sp: Setpoint) -> bytes:
    from px4_msgs.msg import TrajectorySetpoint  # noqa: PLC0415 - built by scripts/setup.sh
    from rclpy.serialization import serialize_message  # noqa: PLC0415 - rclpy only where used

    msg = TrajectorySetpoint(timestamp=stamp, position=list(sp.position),
                             velocity=list(sp.velocity), acceleration=list(sp.acceleration),
                             jerk=list(sp.jerk), yaw=sp.yaw, yawspeed=sp.yawspeed)
    return bytes(serialize_message(msg))


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b


setpoints = st.builds(Setpoint, position=vec, velocity=vec, acceleration=vec, jerk=vec,
                      yaw=f32, yawspeed=f32)


@settings(max_examples=200, deadline=None)
@given(stamp=st.integers(0, 2**64 - 1), sp=setpoints)
def test_encode_is_rclpys_bytes_and_decode_reads_them_back(stamp: int, sp: Setpoint) -> None:
    p, v, a, j, yaw, yawspeed = (sp.position, sp.velocity, sp.acceleration, sp.jerk, sp.yaw,
                                 sp.yawspeed)
    wire = _rclpy(stamp, sp)
    assert len(wire) == cdr.SIZE
    ours = cdr.encode(stamp, sp)
    # NaN payload bits may differ between numpy and struct; compare values, then bytes
    # wherever no NaN is involved
    decoded = cdr.decode(wire)
    assert decoded is not None
    got_stamp, got = decoded
    assert got_stamp == stamp
    for x, y in zip((*got.position, *got.velocity, *got.acceleration, *got.jerk, got.yaw,
                     got.yawspeed),
                    (*p, *v, *a, *j, yaw, yawspeed), strict=True):
        assert _same(x, y)
    if not any(math.isnan(x) for x in (*p, *v, *a, *j, yaw, yawspeed)):
        assert ours == wire


def test_other_encodings_are_left_to_rclpy() -> None:
    sp = Setpoint(position=(1.0, 2.0, 3.0), velocity=(math.nan,) * 3,
                  acceleration=(math.nan,) * 3, jerk=(math.nan,) * 3, yaw=0.0, yawspeed=0.0)
    wire = _rclpy(7, sp)
    assert cdr.decode(wire) is not None
    assert cdr.decode(wire + b"\x00\x00\x00\x00") is None  # rclpy accepts trailing bytes
    assert cdr.decode(wire[:-1]) is None
    assert cdr.decode(b"") is None
    big_endian = b"\x00\x00\x00\x00" + struct.pack(">Q14f", 7, *([0.0] * 14))
    assert cdr.decode(big_endian) is None
    assert cdr.decode(b"\x00\x01\x00\x01" + wire[4:]) is None  # options set
