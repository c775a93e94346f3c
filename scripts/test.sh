#!/usr/bin/env bash
# The test command: set up (if needed), lint, then run the fast test suite.
# `bash scripts/test.sh --slow` runs only the slow tests; other arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
if [ "${1:-}" = "--slow" ]; then
  shift
  exec .venv/bin/python -m pytest -m slow "$@"
fi
# the linter and formatter (pyproject.toml [tool.ruff]): `.venv/bin/ruff format .` fixes what the second one finds
.venv/bin/ruff check --no-cache .
.venv/bin/ruff format --no-cache --check .
exec .venv/bin/python -m pytest "$@"
