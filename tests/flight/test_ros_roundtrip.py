"""px4_msgs as built by scripts/setup.sh, exercised through real rclpy + Fast DDS.

Covers: the definitions are PX4 v1.16's (fingerprint) and the installed Python classes
match the .msg sources; constants and array sizes; CDR serialisation (the bytes that
skyseal carries inside envelopes); publish/subscribe with PX4's QoS between two DDS
participants and between two processes; and a fresh interpreter importing everything
with no ROS environment sourced.
"""

from __future__ import annotations

import hashlib
import math
import re
import struct
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from px4_msgs.msg import (
    OffboardControlMode,
    TrajectorySetpoint,
    VehicleCommand,
    VehicleLocalPosition,
    VehicleOdometry,
    VehicleStatus,
)
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message

pytestmark = pytest.mark.ros

REPO = Path(__file__).resolve().parents[2]
MSG_DIR = REPO / "interfaces" / "px4_msgs" / "msg"
MESSAGES: dict[str, type[Any]] = {
    cls.__name__: cls
    for cls in (
        OffboardControlMode,
        TrajectorySetpoint,
        VehicleCommand,
        VehicleLocalPosition,
        VehicleOdometry,
        VehicleStatus,
    )
}

# sha256 of each definition in PX4 v1.16 (px4_msgs tags v1.16.0..v1.16.2, commit
# 392e831c1f659429ca83902e66820d7094591410) after _normalise(): comments and blank
# lines dropped, whitespace collapsed. Covers every field and constant, in order.
PX4_V116_FINGERPRINTS = {
    "OffboardControlMode": "fe2c66bb0a7b5dad23a27259a88562dde499cab403910abd5252c100716d1cce",
    "TrajectorySetpoint": "c0efab11dc14b32592d798feb080c904aaeb7639e428c5c22f9b88e268a86cc9",
    "VehicleCommand": "81935df46cd74d95a71a61641a708c7e332e82f23aeb55f0eb64ea437f227b40",
    "VehicleLocalPosition": "53563bb9b25f5afc7f4158e15151bd67876c89d1b21c27d996ebea884bcc6ab2",
    "VehicleOdometry": "df247968c5e79ca40576b4c17e416255695c7620a919b6c37464225d15f95e98",
    "VehicleStatus": "1cee3ec3f2dee33c51d9b194003405bb76c039265d134a43b8a4a9f181039233",
}

# PX4 v1.16 uXRCE-DDS client: its readers of /fmu/in/* are best effort + volatile, its
# writers of /fmu/out/* best effort + transient local.
PX4_IN_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)
PX4_OUT_WRITER_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

DEADLINE_S = 15.0
_MSG_TYPE_TO_PY = {"float32": "float", "float64": "double", "bool": "boolean"}
_LINE = re.compile(r"^(?P<type>\w+)(?:\[(?P<size>\d+)\])? (?P<name>\w+)(?: = (?P<value>.+))?$")


def _normalise(text: str) -> list[str]:
    lines = []
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if line:
            lines.append(re.sub(r"\s*=\s*", " = ", re.sub(r"\s+", " ", line)))
    return lines


def _definition(name: str) -> list[str]:
    return _normalise((MSG_DIR / f"{name}.msg").read_text(encoding="utf-8"))


# --- definitions ----------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(PX4_V116_FINGERPRINTS))
def test_definition_is_px4_v1_16(name: str) -> None:
    text = "\n".join(_definition(name)) + "\n"
    assert hashlib.sha256(text.encode()).hexdigest() == PX4_V116_FINGERPRINTS[name]


@pytest.mark.parametrize("name", sorted(MESSAGES))
def test_installed_class_matches_msg_source(name: str) -> None:
    """Catches a stale build: fields (order, types, sizes) and constants as in the .msg."""
    cls = MESSAGES[name]
    fields: dict[str, str] = {}
    for line in _definition(name):
        m = _LINE.match(line)
        assert m, line
        py_type = _MSG_TYPE_TO_PY.get(m["type"], m["type"])
        if m["value"] is not None:
            assert getattr(cls, m["name"]) == int(m["value"]), line
        else:
            fields[m["name"]] = f"{py_type}[{m['size']}]" if m["size"] else py_type
    assert list(cls.get_fields_and_field_types().items()) == list(fields.items())


def test_well_known_constants() -> None:
    assert VehicleCommand.VEHICLE_CMD_COMPONENT_ARM_DISARM == 400
    assert VehicleCommand.VEHICLE_CMD_DO_SET_MODE == 176
    assert VehicleCommand.VEHICLE_CMD_SET_NAV_STATE == 100001
    assert VehicleCommand.ARMING_ACTION_ARM == 1
    assert VehicleStatus.NAVIGATION_STATE_OFFBOARD == 14
    assert VehicleStatus.ARMING_STATE_ARMED == 2
    assert VehicleOdometry.POSE_FRAME_NED == 1
    # v1.16 message versions; a non-zero version puts a _v<N> suffix on the DDS topic.
    assert TrajectorySetpoint.MESSAGE_VERSION == 0
    assert VehicleCommand.MESSAGE_VERSION == 0
    assert VehicleOdometry.MESSAGE_VERSION == 0
    assert VehicleLocalPosition.MESSAGE_VERSION == 0
    assert VehicleStatus.MESSAGE_VERSION == 1
    assert not hasattr(OffboardControlMode, "MESSAGE_VERSION")


def test_array_sizes() -> None:
    sp = TrajectorySetpoint()
    for field in ("position", "velocity", "acceleration", "jerk"):
        assert len(getattr(sp, field)) == 3
    odom = VehicleOdometry()
    assert len(odom.q) == 4
    assert len(odom.position_variance) == 3
    lpos = VehicleLocalPosition()
    assert len(lpos.delta_xy) == 2
    assert len(lpos.delta_vxy) == 2
    # Jazzy's Python messages check nothing on assignment unless asked to
    # (check_fields=True or ROS_PYTHON_CHECK_FIELDS=1): a short array is silently accepted.
    checked = TrajectorySetpoint(check_fields=True)
    with pytest.raises(AssertionError):
        checked.position = [1.0, 2.0]


# --- serialisation --------------------------------------------------------------------


def _setpoint(*, with_nan: bool) -> TrajectorySetpoint:
    nan = math.nan if with_nan else 0.0
    msg = TrajectorySetpoint()
    msg.timestamp = 1_234_567_890_123
    msg.position = [1.5, -2.25, -10.0]
    msg.velocity = [nan, 0.5, nan]
    msg.acceleration = [nan, nan, nan]
    msg.jerk = [0.0, 0.0, 0.125]
    msg.yaw = 0.75
    msg.yawspeed = nan
    return msg


def _assert_setpoint(got: TrajectorySetpoint, *, with_nan: bool) -> None:
    assert got.timestamp == 1_234_567_890_123
    assert list(got.position) == [1.5, -2.25, -10.0]
    assert got.velocity[1] == 0.5
    assert list(got.jerk) == [0.0, 0.0, 0.125]
    assert got.yaw == 0.75
    if with_nan:
        assert math.isnan(got.velocity[0])
        assert math.isnan(got.velocity[2])
        assert all(math.isnan(v) for v in got.acceleration)
        assert math.isnan(got.yawspeed)


def test_serialize_trajectory_setpoint_round_trips() -> None:
    msg = _setpoint(with_nan=False)
    data = serialize_message(msg)
    assert isinstance(data, bytes)
    back = deserialize_message(data, TrajectorySetpoint)
    assert back == msg
    assert serialize_message(back) == data


def test_serialized_trajectory_setpoint_is_plain_cdr_in_px4_field_order() -> None:
    data = serialize_message(_setpoint(with_nan=True))
    # 4-byte encapsulation header (CDR, little endian), then uint64 + 14 float32.
    assert data[:4] == b"\x00\x01\x00\x00"
    assert len(data) == 4 + 8 + 14 * 4
    values = struct.unpack("<Q14f", data[4:])
    assert values[0] == 1_234_567_890_123
    assert values[1:4] == (1.5, -2.25, -10.0)  # position
    assert math.isnan(values[4])  # velocity
    assert values[5] == 0.5
    assert all(math.isnan(v) for v in values[7:10])  # acceleration
    assert values[10:13] == (0.0, 0.0, 0.125)  # jerk
    assert values[13] == 0.75  # yaw
    assert math.isnan(values[14])  # yawspeed
    back = deserialize_message(data, TrajectorySetpoint)
    _assert_setpoint(back, with_nan=True)
    assert serialize_message(back) == data


def test_serialized_offboard_control_mode_layout() -> None:
    msg = OffboardControlMode(timestamp=42, position=True, direct_actuator=True)
    data = serialize_message(msg)
    # header + uint64 + 7 bools = 19 bytes, which Fast DDS pads to a multiple of 4.
    assert len(data) == 20
    assert struct.unpack_from("<Q7?", data, 4) == (
        42,
        True,
        False,
        False,
        False,
        False,
        False,
        True,
    )
    assert deserialize_message(data, OffboardControlMode) == msg


# --- publish / subscribe ----------------------------------------------------------------


@contextmanager
def _node(name: str, context: Context) -> Iterator[Node]:
    node = Node(name, context=context)
    try:
        yield node
    finally:
        node.destroy_node()


@contextmanager
def _executor(context: Context, node: Node) -> Iterator[SingleThreadedExecutor]:
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        yield executor
    finally:
        executor.shutdown()


def _spin_until(
    executor: SingleThreadedExecutor,
    done: Callable[[], bool],
    *,
    each_tick: Callable[[], None] | None = None,
    timeout: float = DEADLINE_S,
) -> bool:
    """Spin until done() or the deadline; each_tick (e.g. a publish) runs every ~20 ms."""
    deadline = time.monotonic() + timeout
    while not done():
        if time.monotonic() >= deadline:
            return False
        if each_tick is not None:
            each_tick()
        executor.spin_once(timeout_sec=0.02)
    return True


def test_trajectory_setpoint_round_trip_with_px4_qos(
    ros_context_factory: Callable[[], Context],
) -> None:
    """Publisher and subscriber are separate DDS participants on one localhost domain."""
    topic = "/fmu/in/trajectory_setpoint"
    pub_ctx, sub_ctx = ros_context_factory(), ros_context_factory()
    received: list[TrajectorySetpoint] = []
    with _node("skyseal_test_px4", sub_ctx) as px4, _node("skyseal_test_gw", pub_ctx) as gw:
        px4.create_subscription(TrajectorySetpoint, topic, received.append, PX4_IN_QOS)
        pub = gw.create_publisher(TrajectorySetpoint, topic, PX4_IN_QOS)
        sent = _setpoint(with_nan=True)
        with _executor(sub_ctx, px4) as executor:
            # Best effort + volatile: samples before matching are lost, so keep streaming
            # as a setpoint source does.
            arrived = _spin_until(
                executor, lambda: bool(received), each_tick=lambda: pub.publish(sent)
            )
        assert arrived, "no sample before the deadline"
        assert pub.get_subscription_count() == 1
    _assert_setpoint(received[0], with_nan=True)


def test_vehicle_status_out_topic_with_px4_writer_qos(
    ros_context_factory: Callable[[], Context],
) -> None:
    """PX4's /fmu/out writer QoS (transient local) is compatible with a volatile reader."""
    topic = "/fmu/out/vehicle_status_v1"  # VehicleStatus.MESSAGE_VERSION == 1 in v1.16
    px4_ctx, gw_ctx = ros_context_factory(), ros_context_factory()
    received: list[VehicleStatus] = []
    with _node("skyseal_test_px4", px4_ctx) as px4, _node("skyseal_test_gw", gw_ctx) as gw:
        pub = px4.create_publisher(VehicleStatus, topic, PX4_OUT_WRITER_QOS)
        gw.create_subscription(VehicleStatus, topic, received.append, PX4_IN_QOS)
        status = VehicleStatus(
            timestamp=99,
            arming_state=VehicleStatus.ARMING_STATE_ARMED,
            nav_state=VehicleStatus.NAVIGATION_STATE_OFFBOARD,
            pre_flight_checks_pass=True,
        )
        with _executor(gw_ctx, gw) as executor:
            arrived = _spin_until(
                executor, lambda: bool(received), each_tick=lambda: pub.publish(status)
            )
        assert arrived, "no sample before the deadline"
    got = received[0]
    assert got.nav_state == VehicleStatus.NAVIGATION_STATE_OFFBOARD
    assert got.arming_state == VehicleStatus.ARMING_STATE_ARMED
    assert got.pre_flight_checks_pass is True
    assert got.timestamp == 99


_PUBLISHER_SCRIPT = textwrap.dedent(
    """
    import math, sys, time
    from rclpy.context import Context
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from px4_msgs.msg import TrajectorySetpoint

    ctx = Context()
    ctx.init(domain_id=int(sys.argv[1]))
    node = Node("skyseal_test_remote_pub", context=ctx)
    try:
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.BEST_EFFORT,
                         durability=DurabilityPolicy.VOLATILE)
        pub = node.create_publisher(TrajectorySetpoint, "/fmu/in/trajectory_setpoint", qos)
        msg = TrajectorySetpoint(timestamp=7, yaw=-1.25, yawspeed=math.nan)
        msg.position = [math.nan, math.nan, -3.5]
        deadline = time.monotonic() + float(sys.argv[2])
        while time.monotonic() < deadline:
            pub.publish(msg)
            time.sleep(0.02)
    finally:
        node.destroy_node()
        ctx.try_shutdown()
    """
)


def test_trajectory_setpoint_round_trip_across_processes(
    ros_context: Context, ros_domain_id: int, tmp_path: Path
) -> None:
    """The setpoint source is another process, as PX4's DDS agent is on the drone."""
    received: list[TrajectorySetpoint] = []
    with _node("skyseal_test_px4", ros_context) as px4:
        px4.create_subscription(
            TrajectorySetpoint, "/fmu/in/trajectory_setpoint", received.append, PX4_IN_QOS
        )
        proc = subprocess.Popen(
            [sys.executable, "-c", _PUBLISHER_SCRIPT, str(ros_domain_id), str(DEADLINE_S)],
            cwd=tmp_path,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        try:
            with _executor(ros_context, px4) as executor:
                ok = _spin_until(executor, lambda: bool(received) or proc.poll() is not None)
        finally:
            proc.terminate()
            output, _ = proc.communicate(timeout=30)
        assert ok, "no sample before the deadline"
        assert received, f"publisher exited early ({proc.returncode}):\n{output}"
    got = received[0]
    assert got.timestamp == 7
    assert math.isnan(got.position[0])
    assert math.isnan(got.position[1])
    assert got.position[2] == -3.5
    assert got.yaw == -1.25
    assert math.isnan(got.yawspeed)


# --- installation -----------------------------------------------------------------------


def test_fresh_interpreter_needs_no_sourced_environment(tmp_path: Path, ros_domain_id: int) -> None:
    """The venv's python alone finds px4_msgs, rclpy and the RMW: no setup.bash, no env vars."""
    python = Path(sys.prefix) / "bin" / "python"
    code = textwrap.dedent(
        """
        import sys

        from px4_msgs.msg import TrajectorySetpoint, VehicleCommand
        from rclpy.context import Context
        from rclpy.node import Node
        from rclpy.serialization import serialize_message

        ctx = Context()
        ctx.init(domain_id=int(sys.argv[1]))
        node = Node("skyseal_fresh_import", context=ctx)
        try:
            pub = node.create_publisher(TrajectorySetpoint, "/fmu/in/trajectory_setpoint", 1)
            pub.publish(TrajectorySetpoint(yaw=1.0))
        finally:
            node.destroy_node()
            ctx.try_shutdown()
        print(VehicleCommand.VEHICLE_CMD_COMPONENT_ARM_DISARM,
              len(serialize_message(TrajectorySetpoint())))
        """
    )
    # Only what a login shell has, plus discovery kept off the network; HOME is a scratch
    # dir so ROS's log files land there.
    env = {
        "PATH": "/usr/bin:/bin",
        "HOME": str(tmp_path),
        "LANG": "C.UTF-8",
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
    }
    proc = subprocess.run(
        [str(python), "-c", code, str(ros_domain_id)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["400", "68"]
