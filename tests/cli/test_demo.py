"""``skyseal demo`` end to end, as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.ros  # seals a real px4_msgs TrajectorySetpoint


def test_demo_json_report() -> None:
    out = subprocess.run([sys.executable, "-m", "skyseal", "demo", "--json"],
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
    for reason in ("replayed", "stale", "bad_signature", "unknown_sender", "wrong_keyexpr",
                   "wrong_recipient", "malformed", "not_authorized", "revoked"):
        assert reason in outcomes
    assert sum(c["outcome"] == "delivered" for c in report["cases"]) == 1


def test_demo_table_for_people() -> None:
    out = subprocess.run([sys.executable, "-m", "skyseal", "demo"], capture_output=True,
                         text=True, timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    assert "uav1 received from gcs1: TrajectorySetpoint" in out.stdout
    assert "attacks accepted: 0" in out.stdout
    assert "FAIL" not in out.stdout


def test_demo_help() -> None:
    out = subprocess.run([sys.executable, "-m", "skyseal", "demo", "--help"],
                         capture_output=True, text=True, timeout=60, check=True)
    assert "TrajectorySetpoint" in out.stdout
