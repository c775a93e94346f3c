#!/usr/bin/env bash
# The main job: set up (if needed), then run the whole study at the demo scale
# (vcrl run --scale demo): numeric PPO -> record -> encode -> vision PPO -> hyperfit -> eval,
# ending in runs/demo/report.md, report.html and the Rerun recording runs/demo/run.rrd.
# Interrupted? Run it again: finished stages are skipped. Extra arguments go to `vcrl run`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/vcrl run --scale demo --run runs/demo "$@"
