"""The attack runner, CI-sized: real processes, a few classes x 40 attempts.

Router (mTLS, default-deny ACL), key service, simulated vehicle and gateway run as
their own processes while gcs1 flies a 50 Hz hover; ``skyseal attack --attempts
1000`` over every class is the full run (docs/attack-runner.md). Here: nothing an
attacker crafted reached /fmu/in, every legitimate setpoint did, each class met
the check it is about; and with the forced-disarm defence removed from the
gateway's route the runner reports the attack accepted and the command exits 1.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from skyseal.cli import main
from skyseal.lab._attack_runner import CLASSES, AttackOptions, failures, run_attacks

pytestmark = pytest.mark.ros

# one class per layer: the envelope's parser, its signature over every byte, the replay
# window, the key-expression charset, the command route's rules, the safety filter, the
# key service's enrollment proof, and the trust sync's CRL rules (with the router's ACL
# opened, so that the older CRL and the replays reach every node)
SLICE = ("truncation", "bit_flip", "replay_immediate", "wildcard_keyexpr", "forced_disarm",
         "geofence_jump", "enroll_bruteforce", "crl_rollback")


def test_a_slice_of_classes_is_all_rejected_and_the_stream_all_delivered(
        tmp_path: Path) -> None:
    report = run_attacks(AttackOptions(classes=SLICE, attempts=40, out=tmp_path,
                                       open_updates=True, progress=lambda _m: None))
    rows = {r["class"]: r for r in report["classes"]}
    assert list(rows) == list(SLICE)
    for name, row in rows.items():
        assert row["attempts"] == 40, row
        assert row["accepted"] == 0, row
        assert row["legit_sent"] > 0, row
        assert row["legit_delivered"] == row["legit_sent"], row  # 100 % delivery
        # the defence the class is about decided at least one attempt
        assert set(row["reasons"]) & set(CLASSES[name].expected), row
    # the brute force issued nothing, and the real token's owner enrolled afterwards
    brute = rows["enroll_bruteforce"]
    assert brute["reasons"].get("refused") == 40, brute
    assert (brute["own_sent"], brute["own_delivered"]) == (1, 1), brute
    # the older CRL and the replays reached gcs1's link (ACL opened) and were refused or
    # dropped unverified there; doomed's setpoints after the grace period never arrived
    crl = rows["crl_rollback"]["detail"]
    assert crl["control_arrived"], crl  # doomed's setpoints arrived before its revocation
    assert crl["victim_setpoints_after_grace"] > 0, crl
    witness = crl["witness"]
    assert witness.get("crl_prechecked", 0) + witness.get("crl_coalesced", 0) >= 40 * 8 // 2, crl
    assert witness.get("crl_accepted") == 1, crl  # the newer CRL, once
    assert report["failures"] == []
    assert report["unattributed"] == []
    assert json.loads((tmp_path / "report.json").read_text(encoding="utf-8"))["classes"]


def test_a_removed_defence_is_reported_accepted_and_fails_the_command(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # allow_forced = ["gcs"] on the command route: a ground station's forced disarm in
    # flight is what the route now lets through
    out = tmp_path / "json"
    status = main(["attack", "--classes", "forced_disarm", "--attempts", "20", "--allow-forced",
                   "gcs", "--json", str(out), "--out", str(tmp_path / "run")])
    assert status == 1
    report = json.loads(out.read_text(encoding="utf-8"))
    row = report["classes"][0]
    assert row["accepted"] > 0, row
    assert all(s["kind"] == "command" and s["param2"] == 21196.0 and s["command"] == 400
               for s in row["accepted_samples"]), row
    assert failures(report)
    assert "FAIL" in capsys.readouterr().out


def test_unknown_classes_and_bad_counts_are_refused_before_anything_starts(
        tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown attack class 'nope'"):
        run_attacks(AttackOptions(classes=("nope",), out=tmp_path))
    with pytest.raises(ValueError, match="positive"):
        run_attacks(AttackOptions(classes=("junk",), attempts=0, out=tmp_path))
    assert main(["attack", "--classes", "junk,nope"]) == 2
    assert not any(tmp_path.iterdir())
