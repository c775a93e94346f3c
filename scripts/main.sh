#!/usr/bin/env bash
# The main job: set up (if needed), then run the whole study at the demo scale
# (vcrl run --scale demo): its stages ppo-numeric -> record -> encode -> ppo-vision -> hyperfit -> eval
# -> rerun -> report, ending in the Rerun recording runs/demo/run.rrd and runs/demo/report.md, report.html.
# Interrupted? Run it again: finished stages are skipped. Extra arguments go to `vcrl run`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/vcrl run --scale demo --run runs/demo "$@"
