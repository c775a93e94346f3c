#!/usr/bin/env bash
# The main job: set up (if needed), then roll out both tasks with a random policy,
# saving a Rerun recording, a contact sheet of camera frames and a JSON summary under runs/demo/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/vcrl rollout --task all --policy random --episodes 2 --seed 0 \
  --rerun save:runs/demo/rollout.rrd --contact-sheet runs/demo/contact_sheet.png \
  --summary runs/demo/summary.json "$@"
