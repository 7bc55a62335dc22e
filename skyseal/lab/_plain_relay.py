"""A plain, unsecured Zenoh → ROS 2 relay: the benches' and the demo's honest baseline.

``python -m skyseal.lab._plain_relay --domain-id D --keyexpr KE --topic T
(--listen EP | --session FILE)`` subscribes to ``KE`` on a Zenoh session and
publishes each sample's payload, as it came (raw CDR bytes), on the ROS 2
topic ``T`` as a ``px4_msgs/msg/TrajectorySetpoint`` (``--type`` for
another) with PX4's ``/fmu/in`` QoS (best effort, volatile, keep last 1), from
the Zenoh thread the sample arrived on, as the gateway publishes a verified
setpoint. It stands in for ``zenoh-bridge-ros2dds``: no envelope, no
signature, no decryption, no filter, no check of any kind. The difference
between the gateway's latency and this relay's, over the same Zenoh
topology into the same subscriber, is what skyseal adds; a plain rclpy
publisher has no Zenoh hop at all.

Session: ``--listen tcp/127.0.0.1:PORT`` makes a peer listening there
(multicast scouting, gossip and shared memory off, as the gateway bench's
gateway); ``--session FILE`` reads a session TOML (``[session]`` table or the
top level, :class:`skyseal.transport.SessionConfig`), e.g. a link
configuration of ``skyseal keys zenoh-config`` for a client behind a router.

It prints ``ready`` once its subscriber and publisher exist, and on SIGTERM
or SIGINT (or stdin closing, with ``--stdin``) stops and prints
``relayed N, errors E``. A sample that the publish refuses is counted as an
error and dropped; nothing is logged about its content.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Final

__all__ = ["DEFAULT_TYPE", "ZENOH_OVERRIDES", "main", "session_config"]

DEFAULT_TYPE: Final = "px4_msgs/msg/TrajectorySetpoint"
ZENOH_OVERRIDES: Final = {"transport/shared_memory/enabled": False, "scouting/delay": 0}
"""The raw Zenoh overrides of a ``--listen`` peer (those of the gateway bench's sessions)."""


def session_config(*, listen: str | None = None, session: Path | None = None) -> Any:
    """The relay's :class:`~skyseal.transport.SessionConfig` from one of its two options.

    Raises:
        skyseal.transport.TransportConfigError: a bad endpoint or session file.
        ValueError: neither or both given.
    """
    from skyseal.transport import SessionConfig  # noqa: PLC0415 - loads zenoh

    if (listen is None) == (session is None):
        raise ValueError("give exactly one of listen and session")
    if session is not None:
        return SessionConfig.from_file(session)
    assert listen is not None
    return SessionConfig(mode="peer", listen=(listen,), gossip=False,
                         zenoh=dict(ZENOH_OVERRIDES))


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m skyseal.lab._plain_relay",
                                 description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--domain-id", type=int, required=True)
    ap.add_argument("--keyexpr", required=True, help="the Zenoh key expression to relay")
    ap.add_argument("--topic", required=True, help="the ROS 2 topic to publish on")
    ap.add_argument("--type", default=DEFAULT_TYPE, help=f"ROS 2 message type ({DEFAULT_TYPE})")
    where = ap.add_mutually_exclusive_group(required=True)
    where.add_argument("--listen", metavar="ENDPOINT",
                       help="be a peer listening on ENDPOINT, e.g. tcp/127.0.0.1:7447")
    where.add_argument("--session", metavar="FILE", type=Path, help="a session TOML")
    ap.add_argument("--stdin", action="store_true", help="also stop when stdin closes")
    args = ap.parse_args(argv)

    from skyseal.bridge_ros2 import message_type  # noqa: PLC0415 - loads rclpy
    from skyseal.lab._ros import ros_context, ros_node, ros_qos  # noqa: PLC0415 - rclpy loads after the ROS environment is set
    from skyseal.transport import Session, TransportError  # noqa: PLC0415 - loads zenoh

    try:
        config = session_config(listen=args.listen, session=args.session)
        mtype = message_type(args.type)
    except (ValueError, TransportError) as exc:  # MessageError is a ValueError
        ap.error(str(exc))
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    if args.stdin:
        def until_eof() -> None:
            sys.stdin.read()
            stop.set()
        threading.Thread(target=until_eof, daemon=True).start()
    counts = {"relayed": 0, "errors": 0}
    ctx = ros_context(args.domain_id)
    node = ros_node("skyseal_plain_relay", ctx)
    try:
        pub = node.create_publisher(mtype.cls, args.topic, ros_qos("px4_in"))
        publish = pub.publish

        def on_sample(_keyexpr: str, payload: bytes) -> None:
            # the outermost callback boundary: a sample rclpy refuses is counted and dropped
            try:
                publish(payload)  # raw CDR, as zenoh-bridge-ros2dds forwards it
            except Exception:  # noqa: BLE001 - counted, never re-raised into Zenoh's thread
                counts["errors"] += 1
                return
            counts["relayed"] += 1

        with Session(config) as sess:
            sub = sess.subscribe(args.keyexpr, on_sample)
            print("ready", flush=True)
            while not stop.wait(0.5):  # a timed wait: the signal handler runs between waits
                pass
            sub.close()
    finally:
        node.destroy_node()
        ctx.try_shutdown()
    print(f"relayed {counts['relayed']}, errors {counts['errors']}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
