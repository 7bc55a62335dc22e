"""The demo's baselines: a plain rclpy publisher of TrajectorySetpoints, no skyseal, and
the plain Zenoh source of the plain relay.

``python -m skyseal.lab._baseline --domain-id D --rate-hz HZ`` publishes a
setpoint every 1/HZ s on :data:`TOPIC` with PX4's ``/fmu/in`` QoS (best effort,
volatile, keep last 1), each stamped with the wall clock in µs just before
the publish, until SIGTERM or SIGINT. The demo's ROS 2 monitor subscribes to
it exactly as to ``/fmu/in/trajectory_setpoint``: plain ROS 2, no Zenoh hop.

With ``--zenoh-session FILE --zenoh-keyexpr KE`` it also puts, half a period
after each ROS 2 publish, the same setpoint's CDR bytes (stamped the same way
just before the put) unsealed on ``KE`` over a Zenoh session read from FILE
(the demo: a link of the same router the ground station uses, mutual TLS),
express, at ``real_time`` priority and blocking under congestion, as the
ground station's setpoint publisher. The plain relay
(:mod:`skyseal.lab._plain_relay`) turns them into ROS 2 messages on
:data:`RELAY_TOPIC`: the gateway's topology without its security, the
baseline the demo's added latency is stated against.
It prints ``ready`` once its publishers exist.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path

__all__ = ["RELAY_KEYEXPR", "RELAY_TOPIC", "TOPIC", "main"]

TOPIC = "/skyseal_demo/baseline/trajectory_setpoint"
RELAY_KEYEXPR = "demo/plain/uav1/trajectory_setpoint"
RELAY_TOPIC = "/skyseal_demo/relay/fmu/in/trajectory_setpoint"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m skyseal.lab._baseline",
                                 description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--domain-id", type=int, required=True)
    ap.add_argument("--rate-hz", type=float, default=50.0)
    ap.add_argument("--zenoh-session", type=Path, metavar="FILE",
                    help="also put the CDR bytes unsealed on Zenoh (session TOML)")
    ap.add_argument("--zenoh-keyexpr", default=RELAY_KEYEXPR, metavar="KE",
                    help=f"where (default {RELAY_KEYEXPR})")
    args = ap.parse_args(argv)
    if not args.rate_hz > 0:
        ap.error("--rate-hz must be positive")
    from px4_msgs.msg import TrajectorySetpoint  # noqa: PLC0415 - built by scripts/setup.sh
    from rclpy.serialization import serialize_message  # noqa: PLC0415

    from skyseal.lab._ros import ros_context, ros_node, ros_qos  # noqa: PLC0415 - loads rclpy
    from skyseal.transport import Session, SessionConfig  # noqa: PLC0415 - loads zenoh

    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    # on this host only, like every participant skyseal starts
    ctx = ros_context(args.domain_id)
    node = ros_node("skyseal_demo_baseline", ctx)
    sess = None
    try:
        pub = node.create_publisher(TrajectorySetpoint, TOPIC, ros_qos("px4_in"))
        zput = None
        if args.zenoh_session is not None:
            sess = Session(SessionConfig.from_file(args.zenoh_session))
            zput = sess.publisher(args.zenoh_keyexpr, block=True, priority="real_time").put
        nan = float("nan")
        msg = TrajectorySetpoint(position=[0.0, 0.0, 0.0], velocity=[nan] * 3,
                                 acceleration=[nan] * 3, jerk=[nan] * 3, yaw=0.0,
                                 yawspeed=nan)
        print("ready", flush=True)
        period, due = 1.0 / args.rate_hz, time.monotonic()
        while not stop.is_set():
            msg.timestamp = time.time_ns() // 1000
            pub.publish(msg)
            if zput is not None:
                stop.wait(max(0.0, due + period / 2 - time.monotonic()))
                msg.timestamp = time.time_ns() // 1000
                zput(serialize_message(msg))
            due += period
            stop.wait(max(0.0, due - time.monotonic()))
    finally:
        if sess is not None:
            sess.close()
        node.destroy_node()
        ctx.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
