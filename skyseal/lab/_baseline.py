"""The demo's baseline: a plain rclpy publisher of TrajectorySetpoints, no skyseal.

``python -m skyseal.lab._baseline --domain-id D --rate-hz HZ`` publishes a
setpoint every 1/HZ s on :data:`TOPIC` with PX4's ``/fmu/in`` QoS (best effort,
volatile, keep last 1), each stamped with the wall clock in µs just before
the publish, until SIGTERM or SIGINT. The demo's ROS 2 monitor subscribes to
it exactly as to ``/fmu/in/trajectory_setpoint``: plain ROS 2, no Zenoh hop,
the demo's added latency over it is information. The headline baseline is
the plain relay (:mod:`skyseal.lab._plain_relay`): the ground station puts
each setpoint unsealed on :data:`RELAY_KEYEXPR` as well, and the relay
publishes it on :data:`RELAY_TOPIC`.
It prints ``ready`` once its publisher exists.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

__all__ = ["RELAY_KEYEXPR", "RELAY_TOPIC", "TOPIC", "main"]

TOPIC = "/skyseal_demo/baseline/trajectory_setpoint"
RELAY_KEYEXPR = "demo/plain/uav1/trajectory_setpoint"
RELAY_TOPIC = "/skyseal_demo/relay/fmu/in/trajectory_setpoint"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m skyseal.lab._baseline",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--domain-id", type=int, required=True)
    ap.add_argument("--rate-hz", type=float, default=50.0)
    args = ap.parse_args(argv)
    if not args.rate_hz > 0:
        ap.error("--rate-hz must be positive")
    from px4_msgs.msg import TrajectorySetpoint  # noqa: PLC0415 - built by scripts/setup.sh

    from skyseal.lab._ros import ros_context, ros_node, ros_qos  # noqa: PLC0415 - loads rclpy

    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    # on this host only, like every participant skyseal starts
    ctx = ros_context(args.domain_id)
    node = ros_node("skyseal_demo_baseline", ctx)
    try:
        pub = node.create_publisher(TrajectorySetpoint, TOPIC, ros_qos("px4_in"))
        nan = float("nan")
        msg = TrajectorySetpoint(position=[0.0, 0.0, 0.0], velocity=[nan] * 3,
                                 acceleration=[nan] * 3, jerk=[nan] * 3, yaw=0.0,
                                 yawspeed=nan)
        print("ready", flush=True)
        period, due = 1.0 / args.rate_hz, time.monotonic()
        while not stop.is_set():
            msg.timestamp = time.time_ns() // 1000
            pub.publish(msg)
            due += period
            stop.wait(max(0.0, due - time.monotonic()))
    finally:
        node.destroy_node()
        ctx.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
