"""``skyseal bench transport`` runs every comparison and reports it (no timing asserted)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from skyseal.lab.bench import transport as bt


def _children_running_the_responder() -> list[int]:
    me = os.getpid()
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmdline = (stat.parent / "cmdline").read_bytes()
        except OSError:
            continue
        if int(fields[1]) == me and b"skyseal.lab.bench.transport" in cmdline:
            found.append(int(stat.parent.name))
    return found


@pytest.mark.ros
def test_bench_transport_json_has_every_comparison() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "skyseal", "bench", "transport", "--json",
         "--candidates", "zenoh-mtls,ed25519,ed25519+inline,ed25519-signed",
         "--payloads", "setpoint,64KiB",
         "--pings", "4", "--seconds", "0.05", "--rounds", "1"],
        capture_output=True, text=True, timeout=240, check=False)
    assert out.returncode == 0, out.stderr
    assert "bench transport: latency setpoint" in out.stderr  # progress goes to stderr
    report = json.loads(out.stdout)
    # zenoh: always, the baseline
    cands = ("zenoh", "zenoh-mtls", "ed25519", "ed25519+inline", "ed25519-signed")
    pairs = {(p, c) for p in ("setpoint", "64KiB") for c in cands}
    assert {(r["payload"], r["candidate"]) for r in report["latency"]} == pairs
    assert {(r["payload"], r["candidate"]) for r in report["throughput"]} == pairs
    for r in report["latency"]:
        assert r["samples"] + r["lost"] >= 4
        for key in ("rtt_p50_us", "rtt_p99_us", "oneway_p50_us", "oneway_b2b_p50_us"):
            assert r[key] > 0
        assert r["oneway_p50_us"] == pytest.approx(r["rtt_p50_us"] / 2)
        if r["candidate"] == "zenoh":
            assert r["added_p50_us"] == 0
            assert r["added_p99_us"] == 0
    for r in report["throughput"]:
        assert r["sent"] > 0
        assert r["delivered"] == r["sent"]  # flow control and BLOCK: nothing dropped
        assert r["lost"] == r["stalled"] == r["rejected"] == 0
        assert r["samples_per_s"] > 0
        assert r["rx_cpu_us"] > 0
        assert r["tx_cpu_us"] > 0
    by = {(r["payload"], r["candidate"]): r for r in report["throughput"]}
    assert by["setpoint", "zenoh"]["ratio"] == pytest.approx(1.0)
    assert by["setpoint", "ed25519"]["recipients"] == 1
    assert by["setpoint", "ed25519-signed"]["recipients"] == 0
    assert by["setpoint", "ed25519+inline"]["recipients"] == 1
    assert [r["recipients"] for r in report["recipients"]] == [1, 4, 16]
    assert report["recipients"][0]["ratio"] == pytest.approx(1.0)
    assert all(r["delivered"] == r["sent"] > 0 for r in report["recipients"])
    (pacing,) = report["pacing"]
    for mode in ("paced", "b2b"):
        assert set(pacing[mode]) == set(bt.PACING_STEPS)
        assert all(0 < p50 <= p99 for p50, p99 in pacing[mode].values())
    assert len(report["config"]["load_before"]) == 3
    targets = [t["target"] for t in report["targets"]]
    # no 1 MiB payload: that target is not evaluated; the others once per receive mode;
    # one-way against the signed floor for each signed suite, receiver throughput ed25519
    assert len(targets) == 10
    assert sum("ed25519+inline" in t for t in targets) == 4
    assert {r["candidate"] for r in report["oneway"]} == {
        "zenoh", "zenoh+sign", "zenoh+aead", "zenoh+lean", "ed25519", "ed25519+inline",
        "ed25519-signed"}
    assert any("latency" in t for t in targets)
    assert any("recipients" in t for t in targets)
    assert all(isinstance(t["met"], bool) for t in report["targets"])


def test_candidate_names() -> None:
    assert bt.suite_of("ed25519+inline") == "ed25519"
    assert bt.suite_of("pq") == "pq"
    assert bt.suite_of("zenoh") is None
    assert bt.suite_of("bogus+inline") is None
    assert all(bt.known(c) for c in bt.CANDIDATES)
    assert bt.known("p256+inline")
    assert not bt.known("zenoh+inline")
    assert not bt.known("ed25519+inline+inline")


def test_bench_transport_table_and_cleanup() -> None:
    """In process, without the setpoint (no ROS): tables print, the responder is gone."""
    lines: list[str] = []
    rep = bt.run(candidates=["zenoh"], payloads=["text-3888B"], pings={"text-3888B": 3},
                 ping_block=3, seconds=0.05, rounds=1, progress=lines.append)
    assert _children_running_the_responder() == []
    assert lines
    assert [(r.payload, r.candidate) for r in rep.latency] == [("text-3888B", "zenoh")]
    assert rep.throughput[0].delivered == rep.throughput[0].sent > 0
    assert rep.recipients == ()  # needs the default suite and the setpoint
    assert bt.targets(rep) == []
    table = bt.format_report(rep)
    assert "text-3888B" in table
    assert "throughput without loss" in table


def test_bench_transport_rejects_unknown_names() -> None:
    out = subprocess.run([sys.executable, "-m", "skyseal", "bench", "transport",
                          "--candidates", "quic"], capture_output=True, text=True, timeout=60,
                         check=False)
    assert out.returncode == 2
    assert "unknown candidate 'quic'" in out.stderr
    out = subprocess.run([sys.executable, "-m", "skyseal", "bench", "transport",
                          "--payloads", "text-27B"], capture_output=True, text=True, timeout=60,
                         check=False)
    assert out.returncode == 2
    assert "unknown payload 'text-27B'" in out.stderr


def test_lean_floor_checks_what_it_claims() -> None:
    """The ``zenoh+lean`` floor is only a floor if it does the checks it is said to do:
    fixed bytes, key expression, freshness, the replay window, the ciphertext."""
    now = [10_000_000]
    key = os.urandom(32)
    seal, open_ = bt._lean_pair(key, "bench/zenoh/ow-lean", lambda: now[0])
    _, elsewhere = bt._lean_pair(key, "bench/zenoh/other", lambda: now[0])
    envs = [seal(b"sample %d" % i) for i in range(70)]
    assert elsewhere(envs[0]) is None  # moved to another key expression
    assert open_(envs[1]) == b"sample 1"
    assert open_(envs[1]) is None  # a replay
    assert open_(envs[0]) == b"sample 0"  # late, within the window, once
    assert open_(envs[0]) is None
    assert open_(envs[69]) == b"sample 69"
    assert open_(envs[5]) is None  # 64 or more behind the highest: outside the window
    assert open_(envs[6]) == b"sample 6"
    tampered = bytearray(envs[68])
    tampered[-1] ^= 1
    assert open_(bytes(tampered)) is None
    assert open_(b"X" + envs[68][1:]) is None  # not the fixed header
    now[0] += 2_000_001
    assert open_(envs[68]) is None  # over age
    now[0] -= 3_000_002
    assert open_(envs[67]) is None  # from over 1 s ahead
    now[0] += 1_000_001
    assert open_(envs[67]) == b"sample 67"
