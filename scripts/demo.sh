#!/usr/bin/env bash
# Set up (or refresh) .venv, then run `skyseal demo` with the given arguments.
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$REPO"

bash scripts/setup.sh
exec .venv/bin/skyseal demo "$@"
