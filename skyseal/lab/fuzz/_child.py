"""One target under atheris, in its own process: ``python -m skyseal.lab.fuzz TARGET ...``.

atheris's ``Fuzz()`` takes the process over and never returns, so this runner
ends the process itself: after ``--runs`` executions or ``--seconds`` (or at
the first failure) it prints its result as one JSON line on stdout and calls
``os._exit``. While it runs it prints a progress line (JSON, ``"event":
"progress"``) every ``--progress-s`` seconds. libFuzzer's own log goes to
stderr, which the campaign sends to ``--log``; the coverage and corpus
figures are read from its status lines.

The invariant, per input: the harness returns (a result or the module's
documented rejection); no other exception; at most ``--max-cpu-s`` of CPU
time; the process's peak RSS stays under ``--rss-mb``. Any failure saves the
input under ``--crash-dir`` and ends the run with exit status 1. A hang
(longer than libFuzzer's ``-timeout``) or an RSS spike between two checks is
caught by libFuzzer itself, which writes its own artifact; the campaign then
reports the run as failed.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import re
import resource
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Final

from skyseal.lab.fuzz._targets import TARGETS, Harness, InvariantViolation

__all__ = ["Guard", "Stats", "main", "read_stats"]

_STATUS: Final = re.compile(
    rb"^#(\d+)\s+(INITED|NEW|REDUCE|pulse|DONE)\s+cov: (\d+) ft: (\d+) corp: (\d+)/", re.M)


def read_stats(log: Path) -> dict[str, int]:
    """libFuzzer's latest coverage figures in ``log`` (``cov``, ``ft``, ``corp``), and those
    of its INITED line (``cov_start``, ``corp_start``); empty when none was printed yet."""
    try:
        text = log.read_bytes()
    except OSError:
        return {}
    out: dict[str, int] = {}
    for m in _STATUS.finditer(text):
        cov, ft, corp = int(m[3]), int(m[4]), int(m[5])
        if m[2] == b"INITED" and "cov_start" not in out:
            out["cov_start"], out["corp_start"] = cov, corp
        out["cov"], out["ft"], out["corp"] = cov, ft, corp
    return out


class Stats:
    """What one run did so far."""

    def __init__(self) -> None:
        self.execs = 0
        self.started = time.monotonic()
        self.slowest_cpu_s = 0.0

    def elapsed(self) -> float:
        return time.monotonic() - self.started


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def _where(exc: BaseException) -> str:
    """The innermost frame of the traceback that is skyseal's (else the innermost)."""
    frames = traceback.extract_tb(exc.__traceback__)
    ours = [f for f in frames if "/skyseal/" in f.filename and "/lab/fuzz/" not in f.filename]
    if not frames:
        return "?"
    f = (ours or frames)[-1]
    name = f.filename
    cut = name.rfind("/skyseal/")
    return f"{name[cut + 1:] if cut >= 0 else name}:{f.lineno} in {f.name}"


class Guard:
    """Runs a harness on one input and judges the invariant.

    Args:
        harness: the target's harness.
        max_cpu_s: CPU seconds one input may take.
        rss_mb: the peak RSS the process may reach.

    ``check(data)`` returns ``None`` when the invariant held, else a finding
    (``kind``: ``exception``, ``invariant``, ``time`` or ``memory``, with the
    error type, its first line and where it was raised).
    """

    def __init__(self, harness: Harness, *, max_cpu_s: float, rss_mb: float) -> None:
        self.harness = harness
        self.max_cpu_s = max_cpu_s
        self.rss_mb = rss_mb
        self.slowest_cpu_s = 0.0

    def check(self, data: bytes) -> dict[str, Any] | None:
        start = time.process_time()
        try:
            self.harness(data)
        except InvariantViolation as exc:
            return {"kind": "invariant", "error": str(exc)[:300], "where": _where(exc)}
        except Exception as exc:  # noqa: BLE001 - the finding itself: anything escaping
            first = (str(exc).splitlines() or [""])[0][:300]
            return {"kind": "exception", "error": f"{type(exc).__name__}: {first}",
                    "where": _where(exc)}
        cpu = time.process_time() - start
        self.slowest_cpu_s = max(self.slowest_cpu_s, cpu)
        if cpu > self.max_cpu_s:
            return {"kind": "time", "error": f"one input took {cpu:.2f} s of CPU "
                    f"(limit {self.max_cpu_s:g} s)", "where": "-"}
        rss = _peak_rss_mb()
        if rss > self.rss_mb:
            return {"kind": "memory", "error": f"peak RSS {rss:.0f} MB after this input "
                    f"(limit {self.rss_mb:g} MB)", "where": "-"}
        return None


def save_input(crash_dir: Path, target: str, data: bytes) -> Path:
    """Write a failing input to ``crash_dir/<target>-<sha256 prefix>.bin``."""
    crash_dir.mkdir(parents=True, exist_ok=True)
    path = crash_dir / f"{target}-{hashlib.sha256(data).hexdigest()[:16]}.bin"
    path.write_bytes(data)
    return path


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m skyseal.lab.fuzz")
    p.add_argument("target", choices=sorted(TARGETS))
    p.add_argument("--runs", type=int, required=True)
    p.add_argument("--seconds", type=float, default=None)
    p.add_argument("--work", type=Path, required=True, help="new corpus units go here")
    p.add_argument("--seeds", type=Path, action="append", default=[])
    p.add_argument("--crash-dir", type=Path, required=True)
    p.add_argument("--log", type=Path, required=True, help="where stderr goes (read back)")
    p.add_argument("--rss-mb", type=float, default=2048)
    p.add_argument("--max-cpu-s", type=float, default=1.0)
    p.add_argument("--progress-s", type=float, default=10.0)
    p.add_argument("--seed", type=int, default=1)
    return p


def _emit(doc: dict[str, Any]) -> None:
    sys.stdout.write(json.dumps(doc, sort_keys=True) + "\n")
    sys.stdout.flush()


def main(argv: list[str] | None = None) -> None:  # pragma: no cover - runs under atheris
    """Fuzz one target; never returns (``os._exit``)."""
    args = _parser().parse_args(argv)
    import atheris  # noqa: PLC0415 - only the child needs it

    target = TARGETS[args.target]
    hook = atheris.instrument_imports(include=list(target.instrument)) if target.instrument \
        else contextlib.nullcontext()
    with hook:
        harness = target.make()
    harness = atheris.instrument_func(harness)  # the harness's own branches count too
    guard = Guard(harness, max_cpu_s=args.max_cpu_s, rss_mb=args.rss_mb)
    stats = Stats()
    last_progress = time.monotonic()

    def finish(status: str, finding: dict[str, Any] | None = None) -> None:
        doc = {"event": "result", "target": target.name, "status": status,
               "execs": stats.execs, "seconds": round(stats.elapsed(), 3),
               "slowest_cpu_s": round(guard.slowest_cpu_s, 4),
               "peak_rss_mb": round(_peak_rss_mb(), 1), **read_stats(args.log)}
        if finding is not None:
            doc["finding"] = finding
        _emit(doc)
        sys.stderr.flush()
        os._exit(0 if status == "ok" else 1)

    def one(data: bytes) -> None:
        nonlocal last_progress
        stats.execs += 1
        finding = guard.check(data)
        if finding is not None:
            finding["input"] = str(save_input(args.crash_dir, target.name, data))
            finish("failed", finding)
        now = time.monotonic()
        if now - last_progress >= args.progress_s:
            last_progress = now
            _emit({"event": "progress", "target": target.name, "execs": stats.execs,
                   "seconds": round(stats.elapsed(), 1), **read_stats(args.log)})
        if stats.execs >= args.runs or (args.seconds is not None
                                        and stats.elapsed() >= args.seconds):
            finish("ok")

    args.work.mkdir(parents=True, exist_ok=True)
    artifacts = args.crash_dir / f"{target.name}-libfuzzer-"
    args.crash_dir.mkdir(parents=True, exist_ok=True)
    flags = [f"-max_len={target.max_len}", "-timeout=10", f"-rss_limit_mb={int(args.rss_mb)}",
             f"-seed={args.seed}", f"-artifact_prefix={artifacts}", "-print_final_stats=0",
             "-reduce_inputs=1", "-len_control=100"]
    dirs = [str(args.work), *(str(d) for d in args.seeds if d.is_dir())]
    argv0: list[str] = [sys.argv[0], *flags, *dirs]
    atheris.Setup(argv0, one)
    atheris.Fuzz()
    finish("ok")  # not reached: libFuzzer exits, or one() does


