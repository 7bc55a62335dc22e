"""``skyseal bench crypto`` runs and reports every comparison (no timing asserted)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


@pytest.mark.ros
def test_bench_crypto_json_has_every_comparison() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "skyseal", "bench", "crypto", "--json", "--rounds", "1",
         "--quick", "--suites", "ed25519,pq-signed", "--payloads", "text-27B,setpoint"],
        capture_output=True, text=True, timeout=300, check=False)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    rows = report["rows"]
    assert {(r["payload"], r["suite"]) for r in rows} == {
        (p, s) for p in ("text-27B", "setpoint") for s in ("ed25519", "pq-signed")}
    for r in rows:
        for key in ("sender_us", "receiver_us", "raw_sender_us", "raw_receiver_us",
                    "legacy_sender_us", "legacy_receiver_us"):
            assert r[key] > 0
        assert r["envelope_bytes"] > r["size"]
    setpoint = next(r for r in rows if r["payload"] == "setpoint")
    assert setpoint["size"] == 68  # 4-byte CDR header + uint64 + 14 float32
    assert setpoint["raw_openssl_receiver_us"] > 0
    targets = [t["target"] for t in report["targets"]]
    assert len(targets) == 4
    assert any(t.startswith("receiver") and "legacy" in t for t in targets)


def test_bench_rejects_unknown_names() -> None:
    out = subprocess.run([sys.executable, "-m", "skyseal", "bench", "crypto", "--payloads",
                          "huge"], capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 2
    assert "unknown payload 'huge'" in out.stderr
    out = subprocess.run([sys.executable, "-m", "skyseal", "bench", "crypto", "--suites",
                          "rsa"], capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 2
    assert "unknown suite 'rsa'" in out.stderr
