#!/usr/bin/env bash
# Set up (or refresh) .venv, then lint, type-check and run the test suite.
# Arguments are passed to pytest. All three checks always run; the exit code is
# pytest's, or 1 if pytest passed but ruff or mypy did not.
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$REPO"

bash scripts/setup.sh

lint_failed=()

echo "skyseal test: ruff check skyseal tests scripts examples"
.venv/bin/ruff check skyseal tests scripts examples || lint_failed+=(ruff)

echo "skyseal test: mypy skyseal"
.venv/bin/mypy skyseal || lint_failed+=(mypy)

echo "skyseal test: pytest $*"
rc=0
.venv/bin/python -m pytest "$@" || rc=$?

if ((rc == 0 && ${#lint_failed[@]} > 0)); then
  echo "skyseal test: tests passed but ${lint_failed[*]} failed" >&2
  rc=1
fi
exit "$rc"
