"""``skyseal bench gateway`` runs both paths and reports them (no timing asserted)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from skyseal.lab.bench import gateway as bg


def _processes_of(tmp: Path) -> list[int]:
    """Live processes started for a bench whose temporary directory is under ``tmp``."""
    found = []
    mark = str(tmp).encode()
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            cmdline = (proc / "cmdline").read_bytes()
            environ = (proc / "environ").read_bytes()
        except OSError:
            continue
        if b"skyseal" in cmdline and (mark in cmdline or b"TMPDIR=" + mark in environ):
            found.append(int(proc.name))
    return found


@pytest.mark.ros
def test_bench_gateway_json_has_both_paths(tmp_path: Path) -> None:
    env = dict(os.environ, TMPDIR=str(tmp_path))
    out = subprocess.run(
        [sys.executable, "-m", "skyseal", "bench", "gateway", "--json", "--quick", "--check",
         "--rounds", "1", "--seconds", "0.2", "--rates", "100,50",
         "--suite", "ed25519,ed25519-stream"],
        capture_output=True, text=True, timeout=240, check=False, env=env)
    assert out.returncode in (0, 1), out.stderr
    assert "bench gateway: latency, 50 Hz" in out.stderr  # progress goes to stderr
    report = json.loads(out.stdout)

    cfg = report["config"]
    assert cfg["rates_hz"] == [50, 100]
    assert cfg["latency_rounds"] == 1
    assert cfg["route_rate_limit_hz"] >= 10 * max(bg.RATES)
    assert len(cfg["load_before"]) == len(cfg["load_after"]) == 3

    rows = {r["candidate"]: r for r in report["latency"]}
    assert set(rows) == {"baseline", "relay", "skyseal", "skyseal:ed25519-stream"}
    assert report["headline_candidate"] == "skyseal:ed25519-stream"
    assert [c["suite"] for c in cfg["candidates"]] == ["ed25519", "ed25519-stream"]
    for r in rows.values():
        assert r["sent"] == 10  # 0.2 s at 50 Hz, one round
        assert 0 <= r["received"] <= r["sent"]
        assert r["lost"] == r["sent"] - r["received"]
        assert len(r["round_p50_us"]) == 1
        if r["received"]:
            assert r["p50_us"] <= r["p90_us"] <= r["p99_us"] <= r["max_us"]
    assert set(report["added_us"]) == {"p50", "p99"}

    steps = report["steps"]
    assert {(s["candidate"], s["rate_hz"]) for s in steps} <= {
        (c, hz) for c in set(rows) for hz in (50, 100)}
    assert {s["candidate"] for s in steps if s["rate_hz"] == 50} == set(rows)
    for s in steps:
        assert s["rounds"] == 1
        assert s["lost"] == s["sent"] - s["received"]
        assert set(s["cpu_pct_of_one_core"]) == {"A", "B", "C", "R"}
    sky = [s for s in steps if s["candidate"] == "skyseal"]
    assert sky
    assert all(s["gateway"] is None or "node_delivered" in s["gateway"] for s in sky)
    assert set(report["sustained"]) == set(rows)

    assert [p["item"] for p in report["pacing"]] == list(bg.PACING_ITEMS)
    assert all(p["warm_us"] > 0 and p["paced_us"] > 0 for p in report["pacing"])

    targets = report["targets"]
    assert len(targets) == 4  # over the relay: p50, p99, zero-loss rate; over rclpy: p99
    assert "(ed25519-stream) p50 added over the plain relay" in targets[0]["target"]
    assert "p99 added latency over plain rclpy" in targets[3]["target"]
    assert out.returncode == (0 if all(t["met"] for t in targets) else 1)  # --check
    assert _processes_of(tmp_path) == []  # the gateway and the PX4 stand-in were killed


def _row(cand: str, p50: float, p99: float) -> bg.LatencyRow:
    return bg.LatencyRow(candidate=cand, sent=10, received=10, p50_us=p50, p90_us=p99,
                         p99_us=p99, max_us=p99, round_p50_us=(p50,))


def _step(cand: str, hz: int, lost: int) -> bg.RateStep:
    return bg.RateStep(candidate=cand, rate_hz=hz, rounds=1, sent=hz, received=hz - lost,
                       seconds=1.0, cpu_wall_s=1.2, lost_per_round=[lost],
                       latencies_us=[100.0, 200.0], cpu_s={"A": 0.1, "B": 0.1, "C": 0.2})


def test_report_sustained_rate_stops_at_the_first_loss_and_target_is_checked() -> None:
    rep = bg.Report(
        config={"latency_rounds": 1, "latency_seconds": 1, "rate_rounds": 1,
                "rate_seconds": 1, "drain_s": 0.3, "route_rate_limit_hz": 1,
                "route_rate_limit_burst": 1},
        latency=[_row("baseline", 500.0, 800.0), _row("relay", 700.0, 1200.0),
                 _row("skyseal", 900.0, 1700.0)],
        steps=[_step("baseline", 50, 0), _step("baseline", 100, 0), _step("baseline", 200, 3),
               _step("skyseal", 50, 0), _step("skyseal", 100, 1), _step("skyseal", 200, 0)],
        pacing=[bg.PacingRow(item=i, warm_us=10.0, paced_us=100.0) for i in bg.PACING_ITEMS])
    assert rep.added_us() == (200.0, 500.0)  # over the relay
    assert rep.added_us(over="baseline") == (400.0, 900.0)
    assert rep.sustained_hz("baseline")[0] == 100
    assert rep.sustained_hz("skyseal")[0] == 50  # 200 Hz passing after a loss does not count
    *_relay, (_name, met, value) = bg.targets(rep)
    assert met
    assert value == "0.900 ms"
    text = bg.format_report(rep)
    assert "highest rate with zero loss, baseline: 100 Hz (first loss at 200 Hz)" in text
    assert "skyseal gateway" in text
    json.dumps(rep.as_dict(), allow_nan=False)

    late = bg.Report(config=rep.config, latency=[_row("baseline", 500.0, 800.0),
                                                 _row("skyseal", 900.0, 1900.0)], steps=[])
    assert not bg.targets(late)[-1][1]


def test_bench_gateway_rejects_bad_rates() -> None:
    out = subprocess.run([sys.executable, "-m", "skyseal", "bench", "gateway", "--rates",
                          "fast"], capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 2
    assert "--rates" in out.stderr
