"""The fuzzer (skyseal.lab.fuzz, ``skyseal fuzz``): a short slice of every target, the
planted bug found and reported, the per-input guard, and seeds that reach deep."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from skyseal.cli import main
from skyseal.crypto import Opened, Reason
from skyseal.lab.fuzz import SEED_CORPUS, TARGETS, build, default_targets, run_campaign
from skyseal.lab.fuzz._child import Guard
from skyseal.lab.fuzz._targets import PLANTED, InvariantViolation, _make_key, _make_receive
from skyseal.transport._core import Deliver


def _seed(target: str, name: str) -> bytes:
    return (SEED_CORPUS / target / name).read_bytes()


def test_every_target_has_seeds_that_hold_the_invariant() -> None:
    for name in TARGETS:
        files = sorted((SEED_CORPUS / name).iterdir())
        assert files, name
        guard = Guard(build(name), max_cpu_s=1.0, rss_mb=8192)
        for path in files:
            if name == "planted":
                continue
            assert guard.check(path.read_bytes()) is None, (name, path.name)


def test_receive_seeds_open_with_the_harness_keys() -> None:
    # the harness re-derives the vectors' keys: their valid envelopes open, so the
    # fuzzer starts past the signature, not at UNKNOWN_SENDER
    seen: list[object] = []
    one = _make_receive(observe=seen.append)
    for name in ("valid-ed25519", "valid-p256", "valid-pq", "valid-pq-signed",
                 "valid-ed25519-resigned"):
        seen.clear()
        one(_seed("receive", name))
        assert len(seen) == 1, name
        assert isinstance(seen[0], Opened), name
    seen.clear()
    one(_seed("receive", "replayed"))
    assert isinstance(seen[0], Opened)
    assert seen[1] is Reason.REPLAYED


def test_key_seed_releases_the_held_sample() -> None:
    seen: list[object] = []
    one = _make_key(observe=seen.append)
    one(_seed("key", "key-reply"))
    actions = seen[0]
    assert isinstance(actions, list)
    delivered = [a for a in actions if isinstance(a, Deliver)]
    assert [d.opened.payload for d in delivered] == [b"held for its key"]


def test_guard_judges_each_kind_of_failure() -> None:
    from skyseal.keyring import PolicyError  # noqa: PLC0415 - only this test needs it

    def rejects(data: bytes) -> None:
        raise PolicyError("refused")  # a documented rejection is the harness's to catch

    assert Guard(lambda d: None, max_cpu_s=1.0, rss_mb=8192).check(b"x") is None
    got = Guard(rejects, max_cpu_s=1.0, rss_mb=8192).check(b"x")
    assert got is not None
    assert got["kind"] == "exception"
    assert "PolicyError" in got["error"]

    def broken(data: bytes) -> None:
        raise InvariantViolation("precheck and open disagree")

    got = Guard(broken, max_cpu_s=1.0, rss_mb=8192).check(b"x")
    assert got is not None
    assert got["kind"] == "invariant"

    def spin(data: bytes) -> None:  # burns CPU until 50 ms of it are used, whatever the load
        start = time.process_time()
        while time.process_time() - start < 0.05:
            pass

    got = Guard(spin, max_cpu_s=0.01, rss_mb=8192).check(b"x")
    assert got is not None
    assert got["kind"] == "time"
    got = Guard(lambda d: None, max_cpu_s=1.0, rss_mb=1).check(b"x")  # any process is over 1 MB
    assert got is not None
    assert got["kind"] == "memory"


def test_short_slice_of_every_target(tmp_path: Path) -> None:
    targets = default_targets()
    results = run_campaign(targets, runs=1500, crash_dir=tmp_path / "findings",
                           corpus=tmp_path / "corpus", jobs=2)
    failed = {r.target: r.finding for r in results if not r.ok}
    assert not failed
    for r in results:
        assert r.execs == 1500, r.target
        assert r.cov >= r.cov_start > 0, r.target  # instrumented: coverage is counted
        assert r.seeds > 0, r.target
    assert not (tmp_path / "findings").exists() or not any((tmp_path / "findings").iterdir())


def test_planted_bug_is_found_saved_and_fails_the_command(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # the seed differs from the pattern in its last byte; the pattern is three checks deep,
    # so a fuzzer without coverage feedback would not get there in these runs
    assert _seed("planted", "near") != PLANTED
    status = main(["fuzz", "planted", "--runs", "500000", "--crash-dir",
                   str(tmp_path / "findings")])
    out = capsys.readouterr()
    assert status == 1
    saved = list((tmp_path / "findings").glob("planted-*.bin"))
    assert len(saved) == 1
    assert saved[0].read_bytes().startswith(PLANTED)
    assert "RuntimeError: planted bug reached" in out.err
    assert str(saved[0]) in out.err
    assert "FAILED" in out.out
