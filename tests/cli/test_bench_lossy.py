"""``skyseal bench lossy``, CI-sized: one short run per link through the impairment proxy."""

from __future__ import annotations

import json
import subprocess
import sys


def test_bench_lossy_short_udp_and_tcp_runs_have_no_false_rejects() -> None:
    out = subprocess.run([sys.executable, "-m", "skyseal", "bench", "lossy", "--links",
                          "udp,tcp", "--modes", "block", "--seeds", "7", "--seconds", "3",
                          "--json"], capture_output=True, text=True, timeout=300, check=False)
    assert out.returncode == 0, out.stderr[-2000:]
    report = json.loads(out.stdout)
    runs = {r["link"]: r for r in report["runs"]}
    assert set(runs) == {"udp", "tcp"}
    for link, r in runs.items():
        assert r["sent"] == 150, (link, r)
        assert r["unwraps"] >= 1, (link, r)  # a rotation happened during the stream
        assert r["rejected"] == {}, (link, r)  # no false reject of any kind
        assert r["duplicates"] == 0, (link, r)
    assert runs["udp"]["proxy_dropped_loss"] > 0  # the proxy was in the path (TCP: it delays)
    assert runs["tcp"]["delivery_pct"] == 100.0  # reliable link, blocking publisher
    assert runs["udp"]["delivery_pct"] >= 50.0  # ~76 % expected: (1 - loss)(1 - reorder)


def test_bench_lossy_refuses_an_unknown_link() -> None:
    out = subprocess.run([sys.executable, "-m", "skyseal", "bench", "lossy", "--links", "ble"],
                         capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 2
    assert "unknown link or publisher mode 'ble'" in out.stderr
