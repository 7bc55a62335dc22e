"""The campaign: each target in its own child process, results collected and tabled.

A child is ``python -m skyseal.lab.fuzz TARGET ...`` (:mod:`._child`); it
prints JSON lines on stdout (progress, then one result) and libFuzzer's log
on stderr, which goes to a file in the work directory. A child that ends
without a result line (a hang past libFuzzer's timeout, its RSS limit, a
crash of the interpreter) is a failed run; libFuzzer's artifact, if it wrote
one, is reported as the failing input.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import tempfile
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from skyseal.lab.fuzz._targets import TARGETS

__all__ = [
    "DEFAULT_TOTAL_RUNS",
    "SEED_CORPUS",
    "TargetResult",
    "format_results",
    "run_campaign",
]

DEFAULT_TOTAL_RUNS: Final = 1_000_000
"""Executions of a full run, over all the targets chosen (split evenly)."""
SEED_CORPUS: Final = Path(__file__).resolve().parents[3] / "tests" / "fuzz" / "corpus"
"""The seed corpus kept in the repository (``<dir>/<target>/``)."""


@dataclass(slots=True)
class TargetResult:
    """What one target's run did.

    Attributes:
        target: its name.
        status: ``ok``, or ``failed`` (an invariant broke, or the child died).
        execs: inputs run.
        seconds: wall time of the fuzzing loop (instrumentation not counted).
        cov_start, cov: libFuzzer's coverage counter at start and at the end.
        corp_start, corp: corpus entries at start and at the end.
        seeds: files in the seed directory.
        new_units: files libFuzzer added to the working corpus.
        slowest_cpu_s: the most CPU time one input took.
        peak_rss_mb: the child's peak RSS.
        finding: for a failure: kind, error, where, input (the saved file).
        exit_code: the child's exit status.
    """

    target: str
    status: str
    execs: int = 0
    seconds: float = 0.0
    cov_start: int = 0
    cov: int = 0
    corp_start: int = 0
    corp: int = 0
    seeds: int = 0
    new_units: int = 0
    slowest_cpu_s: float = 0.0
    peak_rss_mb: float = 0.0
    finding: dict[str, Any] | None = None
    exit_code: int = 0
    log_tail: list[str] = field(default_factory=list)

    @property
    def execs_per_s(self) -> float:
        return self.execs / self.seconds if self.seconds > 0 else math.nan

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def to_dict(self) -> dict[str, Any]:
        return {"target": self.target, "status": self.status, "execs": self.execs,
                "seconds": self.seconds, "execs_per_s": round(self.execs_per_s, 1),
                "cov_start": self.cov_start, "cov": self.cov, "corp_start": self.corp_start,
                "corp": self.corp, "seeds": self.seeds, "new_units": self.new_units,
                "slowest_cpu_s": self.slowest_cpu_s, "peak_rss_mb": self.peak_rss_mb,
                "finding": self.finding, "exit_code": self.exit_code}


def _count_files(d: Path) -> int:
    return sum(1 for p in d.iterdir() if p.is_file()) if d.is_dir() else 0


def _run_one(target: str, *, runs: int, seconds: float | None, seeds: Path | None,
             work: Path, crash_dir: Path, rss_mb: float, max_cpu_s: float,
             progress_s: float, seed: int, python: str,
             progress: Callable[[dict[str, Any]], None]) -> TargetResult:
    work.mkdir(parents=True, exist_ok=True)
    log = work.parent / f"{target}.log"
    before = _count_files(work)
    cmd = [python, "-m", "skyseal.lab.fuzz", target, "--runs", str(runs),
           "--work", str(work), "--crash-dir", str(crash_dir), "--log", str(log),
           "--rss-mb", str(rss_mb), "--max-cpu-s", str(max_cpu_s),
           "--progress-s", str(progress_s), "--seed", str(seed)]
    if seconds is not None:
        cmd += ["--seconds", str(seconds)]
    if seeds is not None:
        cmd += ["--seeds", str(seeds)]
    result: dict[str, Any] | None = None
    with log.open("wb") as err, subprocess.Popen(  # noqa: S603 - our own interpreter, fixed args
            cmd, stdout=subprocess.PIPE, stderr=err, stdin=subprocess.DEVNULL,
            text=True) as proc:
        assert proc.stdout is not None
        for line in proc.stdout:
            try:
                doc = json.loads(line)
            except json.JSONDecodeError:
                continue  # something the code under test printed
            if not isinstance(doc, dict):
                continue
            if doc.get("event") == "progress":
                progress(doc)
            elif doc.get("event") == "result":
                result = doc
        code = proc.wait()
    tail = log.read_text(errors="replace").splitlines()[-15:] if log.exists() else []
    out = TargetResult(target=target, status="failed", exit_code=code, log_tail=tail,
                       seeds=_count_files(seeds) if seeds is not None else 0,
                       new_units=max(0, _count_files(work) - before))
    if result is None:
        artifacts = sorted(crash_dir.glob(f"{target}-libfuzzer-*"))
        out.finding = {"kind": "child", "error": f"the fuzzing process ended with status "
                       f"{code} and no result", "where": "-",
                       "input": str(artifacts[-1]) if artifacts else None}
        return out
    out.status = str(result["status"])
    for name in ("execs", "cov_start", "cov", "corp_start", "corp"):
        setattr(out, name, int(result.get(name, 0)))
    out.seconds = float(result.get("seconds", 0.0))
    out.slowest_cpu_s = float(result.get("slowest_cpu_s", 0.0))
    out.peak_rss_mb = float(result.get("peak_rss_mb", 0.0))
    out.finding = result.get("finding")
    return out


def run_campaign(
    targets: Sequence[str],
    *,
    runs: int | None = None,
    total_runs: int = DEFAULT_TOTAL_RUNS,
    seconds: float | None = None,
    corpus: Path | None = None,
    seeds: Path | None = SEED_CORPUS,
    crash_dir: Path,
    jobs: int = 1,
    rss_mb: float = 2048,
    max_cpu_s: float = 1.0,
    progress_s: float = 10.0,
    seed: int = 1,
    progress: Callable[[dict[str, Any]], None] | None = None,
    python: str = sys.executable,
) -> list[TargetResult]:
    """Fuzz each of ``targets`` in a child process, ``jobs`` at a time.

    Args:
        targets: names from :data:`~skyseal.lab.fuzz.TARGETS`.
        runs: executions per target; default ``total_runs`` split evenly.
        total_runs: executions over all targets when ``runs`` is not given.
        seconds: a time limit per target (the run ends at whichever comes first).
        corpus: where each target's grown corpus is kept (``<corpus>/<target>/``,
            resumed next time); default a temporary directory, removed after.
        seeds: the seed corpus (``<seeds>/<target>/``, only read); ``None`` for none.
        crash_dir: where failing inputs are saved.
        jobs: children at once.
        rss_mb: the peak RSS a child may reach.
        max_cpu_s: CPU seconds one input may take.
        progress_s: seconds between progress reports.
        seed: libFuzzer's random seed (a run is reproducible for one seed).
        progress: called with each progress report (a dict with ``target``,
            ``execs``, ``seconds``, ``cov``, ``corp``).
        python: the interpreter for the children.

    Returns:
        One result per target, in the order given.
    """
    unknown = [t for t in targets if t not in TARGETS]
    if unknown:
        raise ValueError(f"unknown fuzz target(s): {', '.join(unknown)}")
    if not targets:
        raise ValueError("no fuzz targets")
    per_target = runs if runs is not None else -(-total_runs // len(targets))
    if per_target < 1 or jobs < 1:
        raise ValueError("runs and jobs must be at least 1")
    temp = None if corpus is not None else tempfile.mkdtemp(prefix="skyseal-fuzz-")
    root = Path(temp) if temp is not None else corpus
    assert root is not None
    lock = threading.Lock()

    def report(doc: dict[str, Any]) -> None:
        if progress is not None:
            with lock:
                progress(doc)

    def one(target: str) -> TargetResult:
        seed_dir = seeds / target if seeds is not None else None
        return _run_one(target, runs=per_target, seconds=seconds,
                        seeds=seed_dir if seed_dir is not None and seed_dir.is_dir() else None,
                        work=root / target, crash_dir=crash_dir, rss_mb=rss_mb,
                        max_cpu_s=max_cpu_s, progress_s=progress_s, seed=seed, python=python,
                        progress=report)

    try:
        with ThreadPoolExecutor(max_workers=jobs) as pool:
            return list(pool.map(one, targets))
    finally:
        if temp is not None:
            shutil.rmtree(temp, ignore_errors=True)


def format_results(results: Sequence[TargetResult]) -> str:
    """The final table: one row per target and a total."""
    head = (f"{'target':<10} {'status':<7} {'execs':>10} {'exec/s':>8} {'cov':>11} "
            f"{'corpus':>11} {'slowest':>8} {'rss MB':>7}")
    rows = [head, "-" * len(head)]
    for r in results:
        rows.append(f"{r.target:<10} {r.status:<7} {r.execs:>10,} {r.execs_per_s:>8,.0f} "  # noqa: PERF401 - one row per target
                    f"{f'{r.cov_start}->{r.cov}':>11} {f'{r.corp_start}->{r.corp}':>11} "
                    f"{r.slowest_cpu_s * 1000:>6.1f}ms {r.peak_rss_mb:>7.0f}")
    total = sum(r.execs for r in results)
    secs = sum(r.seconds for r in results)
    failed = [r for r in results if not r.ok]
    rows.append("-" * len(head))
    rows.append(f"{'total':<10} {'FAILED' if failed else 'ok':<7} {total:>10,} "
                f"{(total / secs if secs else 0):>8,.0f}")
    for r in failed:
        f = r.finding or {}
        rows.append(f"  {r.target}: {f.get('kind')}: {f.get('error')} at {f.get('where')}; "
                    f"input saved to {f.get('input')}")
    return "\n".join(rows)
