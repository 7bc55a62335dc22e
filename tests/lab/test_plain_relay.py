"""The plain Zenoh → ROS 2 relay (the honest baseline of the gateway bench and the demo),
the bench's report with its relay rows, and the ``--suite`` options of bench and demo.

The relay test runs the relay as its own process (``python -m skyseal.lab._plain_relay``)
on a random ROS domain, listening on a free loopback port with multicast scouting off,
and ends it by pid.
"""

from __future__ import annotations

import json
import math
import os
import random
import sys
import threading
import time
from pathlib import Path

import pytest

from skyseal.bridge_ros2 import Gateway, GatewayConfig, message_type
from skyseal.cli import CliError, _demo, _parser
from skyseal.lab import FlightDemo
from skyseal.lab._fleet import keystore_fleet
from skyseal.lab._flight import _GATEWAY_MAVLINK_TOML, _GATEWAY_TOML, with_suite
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


# --- the bench's report with the relay rows (fake data) ------------------------------------


def _row(cand: str, p50: float, p99: float) -> bg.LatencyRow:
    return bg.LatencyRow(candidate=cand, sent=100, received=100, p50_us=p50, p90_us=p99,
                         p99_us=p99, max_us=p99, round_p50_us=(p50,))


def _step(cand: str, hz: int, lost: int) -> bg.RateStep:
    return bg.RateStep(candidate=cand, rate_hz=hz, rounds=1, sent=hz, received=hz - lost,
                       seconds=1.0, cpu_wall_s=1.2, lost_per_round=[lost],
                       latencies_us=[100.0, 200.0],
                       cpu_s={"A": 0.1, "B": 0.1, "C": 0.2, "R": 0.05})


def _report(latency: list[bg.LatencyRow], steps: list[bg.RateStep],
            suites: tuple[str, ...] = ("ed25519", "ed25519-stream")) -> bg.Report:
    return bg.Report(
        config={"latency_rounds": 1, "latency_seconds": 1, "rate_rounds": 1,
                "rate_seconds": 1, "drain_s": 0.3, "route_rate_limit_hz": 1,
                "route_rate_limit_burst": 1, "suite": suites[0], "suites": list(suites),
                "candidates": [{"candidate": s.candidate, "suite": s.suite,
                                "stream": s.stream} for s in bg.secured(suites)]},
        latency=latency, steps=steps)


def test_secured_candidates_routes_and_topics() -> None:
    assert bg.candidates() == bg.CANDIDATES == ("baseline", "relay", "skyseal")
    both = bg.secured(("ed25519", "ed25519-stream"))
    assert [s.candidate for s in both] == ["skyseal", "skyseal:ed25519-stream"]
    assert [s.stream for s in both] == [False, True]
    assert both[0].topic == bg.GATEWAY_TOPIC
    assert both[0].keyexpr == bg.SETPOINT_KE
    tops = bg.topics(("ed25519", "ed25519-stream"))
    assert len(set(tops.values())) == 4  # one ROS topic per candidate
    assert tops["relay"] == bg.RELAY_TOPIC
    text = bg.gateway_toml(keystore="k", endpoint="tcp/127.0.0.1:1", domain=7,
                           metrics_period=0, suites=("ed25519", "ed25519-stream"))
    assert text.count("[[route]]") == 2
    assert 'suites = ["ed25519-stream"]' in text
    assert 'keyexpr = "fleet/${name}/cmd/trajectory_setpoint_ed25519_stream"' in text


def test_headline_is_the_stream_suite_over_the_relay_and_targets_follow() -> None:
    rep = _report(
        [_row("baseline", 500.0, 800.0), _row("relay", 1200.0, 1500.0),
         _row("skyseal", 1900.0, 2400.0), _row("skyseal:ed25519-stream", 1400.0, 1900.0)],
        [_step("relay", 50, 0), _step("relay", 100, 0), _step("relay", 200, 5),
         _step("skyseal", 50, 0), _step("skyseal", 100, 2),
         _step("skyseal:ed25519-stream", 50, 0), _step("skyseal:ed25519-stream", 100, 0),
         _step("skyseal:ed25519-stream", 200, 9)])
    assert rep.headline() == "skyseal:ed25519-stream"
    assert rep.added_us() == (200.0, 400.0)  # the headline over the relay
    assert rep.added_us("skyseal") == (700.0, 900.0)
    assert rep.added_us(over="baseline") == (900.0, 1100.0)  # information
    names = [t[0] for t in bg.targets(rep)]
    assert all("ed25519-stream" in n for n in names)
    met = {n.split(" ", 2)[2]: (ok, v) for n, ok, v in bg.targets(rep)}
    assert met["p50 added over the plain relay ≤ +250 µs at 50 Hz"] == (True, "+200 µs")
    assert met["p99 added over the plain relay ≤ +500 µs at 50 Hz"] == (True, "+400 µs")
    assert met["zero loss up to the relay's highest zero-loss rate"] == (
        True, "100 Hz (relay 100 Hz)")
    doc = rep.as_dict()
    assert doc["headline_candidate"] == "skyseal:ed25519-stream"
    assert doc["added_us"] == {"p50": 200.0, "p99": 400.0}
    assert doc["added_us_over_rclpy"] == {"p50": 900.0, "p99": 1100.0}
    assert doc["added_by_candidate"]["skyseal"]["over_relay"] == {"p50": 700.0, "p99": 900.0}
    assert doc["sustained"]["relay"]["rate_hz"] == 100
    assert doc["sustained"]["skyseal"]["rate_hz"] == 50
    json.dumps(doc, allow_nan=False)
    text = bg.format_report(rep)
    assert "skyseal:ed25519-stream (ed25519-stream) over the relay (headline): p50 +200 µs" \
        in text
    assert "highest rate with zero loss, relay: 100 Hz (first loss at 200 Hz)" in text
    assert "R %" in text

    # the deployed suite alone misses: slower than the relay by more, and loses earlier
    one = _report([_row("baseline", 500.0, 800.0), _row("relay", 1200.0, 1500.0),
                   _row("skyseal", 1900.0, 2400.0)],
                  [_step("relay", 50, 0), _step("relay", 100, 0), _step("skyseal", 50, 0),
                   _step("skyseal", 100, 2)], suites=("ed25519",))
    assert one.headline() == "skyseal"
    assert [ok for _n, ok, _v in bg.targets(one)] == [False, False, False, False]


def test_a_report_without_the_relay_states_no_relay_target() -> None:
    rep = _report([_row("baseline", 500.0, 800.0), _row("skyseal", 900.0, 1700.0)], [],
                  suites=("ed25519",))
    [(name, met, value)] = bg.targets(rep)
    assert "over plain rclpy" in name
    assert (met, value) == (True, "0.900 ms")


# --- the demo's --suite -------------------------------------------------------------------


def test_demo_suite_option() -> None:
    def opts(*argv: str) -> FlightDemo:
        return _demo._options(_parser().parse_args(["demo", *argv]))

    assert opts().suite == "ed25519"
    assert opts("--suite", "ed25519-stream").suite == "ed25519-stream"
    for bad in ("nope", "ed25519-signed", "p256"):
        with pytest.raises(CliError, match="--suite"):
            opts("--suite", bad)
    for template in (_GATEWAY_TOML, _GATEWAY_MAVLINK_TOML):
        text = with_suite(template, "ed25519-stream")
        assert text.count('suites = ["ed25519-stream"]') == 1
        assert 'suites = ["ed25519"]' not in text


def test_bench_gateway_suite_names() -> None:
    suite_names = bg.suite_names
    assert suite_names(None) == ("ed25519",)
    assert suite_names("ed25519, ed25519-stream,ed25519") == ("ed25519", "ed25519-stream")
    for bad, said in (("rsa", "unknown suite"), ("ed25519-signed", "does not encrypt"),
                      (" , ", "name a suite")):
        with pytest.raises(ValueError, match=said):
            suite_names(bad)
