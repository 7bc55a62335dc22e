"""``skyseal demo`` end to end, as a user runs it."""

from __future__ import annotations

import json
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from skyseal.lab._flight_report import format_flight_report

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


@dataclass
class Run:
    """One ``skyseal demo`` run: its output directory, exit status, stdout and stderr."""

    out: Path
    returncode: int
    stdout: str
    stderr: str

    @property
    def report(self) -> dict[str, Any]:
        return dict(json.loads(self.stdout))


def _demo(out: Path, *args: str) -> Run:
    r = subprocess.run([sys.executable, "-m", "skyseal", "demo", "--out", str(out), "--json",
                        *args], capture_output=True, text=True, timeout=240, check=False)
    return Run(out, r.returncode, r.stdout, r.stderr)


@pytest.fixture(scope="module")
def ros_flight(tmp_path_factory: pytest.TempPathFactory) -> Run:
    """One shortened flight on the ROS 2 face, shared by the tests that read it."""
    return _demo(tmp_path_factory.mktemp("ros") / "demo", "--duration", "12")


@pytest.fixture(scope="module")
def mavlink_flight(tmp_path_factory: pytest.TempPathFactory) -> Run:
    """One shortened flight on the MAVLink face, shared by the tests that read it."""
    return _demo(tmp_path_factory.mktemp("mavlink") / "demo", "--mavlink", "--duration", "10")


def test_flight_demo_shortened(ros_flight: Run) -> None:
    """The main job, shortened: separate processes, attacks, report and plot."""
    out, r = ros_flight.out, ros_flight
    report = r.report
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


def test_flight_demo_over_mavlink(mavlink_flight: Run) -> None:
    """--mavlink: the gateway's signed MAVLink 2 routes fly the vehicle's MAVLink face."""
    out, r = mavlink_flight.out, mavlink_flight
    report = r.report
    assert r.returncode == 0, r.stderr[-2000:]
    assert report["face"] == "mavlink"
    assert report["vehicle_flew_offboard"] is True
    assert report["vehicle_flew_offboard_by"].startswith("the vehicle's flight record")
    assert report["attacks_accepted"] == 0
    assert report["legit_rejected"] == 0
    # a surplus must be of a reason an attack gets (see test_flight_demo_shortened)
    assert set(report["rejections_beyond_attacks"]) <= {"bad_signature", "replayed"}
    assert all(n <= 2 for n in report["rejections_beyond_attacks"].values())
    assert report["rejected_at_gateway"].get("bad_signature", 0) > 0
    log = (out / "logs" / "sim.log").read_text()
    assert "signing required" in log
    assert "FAILSAFE" in log  # the setpoints stopped: offboard loss took over


def test_mavlink_face_is_timed_as_the_ros_face(mavlink_flight: Run) -> None:
    """Each setpoint's own stamp against its arrival at the vehicle's MAVLink face (the
    vehicle's flight record); added latency over the same baselines; tracking error and
    failsafe from the vehicle's recorded state."""
    report = mavlink_flight.report
    lat, added, relay = (report["latency_ms"], report["added_latency_ms"],
                         report["relay_latency_ms"])
    # every legitimate setpoint was timed at the vehicle
    assert lat["samples"] == report["legit_setpoints_sent"] >= 10 * 50 * 0.9
    assert 0 < lat["p50"] <= lat["p99"] <= lat["max"]
    assert relay["samples"] >= 10 * 50 * 0.5
    assert report["baseline_latency_ms"]["samples"] >= 10 * 50 * 0.5
    for q in ("p50", "p99"):
        assert added[q] == pytest.approx(added[f"setpoint_{q}"] - relay[q])
    assert report["tracking_error_m"]["samples"] > 0
    assert report["tracking_error_m"]["mean"] < 5.0
    fs = report["failsafe"]
    assert fs["offboard_from_s"] is not None
    assert fs["failsafe_at_s"] > fs["setpoints_stopped_at_s"]
    assert report["latency_per_s"]["skyseal"]
    assert report["vehicle_record_unreadable_lines"] == 0
    lines = [ln for ln in format_flight_report(report).splitlines()
             if "latency" in ln or "added" in ln or "tracking" in ln]
    assert len(lines) == 4, lines
    assert not any("n/a" in ln for ln in lines), lines
    assert (mavlink_flight.out / "logs" / "vehicle-record.jsonl").stat().st_size > 0


def test_json_progress_goes_to_stderr_and_stdout_is_the_report(ros_flight: Run) -> None:
    assert ros_flight.stdout.lstrip().startswith("{")
    assert json.loads(ros_flight.stdout)["face"] == "ros2"
    progress = [ln for ln in ros_flight.stderr.splitlines() if ln.startswith("demo: ")]
    assert any(ln.startswith("demo: flying ") for ln in progress), ros_flight.stderr[-2000:]
    assert any(ln.startswith("demo: t=") for ln in progress)
    assert "demo:" not in ros_flight.stdout


def test_ros_report_says_whether_the_vehicle_flew_offboard_and_why(ros_flight: Run) -> None:
    report = ros_flight.report
    assert report["vehicle_flew_offboard"] is True  # was null on the ROS face
    assert report["vehicle_flew_offboard_by"].startswith("vehicle_status_v1")
    assert report["interrupted"] is False
    fs = report["failsafe"]
    assert fs["setpoints_stopped_at_s"] <= 12.0
    assert fs["failsafe_at_s"] == pytest.approx(
        fs["setpoints_stopped_at_s"] + fs["left_offboard_after_stop_s"])
    assert {"skyseal", "relay", "rclpy"} == set(report["latency_per_s"])


def test_a_second_run_into_the_same_out_is_refused_with_what_to_do(ros_flight: Run,
                                                                   tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "skyseal", "demo", "--out", str(ros_flight.out),
                        "--duration", "12"], capture_output=True, text=True, timeout=60,
                       check=False)
    assert r.returncode == 2
    line = r.stderr.strip()
    assert "\n" not in line, r.stderr
    assert "Traceback" not in line
    assert line.startswith(f"skyseal: --out {ros_flight.out} holds an earlier demo run (keys,")
    assert "pass another --out DIR" in line
    # the hint runs as printed (on a copy: the fixture's run stays for the other tests)
    earlier = tmp_path / "earlier run"
    (earlier / "keys").mkdir(parents=True)
    (earlier / "report.json").write_text("{}")
    r = subprocess.run([sys.executable, "-m", "skyseal", "demo", "--out", str(earlier)],
                       capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 2
    hint = r.stderr.strip().split("remove it first: ", 1)[1]
    subprocess.run(shlex.split(hint), check=True, timeout=30)
    assert not earlier.exists()
    # now --out is accepted (the run stops at the next check, before starting anything)
    r = subprocess.run([sys.executable, "-m", "skyseal", "demo", "--out", str(earlier),
                        "--duration", "5"], capture_output=True, text=True, timeout=60,
                       check=False)
    assert r.returncode == 2
    assert r.stderr.strip() == "skyseal: --duration must be at least 10 s (climb, then the square)"


def test_out_that_is_a_file_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    r = subprocess.run([sys.executable, "-m", "skyseal", "demo", "--out", str(f)],
                       capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 2
    assert r.stderr.strip() == (f"skyseal: --out {f}: not a directory; pass a directory "
                                "(new or empty)")


def test_ctrl_c_writes_a_partial_report_and_exits_130(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    proc = subprocess.Popen([sys.executable, "-m", "skyseal", "demo", "--out", str(out),
                             "--json", "--duration", "60"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    seen = []
    try:
        assert proc.stderr is not None
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            seen.append(line)
            if line.startswith("demo: t="):  # flying: the first progress line
                break
        assert seen, "no progress on stderr"
        assert seen[-1].startswith("demo: t="), "".join(seen)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, stderr[-2000:]
    assert "Traceback" not in stderr
    assert stderr.strip().splitlines()[-1] == (
        f"skyseal: demo interrupted while flying; partial report in {out}/report.json")
    report = json.loads((out / "report.json").read_text())
    assert report == json.loads(stdout)
    assert report["interrupted"] is True
    assert report["stage"] == "flying"
    assert report["legit_sent"] > 0
    assert report["legit_delivered"] <= report["legit_sent"]
    assert (out / "flight.png").exists()
