"""The flood bench, CI-sized: paced junk of every kind (500/s), real processes, nothing lost.

Router (mTLS, default-deny ACL), key service, gateway and simulated vehicle run as
their own processes; one attacker process per kind puts 500 samples/s on the setpoint
key from a compromised router's link while gcs1 flies a 50 Hz hover. The timing goals
stay in ``skyseal bench flood``; this asserts what must hold on any machine: every
legitimate setpoint reached /fmu/in, no attacker's did, the vehicle stayed in
offboard, and each kind was rejected for its own reason.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from skyseal.lab.bench.flood import KINDS, STAGES, FloodOptions, run_flood

pytestmark = pytest.mark.ros

EXPECTED = {  # kind -> a rejection (reason or gateway decision) it must have caused
    "garbage": "malformed",
    "uncertified": "unknown_sender",
    "random_ids": "unknown_sender",
    "bad_signature": "bad_signature",
    "oversized": "too_large",
    "replay": "replayed",
    "seq_jump": "route:rejected_geofence",
}


def test_paced_junk_of_every_kind_loses_no_legitimate_setpoint(tmp_path: Path) -> None:
    report = run_flood(FloodOptions(kinds=KINDS, seconds=2.0, gap=1.0, baseline=2.0,
                                    attack_rate=500.0, out=tmp_path, progress=lambda _m: None))
    rows = {r["kind"]: r for r in report["kinds"]}
    assert list(rows) == ["none", *KINDS]
    assert report["foreign_at_fmu_in"] == 0
    assert report["ground_errors"] == []
    for kind, row in rows.items():
        assert row["sent"] >= 2 * 50 * 0.8, (kind, row)
        assert row["delivered"] == row["sent"], (kind, row)  # 100 % legitimate delivery
        assert not row["left_offboard"], (kind, row)
        assert row["status_samples"] > 0, (kind, row)
        if kind != "none":
            assert row["attack_sent"] >= 500 * 2 * 0.5, (kind, row)
            assert row["rejected"].get(EXPECTED[kind], 0) > 0, (kind, row["rejected"])
        # the gateway's trace accounts for every delivered setpoint, stage by stage
        stages = row["stages"]
        assert stages["traced"] == row["delivered"], (kind, stages)
        for name, _, _ in STAGES:
            assert stages[name]["p50_ms"] >= -0.05, (kind, name, stages)  # one clock
    assert (tmp_path / "report.json").exists()
