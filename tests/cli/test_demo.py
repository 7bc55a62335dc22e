"""``skyseal demo`` end to end, as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.ros  # seals a real px4_msgs TrajectorySetpoint


def test_demo_json_report() -> None:
    out = subprocess.run([sys.executable, "-m", "skyseal", "demo", "--local", "--json"],
                         capture_output=True, text=True, timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["attacks_accepted"] == 0
    assert report["legit_rejected"] == 0
    assert report["unexpected_outcomes"] == 0
    by_name = {c["name"]: c for c in report["cases"]}
    assert by_name["legitimate setpoint"]["outcome"] == "delivered"
    assert "-5.0" in by_name["legitimate setpoint"]["detail"]
    outcomes = {c["outcome"] for c in report["cases"]}
    for reason in ("replayed", "bad_signature", "unknown_sender", "wrong_keyexpr",
                   "wrong_recipient", "malformed", "not_authorized", "revoked"):
        assert reason in outcomes
    assert sum(c["outcome"] == "delivered" for c in report["cases"]) == 1


def test_demo_table_for_people() -> None:
    out = subprocess.run([sys.executable, "-m", "skyseal", "demo", "--local"], capture_output=True,
                         text=True, timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    assert "uav1 received from gcs1: TrajectorySetpoint" in out.stdout
    assert "attacks accepted: 0" in out.stdout
    assert "FAIL" not in out.stdout


def test_demo_help() -> None:
    out = subprocess.run([sys.executable, "-m", "skyseal", "demo", "--help"],
                         capture_output=True, text=True, timeout=60, check=True)
    assert "TrajectorySetpoint" in out.stdout
    assert "--duration" in out.stdout


def test_flight_demo_shortened(tmp_path: Path) -> None:
    """The main job, shortened: separate processes, attacks, report and plot."""
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "skyseal", "demo", "--duration", "12", "--out",
                        str(out), "--json"], capture_output=True, text=True, timeout=240,
                       check=False)
    report = json.loads(r.stdout)
    assert r.returncode == 0, (report.get("legit_missing_at_s"), r.stderr[-2000:])
    assert report == json.loads((out / "report.json").read_text())
    assert report["attacks_accepted"] == 0
    assert report["legit_rejected"] == 0
    assert report["legit_sent"] >= 12 * 50 * 0.9
    attempts = report["attack_attempts"]
    assert all(n > 0 for n in attempts.values()), attempts
    rejected = report["rejected_at_gateway"]
    for reason in ("replayed", "bad_signature", "wrong_keyexpr", "wrong_recipient",
                   "not_authorized", "unknown_sender", "malformed"):
        assert rejected.get(reason, 0) > 0, rejected
    # every attempt was rejected with the reason its kind must get, and nothing else was
    expected: dict[str, int] = {}
    for kind, n in attempts.items():
        reason = {"replay_immediate": "replayed", "replay_delayed": "replayed",
                  "tampered": "bad_signature", "forged_signature": "bad_signature",
                  "keyexpr_swap": "wrong_keyexpr", "wrong_recipient": "wrong_recipient",
                  "insider_unauthorized": "not_authorized", "outsider": "unknown_sender",
                  "junk": "malformed"}[kind]
        expected[reason] = expected.get(reason, 0) + n
    # every attempt got its kind's reason; no other reason occurred. The legitimate
    # stream is checked at /fmu/in itself (legit_rejected above), so a surplus here is
    # an attack counted once and rejected again (a held tampered sample re-checked when
    # its key arrives): at most a couple, and only of a reason an attack gets
    assert set(rejected) == set(expected), (rejected, expected)
    for reason, n in expected.items():
        assert n <= rejected[reason] <= n + 2, (reason, rejected, expected)
    assert report["failsafe"]["offboard_from_s"] is not None
    assert report["failsafe"]["left_offboard_after_stop_s"] is not None
    assert report["tracking_error_m"]["samples"] > 0
    # added latency: over the same run's plain Zenoh -> rclpy relay (same router) into the
    # same monitor; over its plain rclpy publisher as information
    base, relay, added, lat = (report["baseline_latency_ms"], report["relay_latency_ms"],
                               report["added_latency_ms"], report["latency_ms"])
    assert report["suite"] == "ed25519"
    assert base["samples"] >= 12 * 50 * 0.5
    assert relay["samples"] >= 12 * 50 * 0.5
    for q in ("p50", "p99"):
        assert base[q] > 0  # one wall clock on one host: arrival after the stamp
        assert relay[q] > 0
        assert 0 < added[f"setpoint_{q}"] <= lat["max"]
        assert added[q] == pytest.approx(added[f"setpoint_{q}"] - relay[q])
        assert report["added_over_rclpy_ms"][q] == pytest.approx(
            added[f"setpoint_{q}"] - base[q])
    assert (out / "logs" / "relay.log").exists()
    assert (out / "flight.png").stat().st_size > 10_000
    assert (out / "logs" / "gateway.log").exists()
    assert (out / "logs" / "baseline.log").exists()
    # hardened links: mutual TLS and a default-deny ACL; an outsider's link is refused
    assert report["outsider_links_refused"] == 3
    router = (out / "zenoh" / "router.json5").read_text()
    assert '"default_permission": "deny"' in router
    assert '"enable_mtls": true' in router
    assert "tls/127.0.0.1:" in (out / "gateway.toml").read_text()
    for log in ("router.log", "gateway.log"):
        assert "warning" not in (out / "logs" / log).read_text()


def test_flight_demo_on_the_stream_suite(tmp_path: Path) -> None:
    """--suite ed25519-stream: the setpoints fly stream-authenticated, and the attackers'
    senders announce KEY envelopes as publishers do, so their DATA meets the route's tag
    and binding checks (not just a missing key); nothing reaches /fmu/in."""
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "skyseal", "demo", "--duration", "12", "--out",
                        str(out), "--json", "--suite", "ed25519-stream"],
                       capture_output=True, text=True, timeout=240, check=False)
    report = json.loads(r.stdout)
    assert r.returncode == 0, (report.get("legit_missing_at_s"), r.stderr[-2000:])
    assert report["suite"] == "ed25519-stream"
    assert report["attacks_accepted"] == 0
    assert report["legit_rejected"] == 0
    assert report["legit_sent"] >= 12 * 50 * 0.9
    attempts = report["attack_attempts"]
    assert all(n > 0 for n in attempts.values()), attempts
    expected: dict[str, int] = {}
    for kind, n in attempts.items():
        reason = {"replay_immediate": "replayed", "replay_delayed": "replayed",
                  # no signature on a stream DATA envelope: the AES-GCM tag fails
                  "tampered": "decrypt_failed", "forged_signature": "decrypt_failed",
                  # the command route stays on ed25519: refused by its suite first
                  "keyexpr_swap": "unsupported_suite", "wrong_recipient": "wrong_recipient",
                  "insider_unauthorized": "not_authorized", "outsider": "unknown_sender",
                  "junk": "malformed"}[kind]
        expected[reason] = expected.get(reason, 0) + n
    rejected = report["rejected_at_gateway"]
    assert set(rejected) == set(expected), (rejected, expected)
    for reason, n in expected.items():
        # + the attackers' own KEY envelopes (one per sender), refused for the same reason
        assert n <= rejected[reason] <= n + 2, (reason, rejected, expected)


def test_flight_demo_over_mavlink(tmp_path: Path) -> None:
    """--mavlink: the gateway's signed MAVLink 2 routes fly the vehicle's MAVLink face."""
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "skyseal", "demo", "--mavlink", "--duration",
                        "10", "--out", str(out), "--json"], capture_output=True, text=True,
                       timeout=240, check=False)
    report = json.loads(r.stdout)
    assert r.returncode == 0, r.stderr[-2000:]
    assert report["face"] == "mavlink"
    assert report["vehicle_flew_offboard"] is True
    assert report["attacks_accepted"] == 0
    assert report["legit_rejected"] == 0
    # a surplus must be of a reason an attack gets (see test_flight_demo_shortened)
    assert set(report["rejections_beyond_attacks"]) <= {"bad_signature", "replayed"}
    assert all(n <= 2 for n in report["rejections_beyond_attacks"].values())
    assert report["rejected_at_gateway"].get("bad_signature", 0) > 0
    # no ROS 2 hop to compare with over MAVLink: no added latency, and no baseline run
    assert report["added_latency_ms"]["p50"] is None
    assert report["added_latency_ms"]["p99"] is None
    assert not (out / "logs" / "baseline.log").exists()
    assert not (out / "logs" / "relay.log").exists()
    log = (out / "logs" / "sim.log").read_text()
    assert "signing required" in log
    assert "FAILSAFE" in log  # the setpoints stopped: offboard loss took over
