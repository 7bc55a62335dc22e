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
import sys
from pathlib import Path
from typing import Any

import pytest

from skyseal.cli import main
from skyseal.lab._attack_runner import (
    CLASSES,
    MARKER_YAW,
    AttackOptions,
    classes_for,
    failures,
    run_attacks,
)

pytestmark = pytest.mark.ros

# one class per layer: the envelope's parser, its signature over every byte, the replay
# window, the key-expression charset, the command route's rules, the safety filter, the
# key service's enrollment proof, and the trust sync's CRL rules (with the router's ACL
# opened, so that the older CRL and the replays reach every node), and the rate budget of
# a live stream against forgeries under its id
SLICE = ("truncation", "bit_flip", "replay_immediate", "wildcard_keyexpr", "forced_disarm",
         "geofence_jump", "enroll_bruteforce", "crl_rollback", "live_stream_forgery")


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


# the stream-authenticated suite (docs/envelope-v1.md §3.3) on the setpoint route: the GCM
# tag under the announced key, every byte of a genuine DATA envelope, the replay window on
# KEY envelopes, and the receiver-specific MACs of a two-recipient stream
STREAM_SLICE = ("forged_signature", "bit_flip", "key_replay", "recipient_forgery")
WEAK_GATEWAY = Path(__file__).with_name("_weak_gateway.py")


def _stream_run(tmp_path: Path, classes: tuple[str, ...], attempts: int = 40,
                gateway_command: list[str] | None = None) -> dict[str, Any]:
    return run_attacks(AttackOptions(classes=classes, attempts=attempts, out=tmp_path,
                                     suite="ed25519-stream", progress=lambda _m: None,
                                     gateway_command=gateway_command))


def test_a_stream_suite_slice_is_all_rejected_and_the_stream_all_delivered(
        tmp_path: Path) -> None:
    report = _stream_run(tmp_path, STREAM_SLICE)
    assert report["suite"] == "ed25519-stream"
    rows = {r["class"]: r for r in report["classes"]}
    assert list(rows) == list(STREAM_SLICE)
    for name, row in rows.items():
        assert row["attempts"] == 40, row
        assert row["accepted"] == 0, row
        assert row["legit_sent"] > 0, row
        assert row["legit_delivered"] == row["legit_sent"], row
        expected = set(CLASSES[name].expected_for("ed25519-stream"))
        assert set(row["reasons"]) & expected, row
    # the attackers' streams announced their keys, so the crafted DATA met the tag, the
    # MACs and the window, not a missing key
    forged = rows["forged_signature"]["reasons"]
    assert forged.get("decrypt_failed") == 40, rows
    assert set(forged) <= {"decrypt_failed", "key_known"}, rows  # key_known: repeated KEYs
    assert rows["recipient_forgery"]["reasons"].get("decrypt_failed", 0) >= 40, rows
    assert "unknown_key" not in rows["key_replay"]["reasons"], rows
    # the genuine envelopes of the two-recipient stream did arrive (the observable works)
    assert rows["recipient_forgery"]["activity"]["accepted"] > \
        rows["recipient_forgery"]["legit_sent"], rows
    assert report["failures"] == []


def test_an_unknown_key_flood_does_not_starve_the_ground_stream(tmp_path: Path) -> None:
    """DATA under gcs1's sender id whose key no KEY envelope announced, half on the
    ground stream's own epoch: nothing in them is authenticated, so they may neither make
    a stream verified nor spend the real stream's budget; every real setpoint arrives."""
    report = _stream_run(tmp_path, ("unknown_key_flood",))
    row = report["classes"][0]
    assert row["accepted"] == 0, row
    assert row["reasons"].get("unknown_key", 0) > 0, row
    assert row["legit_sent"] > 0, row
    assert row["legit_delivered"] == row["legit_sent"], row
    assert report["failures"] == []


def test_a_removed_receiver_mac_is_reported_accepted(tmp_path: Path) -> None:
    # the gateway process with its receiver-MAC comparison removed (tests/lab/_weak_gateway.py):
    # uav2's forgeries to uav1 now reach /fmu/in, and the runner says so
    report = _stream_run(tmp_path, ("recipient_forgery",), attempts=20, gateway_command=[
        sys.executable, str(WEAK_GATEWAY), "no-receiver-mac"])
    row = report["classes"][0]
    assert row["accepted"] > 0, row
    assert all(s["kind"] == "setpoint" and s["yaw"] == pytest.approx(MARKER_YAW)
               for s in row["accepted_samples"]), row
    assert failures(report)


def test_stream_classes_need_a_stream_suite(tmp_path: Path) -> None:
    assert "recipient_forgery" in classes_for("ed25519-stream")
    assert "recipient_forgery" not in classes_for("ed25519")
    with pytest.raises(ValueError, match="needs a stream-authenticated suite"):
        run_attacks(AttackOptions(classes=("key_replay",), out=tmp_path))
    with pytest.raises(ValueError, match="unknown suite"):
        run_attacks(AttackOptions(classes=("junk",), suite="p256", out=tmp_path))
    assert main(["attack", "--classes", "key_replay"]) == 2
    assert not any(tmp_path.iterdir())
