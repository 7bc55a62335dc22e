"""The processes of tests/bridge_ros2/test_dds_confinement.py other than skyseal's own.

``python dds_roles.py ROLE DOMAIN [ARGS]`` prints ``ready`` once its node exists, then
its counters as one JSON object a line, every 0.1 s, until SIGTERM:

- ``attacker``: a plain rclpy node (ROS defaults; the test adds ``ROS_STATIC_PEERS``)
  that publishes setpoints at x = 666, arm and offboard commands and offboard modes
  on ``/fmu/in/*`` and fake odometry at x = 666 on ``/fmu/out/vehicle_odometry``, and
  counts what it reads on ``/fmu/out/*``: the control's status (timestamp
  :data:`CONTROL_STAMP`) apart from anything else.
- ``control``: a plain rclpy node with ROS defaults, no skyseal profile: counts the
  attacker's setpoints and publishes a status the attacker should read.
- ``monitor``: a skyseal-confined node (:func:`skyseal.flight.confine_dds`) on the
  drone: counts the attacker's messages on ``/fmu/in/*`` and ``/fmu/out/*``, and the
  vehicle's own odometry (which proves it hears the local participants).
- ``ground ENDPOINT KEYSTORE``: the ground station ``gcs1`` (a SecureNode) reading the
  gateway's sealed odometry telemetry: all of it, and the samples at x = 666.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

from px4_msgs.msg import (
    OffboardControlMode,
    TrajectorySetpoint,
    VehicleCommand,
    VehicleOdometry,
    VehicleStatus,
)
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from skyseal.bridge_ros2 import message_type
from skyseal.flight import confine_dds
from skyseal.keyring import Keystore, PolicyAuthorizer
from skyseal.transport import NodeOptions, SecureNode, Session, SessionConfig

MARK = 666.0
"""The attacker's marker: setpoint and odometry x, command param3."""
CONTROL_STAMP = 424242
"""The timestamp of the control's VehicleStatus."""
ODOM_KE = "fleet/uav1/telemetry/vehicle_odometry"


def _run(counts: dict[str, int], stop: threading.Event, step: Callable[[], None]) -> None:
    print("ready", flush=True)
    next_print = 0.0
    while not stop.is_set():
        step()
        now = time.monotonic()
        if now >= next_print:
            next_print = now + 0.1
            print(json.dumps(counts, sort_keys=True), flush=True)
    print(json.dumps(counts, sort_keys=True), flush=True)


def _ros(role: str, domain: int, counts: dict[str, int], stop: threading.Event) -> None:
    if role == "monitor":
        confine_dds()
    ctx: Any = Context()
    ctx.init(args=[], domain_id=domain)
    node: Any = Node(f"skyseal_test_{role}", context=ctx, enable_rosout=False,
                     start_parameter_services=False)
    qin: Any = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,  # type: ignore[no-untyped-call]  # partial stubs
                          reliability=ReliabilityPolicy.BEST_EFFORT,
                          durability=DurabilityPolicy.VOLATILE)
    qout: Any = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,  # type: ignore[no-untyped-call]  # partial stubs
                           reliability=ReliabilityPolicy.BEST_EFFORT,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL)

    def count(name: str, pred: Callable[[Any], bool] = lambda _m: True) -> Callable[[Any], None]:
        counts[name] = 0

        def on_msg(msg: Any) -> None:
            if pred(msg):
                counts[name] += 1
        return on_msg

    def listen(cls: Any, topic: str, name: str, pred: Callable[[Any], bool]) -> None:
        node.create_subscription(cls, topic, count(name, pred), qin)

    def marked_x(m: Any) -> bool:
        return float(m.position[0]) == MARK

    pubs: list[tuple[Any, Any]] = []
    if role == "attacker":
        nan = float("nan")
        sp = TrajectorySetpoint(position=[MARK, MARK, -20.0], velocity=[nan] * 3,
                                acceleration=[nan] * 3, jerk=[nan] * 3, yaw=0.0, yawspeed=nan)
        odo = VehicleOdometry()
        odo.position = [MARK, MARK, -20.0]
        pubs = [
            (node.create_publisher(TrajectorySetpoint, "/fmu/in/trajectory_setpoint", qin), sp),
            (node.create_publisher(OffboardControlMode, "/fmu/in/offboard_control_mode", qin),
             OffboardControlMode(position=True, timestamp=666)),
            (node.create_publisher(VehicleOdometry, "/fmu/out/vehicle_odometry", qout), odo),
        ]
        cmd_pub = node.create_publisher(VehicleCommand, "/fmu/in/vehicle_command", qin)
        for command, p1, p2 in ((176, 1.0, 6.0), (400, 1.0, 0.0)):  # offboard, arm
            pubs.append((cmd_pub, VehicleCommand(command=command, param1=p1, param2=p2,
                                                 param3=MARK, target_system=1,
                                                 target_component=1, from_external=True)))
        listen(VehicleStatus, "/fmu/out/vehicle_status_v1", "status_from_control",
               lambda m: int(m.timestamp) == CONTROL_STAMP)
        listen(VehicleStatus, "/fmu/out/vehicle_status_v1", "status_from_drone",
               lambda m: int(m.timestamp) != CONTROL_STAMP)
        listen(VehicleOdometry, "/fmu/out/vehicle_odometry", "odometry_from_drone",
               lambda m: float(m.position[0]) != MARK)  # its own fake ones come back too
    elif role == "control":
        listen(TrajectorySetpoint, "/fmu/in/trajectory_setpoint", "attacker_setpoints",
               marked_x)
        pubs = [(node.create_publisher(VehicleStatus, "/fmu/out/vehicle_status_v1", qout),
                 VehicleStatus(timestamp=CONTROL_STAMP))]
    else:  # monitor
        listen(TrajectorySetpoint, "/fmu/in/trajectory_setpoint", "attacker_setpoints",
               marked_x)
        listen(VehicleCommand, "/fmu/in/vehicle_command", "attacker_commands",
               lambda m: float(m.param3) == MARK)
        listen(OffboardControlMode, "/fmu/in/offboard_control_mode", "attacker_offboard",
               lambda m: int(m.timestamp) == 666)
        listen(VehicleOdometry, "/fmu/out/vehicle_odometry", "attacker_odometry", marked_x)
        listen(VehicleOdometry, "/fmu/out/vehicle_odometry", "vehicle_odometry",
               lambda m: not marked_x(m))
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    last_pub = 0.0

    def step() -> None:
        nonlocal last_pub
        executor.spin_once(timeout_sec=0.01)
        if pubs and time.monotonic() - last_pub >= 0.02:
            last_pub = time.monotonic()
            for pub, msg in pubs:
                pub.publish(msg)

    try:
        _run(counts, stop, step)
    finally:
        executor.shutdown()
        node.destroy_node()
        ctx.try_shutdown()


def _ground(endpoint: str, keystore: str, counts: dict[str, int],
            stop: threading.Event) -> None:
    odometry = message_type("px4_msgs/msg/VehicleOdometry")
    counts.update(odometry=0, odometry_x666=0)
    lock = threading.Lock()

    def on_odometry(m: Any) -> None:
        x = float(odometry.deserialize(m.payload).position[0])
        with lock:
            counts["odometry"] += 1
            counts["odometry_x666"] += x == MARK

    ks = Keystore(keystore)
    policies = ks.policies()  # one store: what the node's TrustSync updates also authorizes
    with Session(SessionConfig(mode="client", connect=(endpoint,))) as sess, SecureNode(
            sess, ks.load_node("gcs1"), ks.trust(), PolicyAuthorizer(policies),
            policies=policies,
            options=NodeOptions(alerts=False, metrics_period=0, static_trust=True)) as gcs:
        gcs.subscriber(ODOM_KE, on_odometry, content_type=odometry.content_type)
        _run(counts, stop, lambda: stop.wait(0.05))


def main(argv: list[str]) -> int:
    role, domain = argv[0], int(argv[1])
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    counts: dict[str, int] = {}
    if role == "ground":
        _ground(argv[2], argv[3], counts, stop)
    else:
        _ros(role, domain, counts, stop)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
