#!/usr/bin/env bash
# The test command: set up (if needed), then run the fast test suite.
# `bash scripts/test.sh --slow` runs only the slow tests; other arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
if [ "${1:-}" = "--slow" ]; then
  shift
  exec .venv/bin/python -m pytest -m slow "$@"
fi
exec .venv/bin/python -m pytest "$@"
