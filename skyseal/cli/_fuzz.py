"""``skyseal fuzz``: argument handling and printing; the fuzzer is :mod:`skyseal.lab.fuzz`."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from skyseal.cli import CliError

_EPILOG = """\
examples:
  skyseal fuzz                              full run: 1,000,000 executions over all targets
  skyseal fuzz receive key --runs 50000     two targets, 50,000 executions each
  skyseal fuzz --seconds 60 --jobs 2        every target for at most a minute, two at once
  skyseal fuzz --corpus ~/.cache/skyseal-fuzz   keep the grown corpus and resume from it
  skyseal fuzz --write-seeds tests/fuzz/corpus  re-make the seed corpus
exit status: 0 when every input held the invariant, 1 on any finding, 2 on misuse.
"""


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from skyseal.lab.fuzz import TARGETS  # noqa: PLC0415 - no atheris, no keys: cheap

    names = ", ".join(f"{n} ({t.summary})" for n, t in TARGETS.items() if not t.hidden)
    p = sub.add_parser(
        "fuzz", help="coverage-guided fuzzing of every parser (atheris)",
        description="Fuzz each target in its own process with atheris (libFuzzer). The "
                    "invariant for every input: a result or the module's documented "
                    "rejection, no other exception, at most --max-cpu-s of CPU, peak RSS "
                    f"under --rss-mb. Targets: {names}.", epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("targets", nargs="*", metavar="TARGET",
                   help="targets to fuzz (default: all)")
    p.add_argument("--runs", type=int, default=None,
                   help="executions per target (default: 1,000,000 split over the targets)")
    p.add_argument("--seconds", type=float, default=None,
                   help="time limit per target (whichever of --runs and this comes first)")
    p.add_argument("--corpus", type=Path, default=None,
                   help="keep each target's grown corpus in DIR/<target>/ (default: a "
                        "temporary directory)")
    p.add_argument("--seeds", type=Path, default=None,
                   help="seed corpus DIR/<target>/ (default: tests/fuzz/corpus)")
    p.add_argument("--crash-dir", type=Path, default=Path("fuzz-findings"),
                   help="where failing inputs are saved (default: %(default)s)")
    p.add_argument("--jobs", type=int, default=1, help="targets at once (default: 1)")
    p.add_argument("--rss-mb", type=float, default=2048,
                   help="peak RSS a target's process may reach (default: %(default)g)")
    p.add_argument("--max-cpu-s", type=float, default=1.0,
                   help="CPU seconds one input may take (default: %(default)g)")
    p.add_argument("--progress-s", type=float, default=10.0,
                   help="seconds between progress lines (default: %(default)g)")
    p.add_argument("--seed", type=int, default=1, help="libFuzzer's random seed (default: 1)")
    p.add_argument("--json", action="store_true", help="print the results as JSON as well")
    p.add_argument("--write-seeds", type=Path, default=None, metavar="DIR",
                   help="write the seed corpus to DIR/<target>/ and exit")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from skyseal.lab import fuzz  # noqa: PLC0415 - the harness loads only when the command runs

    targets = list(args.targets) or fuzz.default_targets()
    unknown = [t for t in targets if t not in fuzz.TARGETS]
    if unknown:
        raise CliError(f"unknown fuzz target(s): {', '.join(unknown)}; known: "
                       f"{', '.join(fuzz.default_targets())}")
    if args.write_seeds is not None:
        counts = fuzz.write_seeds(args.write_seeds, targets if args.targets else None)
        for name, n in counts.items():
            print(f"{name}: {n} seeds in {args.write_seeds / name}")
        return 0
    if (args.runs is not None and args.runs < 1) or args.jobs < 1:
        raise CliError("--runs and --jobs must be at least 1")
    try:
        import atheris  # noqa: F401, PLC0415 - the children need it; say so here
    except ImportError:
        raise CliError("atheris is not installed: pip install -e '.[test]' "
                       "(or scripts/setup.sh)") from None

    def progress(doc: dict[str, Any]) -> None:
        secs = float(doc.get("seconds", 0)) or 1.0
        print(f"fuzz {doc['target']}: {doc['execs']:,} execs ({doc['execs'] / secs:,.0f}/s), "
              f"cov {doc.get('cov', '?')}, corpus {doc.get('corp', '?')}", flush=True)

    seeds = args.seeds if args.seeds is not None else fuzz.SEED_CORPUS
    per = args.runs if args.runs is not None else -(-fuzz.DEFAULT_TOTAL_RUNS // len(targets))
    print(f"fuzz: {', '.join(targets)}: {per:,} executions each"
          + (f", at most {args.seconds:g} s each" if args.seconds else "")
          + f"; load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)
    results = fuzz.run_campaign(targets, runs=args.runs, seconds=args.seconds,
                                corpus=args.corpus, seeds=seeds, crash_dir=args.crash_dir,
                                jobs=args.jobs, rss_mb=args.rss_mb, max_cpu_s=args.max_cpu_s,
                                progress_s=args.progress_s, seed=args.seed, progress=progress)
    for r in results:
        print(f"fuzz {r.target}: {r.status}: {r.execs:,} execs in {r.seconds:.1f} s "
              f"({r.execs_per_s:,.0f}/s), cov {r.cov_start} -> {r.cov}, corpus "
              f"{r.corp_start} -> {r.corp} ({r.new_units} new units)", flush=True)
        if not r.ok:
            f = r.finding or {}
            print(f"fuzz {r.target}: FINDING {f.get('kind')}: {f.get('error')} at "
                  f"{f.get('where')}; input saved to {f.get('input')}", file=sys.stderr)
            for line in r.log_tail if f.get("kind") == "child" else []:
                print(f"  | {line}", file=sys.stderr)
    print(fuzz.format_results(results))
    print(f"fuzz: load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    if args.json:
        print(json.dumps([r.to_dict() for r in results], indent=1))
    return 0 if all(r.ok for r in results) else 1
