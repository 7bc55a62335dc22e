"""The plain Zenoh → ROS 2 relay (the honest baseline of the gateway bench and the demo),
the bench's report with its relay rows, and the ``--suite`` options of bench and demo.

The relay test runs the relay as its own process (``python -m skyseal.lab._plain_relay``)
on a random ROS domain, listening on a free loopback port with multicast scouting off,
and ends it by pid.
"""

from __future__ import annotations

import math
import os
import random
import sys
import threading
import time
from pathlib import Path

import pytest

from skyseal.bridge_ros2 import Gateway, GatewayConfig, message_type
from skyseal.lab._fleet import keystore_fleet
from skyseal.lab._net import free_port
from skyseal.lab._procs import ProcessGroup
from skyseal.lab._ros import RosSpinner, ros_env, ros_qos
from skyseal.lab.bench import gateway as bg
from skyseal.transport import Session, SessionConfig

TOPIC = "/skyseal_test/relay/fmu/in/trajectory_setpoint"
KE = "bench/relay/uav1/trajectory_setpoint"


@pytest.mark.ros
def test_relay_forwards_the_zenoh_bytes_to_the_ros_topic(tmp_path: Path) -> None:
    domain = random.SystemRandom().randint(150, 232)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    ros_env(env, tmp_path)
    ros_env(os.environ, tmp_path)  # this process's monitor too: on this host only
    mtype = message_type(bg.SETPOINT)
    got: list[tuple[int, float]] = []
    lock = threading.Lock()

    def on_msg(msg: object) -> None:
        with lock:
            got.append((int(msg.timestamp), float(msg.position[0])))  # type: ignore[attr-defined]  # px4_msgs

    with ProcessGroup() as procs:
        relay = procs.start("relay", [
            sys.executable, "-m", "skyseal.lab._plain_relay", "--domain-id", str(domain),
            "--keyexpr", KE, "--topic", TOPIC, "--listen", endpoint],
            ready=r"^ready$", env=env, log=tmp_path / "relay.log")
        with RosSpinner("skyseal_test_relay_monitor", domain) as ros, Session(SessionConfig(
                mode="peer", connect=(endpoint,), zenoh={"scouting/delay": 0})) as sess:
            ros.subscribe(mtype.cls, TOPIC, on_msg, ros_qos("px4_in", depth=50))
            ros.start()
            pub = sess.publisher(KE)
            nan = math.nan
            stamp = 1_000
            deadline = time.monotonic() + 30.0
            while True:  # until DDS has matched and one arrived (resend while waiting)
                pub.put(b"\x00\x01 not CDR")  # garbage first: the relay neither checks nor dies
                stamp += 1
                pub.put(mtype.serialize(mtype.cls(
                    timestamp=stamp, position=[4.5, 0.0, -1.0], velocity=[nan] * 3,
                    acceleration=[nan] * 3, jerk=[nan] * 3, yaw=0.0, yawspeed=nan)))
                with lock:
                    if got:
                        break
                assert time.monotonic() < deadline, relay.tail()
                time.sleep(0.05)
            assert relay.alive()
        assert relay.stop() == 0  # SIGTERM: a clean stop
        final = (tmp_path / "relay.log").read_text(encoding="utf-8")
    with lock:
        seen = list(got)
    assert all(1_000 < ts <= stamp and x == 4.5 for ts, x in seen), seen
    relayed = [line for line in final.splitlines() if line.startswith("relayed ")]
    assert relayed, final  # its last line: what it published and what it refused
    assert int(relayed[-1].split()[1].rstrip(",")) >= 2 * len(seen)  # the garbage went too


@pytest.mark.ros
def test_the_gateway_takes_routes_on_the_stream_suite(tmp_path: Path) -> None:
    """``bench gateway --suite ed25519,ed25519-stream``'s gateway starts: its node's receiver
    accepts the suites its routes name (it refused the stream suite as not the node's)."""
    fleet = keystore_fleet(tmp_path / "keys", ((bg.GCS, "gcs"), (bg.UAV, "uav")),
                           grants=bg._GRANTS)
    text = bg.gateway_toml(keystore=fleet.root, endpoint=f"tcp/127.0.0.1:{free_port()}",
                           domain=random.SystemRandom().randint(150, 232), metrics_period=0,
                           suites=("ed25519", "ed25519-stream"))
    ros_env(os.environ, tmp_path)
    with Gateway.open(GatewayConfig.from_text(text, source="test")) as gw:
        assert {s.name for s in gw.node.suites} >= {"ed25519", "ed25519-stream"}
        subs = {ib.route.name: ib.subscriber.suites for ib in gw._inbound}
    assert subs == {"setpoint": ("ed25519",), "setpoint-ed25519-stream": ("ed25519-stream",)}
