"""Coverage-guided fuzzing (atheris) of every parser a peer or a file can reach.

One harness per target (:data:`TARGETS`, :mod:`._targets`), each run in its
own process (``python -m skyseal.lab.fuzz TARGET``: atheris takes the process
over), started and tabled by :func:`run_campaign`; ``skyseal fuzz`` is the
command. The invariant for every input: a result or the module's documented
rejection, no other exception, at most 1 s of CPU, a bounded RSS. The seed
corpus lives in tests/fuzz/corpus/ (:func:`write_seeds` makes it). See
docs/fuzzing.md.
"""

from skyseal.lab.fuzz._campaign import (
    DEFAULT_TOTAL_RUNS,
    SEED_CORPUS,
    TargetResult,
    format_results,
    run_campaign,
)
from skyseal.lab.fuzz._seeds import seeds, write_seeds
from skyseal.lab.fuzz._targets import TARGETS, InvariantViolation, Target, build, default_targets

__all__ = [
    "DEFAULT_TOTAL_RUNS",
    "SEED_CORPUS",
    "TARGETS",
    "InvariantViolation",
    "Target",
    "TargetResult",
    "build",
    "default_targets",
    "format_results",
    "run_campaign",
    "seeds",
    "write_seeds",
]
