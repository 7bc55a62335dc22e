"""ROS message types by name: content types with type hashes, strict YAML-style filling."""

from __future__ import annotations

import math

import pytest

from skyseal.bridge_ros2 import MessageError, from_data, message_type, to_data

pytestmark = pytest.mark.ros


def test_content_type_binds_the_type_hash() -> None:
    t = message_type("px4_msgs/msg/TrajectorySetpoint")
    assert t.content_type.startswith("ros2:px4_msgs/msg/TrajectorySetpoint;RIHS01_")
    assert len(t.content_type.split(";")[1]) == len("RIHS01_") + 64
    other = message_type("px4_msgs/msg/VehicleCommand")
    assert other.content_type != t.content_type


def test_round_trip_with_nan() -> None:
    t = message_type("px4_msgs/msg/TrajectorySetpoint")
    msg = from_data(t, {"position": [1, 2, -3], "velocity": [math.nan] * 3, "yaw": 0.5})
    cdr = t.serialize(msg)
    assert len(cdr) == 68
    back = to_data(t.deserialize(cdr))
    assert back["position"] == [1.0, 2.0, -3.0]
    assert all(math.isnan(v) for v in back["velocity"])  # type: ignore[attr-defined]  # to_data gives a list for arrays
    assert back["yaw"] == pytest.approx(0.5)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"posit": [0, 0, 0]}, "no such field"),
        ({"position": [0, 0]}, "expected 3 items"),
        ({"yaw": "up"}, "expected a number"),
        ({"timestamp": -1}, "out of range"),
        ({"timestamp": 1.5}, "expected an integer"),
        ({"position": 3}, "expected a list"),
    ],
)
def test_strict_filling(data: dict[str, object], message: str) -> None:
    with pytest.raises(MessageError, match=message):
        from_data(message_type("px4_msgs/msg/TrajectorySetpoint"), data)


@pytest.mark.parametrize("name", ["px4_msgs/TrajectorySetpoint", "nope/msg/X",
                                  "px4_msgs/msg/NoSuchThing", "../msg/X"])
def test_bad_type_names(name: str) -> None:
    with pytest.raises(MessageError):
        message_type(name)


def test_garbage_cdr_is_a_message_error() -> None:
    t = message_type("px4_msgs/msg/VehicleCommand")
    with pytest.raises(MessageError):
        t.deserialize(b"\x00\x01")
