"""Helpers for the gateway tests (no tests here): fleets, Zenoh on loopback, ROS stand-ins.

- Zenoh: sessions on ``tcp/127.0.0.1:<free port>``, multicast scouting off.
- ROS 2: every rig has its own DDS domain, DDS on this host only (the skyseal
  Fast DDS profile, :func:`skyseal.flight.confine_dds`, before each context is
  initialised). Domains are drawn at random: other test processes on this
  machine may use some, so every check looks for values the test itself put
  in a message (markers), never for "any message".
- :class:`Px4Side` stands in for PX4's uXRCE-DDS client: it reads ``/fmu/in/*``
  with PX4's reader QoS and writes ``/fmu/out/*`` with PX4's writer QoS.
"""

from __future__ import annotations

import math
import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import pytest
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from skyseal.bridge_ros2 import from_data, message_type
from skyseal.flight import confine_dds
from skyseal.lab import on_free_port
from skyseal.transport import Session, SessionConfig

GRANTS = """
[[grant]]
role = "gcs"
publish = ["fleet/*/cmd/**", "@skyseal/alerts/${name}", "@skyseal/metrics/${name}"]
subscribe = ["fleet/*/telemetry/**", "@skyseal/alerts/**", "@skyseal/metrics/**"]

[[grant]]
role = "uav"
publish = ["fleet/${name}/telemetry/**", "@skyseal/alerts/${name}", "@skyseal/metrics/${name}",
           "@skyseal/alerts/${name}/gateway", "@skyseal/metrics/${name}/gateway"]
subscribe = ["fleet/${name}/cmd/**"]

[[grant]]
role = "rogue"
subscribe = ["fleet/${name}/**"]
"""
"""gcs commands UAVs and reads telemetry; a UAV takes its own commands and reports;
a rogue is a valid fleet member with no publish grant at all."""

SETPOINT = "px4_msgs/msg/TrajectorySetpoint"
COMMAND = "px4_msgs/msg/VehicleCommand"
OFFBOARD = "px4_msgs/msg/OffboardControlMode"
ODOMETRY = "px4_msgs/msg/VehicleOdometry"
STATUS = "px4_msgs/msg/VehicleStatus"

PX4_IN_READER_QOS = QoSProfile(  # type: ignore[no-untyped-call]  # rclpy's __init__ is untyped
    history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE)
"""What PX4 v1.16's uXRCE-DDS client reads /fmu/in/* with."""
PX4_OUT_WRITER_QOS = QoSProfile(  # type: ignore[no-untyped-call]  # rclpy is untyped
    history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.TRANSIENT_LOCAL)
"""What PX4 v1.16's uXRCE-DDS client writes /fmu/out/* with."""

DEADLINE_S = 15.0
NAN = math.nan


def domain_id() -> int:
    """A DDS domain id (Fast DDS: 0..232), avoiding 0 which ROS tools default to."""
    return random.SystemRandom().randint(1, 232)


def ros_env(mp: pytest.MonkeyPatch, log_dir: str) -> None:
    """DDS on this host only (the skyseal profile), Fast DDS, ROS logs in the test's temp dir.

    ``confine_dds`` changes ``os.environ`` for the whole process: Fast DDS reads the
    profile once, at the process's first participant, so it must stay named.
    """
    mp.delenv("ROS_DOMAIN_ID", raising=False)
    mp.setenv("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    confine_dds()
    mp.setenv("ROS_LOG_DIR", log_dir)


def ros_context(domain: int) -> Context:
    ctx = Context()
    ctx.init(args=[], initialize_logging=False, domain_id=domain)
    return ctx


def wait_for(predicate: Callable[[], object], timeout: float = DEADLINE_S,
             interval: float = 0.005) -> bool:
    """Poll ``predicate`` until true or the deadline; returns its last truth."""
    deadline = time.monotonic() + timeout
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return bool(predicate())
        time.sleep(interval)


def keep_sending(send: Callable[[], object], done: Callable[[], object], *,
                 timeout: float = DEADLINE_S, interval: float = 0.02) -> bool:
    """Call ``send`` every ``interval`` until ``done()`` or the deadline.

    Best-effort DDS and Zenoh drop what is sent before routes and readers
    match, as for any stream of setpoints; a stream is what we send.
    """
    deadline = time.monotonic() + timeout
    if done():
        return True
    while time.monotonic() < deadline:
        send()
        if wait_for(done, timeout=interval, interval=0.002):
            return True
    return False


def listener(sessions: list[Session]) -> tuple[Session, str]:
    """A peer session listening on a free loopback port, and its endpoint."""
    s, endpoint = on_free_port(lambda e: Session(SessionConfig(
        mode="peer", listen=(e,), zenoh={"scouting/delay": 0})))
    sessions.append(s)
    return s, endpoint


def connector(sessions: list[Session], endpoint: str) -> Session:
    s = Session(SessionConfig(mode="peer", connect=(endpoint,), zenoh={"scouting/delay": 0}))
    sessions.append(s)
    return s


def setpoint_cdr(**fields: Any) -> bytes:
    """CDR of a TrajectorySetpoint; unset vectors are NaN (uncontrolled), timestamp 0."""
    data: dict[str, Any] = {"position": [NAN] * 3, "velocity": [NAN] * 3,
                            "acceleration": [NAN] * 3, "jerk": [NAN] * 3, "yaw": NAN,
                            "yawspeed": NAN}
    data.update(fields)
    t = message_type(SETPOINT)
    return t.serialize(from_data(t, data))


def command_cdr(command: int, *, marker: float, **fields: Any) -> bytes:
    t = message_type(COMMAND)
    return t.serialize(from_data(t, {"command": command, "param1": marker,
                                     "target_system": 1, "target_component": 1, **fields}))


@dataclass
class Px4Side:
    """A PX4 stand-in on one rclpy context: records what arrives on /fmu/in/*."""

    context: Context
    node: Node = field(init=False)
    received: dict[str, list[tuple[float, Any]]] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None
    _executor: SingleThreadedExecutor | None = None

    def __post_init__(self) -> None:
        self.node = Node("px4_standin", context=self.context, use_global_arguments=False,
                         start_parameter_services=False, enable_rosout=False)

    def listen(self, topic: str, type_name: str) -> None:
        self.received.setdefault(topic, [])

        def on_msg(msg: Any) -> None:
            with self._lock:
                self.received[topic].append((time.monotonic(), msg))

        self.node.create_subscription(message_type(type_name).cls, topic, on_msg,
                                      PX4_IN_READER_QOS)

    def writer(self, topic: str, type_name: str) -> Any:
        return self.node.create_publisher(message_type(type_name).cls, topic,
                                          PX4_OUT_WRITER_QOS)

    def start(self) -> None:
        self._executor = SingleThreadedExecutor(context=self.context)
        self._executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, name="px4-standin", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        assert self._executor is not None
        while not self._stop.is_set():
            self._executor.spin_once(timeout_sec=0.05)

    def messages(self, topic: str) -> list[tuple[float, Any]]:
        with self._lock:
            return list(self.received[topic])

    def with_yaw(self, topic: str, yaw: float) -> list[Any]:
        """Messages on ``topic`` whose yaw is ``yaw`` (a test's marker)."""
        return [m for _, m in self.messages(topic) if float(m.yaw) == yaw]

    def with_param1(self, topic: str, value: float) -> list[Any]:
        return [m for _, m in self.messages(topic) if float(m.param1) == value]

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)
        if self._executor is not None:
            self._executor.shutdown()
        self.node.destroy_node()  # type: ignore[no-untyped-call]  # rclpy is untyped


class Markers:
    """Distinct float32-exact marker values (multiples of 1/64 in -3..3, a valid yaw)."""

    def __init__(self) -> None:
        self._next = -3.0

    def __call__(self) -> float:
        self._next += 1 / 64
        assert self._next < 3.0, "out of markers"
        return self._next
