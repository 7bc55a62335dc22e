"""``skyseal bench ingress``: every floor is measured, over every sample, in one run."""

from __future__ import annotations

import json
import subprocess
import sys


def test_bench_ingress_quick_json() -> None:
    out = subprocess.run([sys.executable, "-m", "skyseal", "bench", "ingress", "--quick",
                          "--json"], capture_output=True, text=True, timeout=300, check=False)
    assert out.returncode == 0, out.stderr[-2000:]
    report = json.loads(out.stdout)
    assert set(report["zenoh"]) == {"indirect", "direct", "indirect + copy"}
    for name, row in report["zenoh"].items():
        assert row["received"] == report["samples"], (name, row)  # BLOCK: nothing dropped
        assert row["cb_us"] > 0, (name, row)
        assert row["put_us"] > 0, (name, row)
        assert row["rate"] > 0, (name, row)
    assert set(report["skyseal_us"]) == {"garbage", "uncertified", "random_ids",
                                         "bad_signature", "replay", "seq_jump", "genuine"}
    assert all(us > 0 for us in report["skyseal_us"].values()), report["skyseal_us"]


def test_bench_ingress_refuses_zero_rounds() -> None:
    out = subprocess.run([sys.executable, "-m", "skyseal", "bench", "ingress", "--rounds", "0"],
                         capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 2
    assert "--rounds must be at least 1" in out.stderr
